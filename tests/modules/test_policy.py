"""RetrieveThenSteerPolicy end to end on real TorchRL actors, memories and environments."""

import dataclasses
import multiprocessing
import os
import threading
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import DiffusionActor, FlowMatchingPolicy, MultiStepActorWrapper

from rts_torchrl.keys import rename_keys
from rts_torchrl.memory import ApproximateKeyIndex, SuccessMemory
from rts_torchrl.modules import (
    AdaptiveGuidance,
    DDIMSampler,
    DDPMSampler,
    DirectReplay,
    DTWConsistencyFilter,
    EliteAggregator,
    EvidenceGuidance,
    FlowEulerSampler,
    PolicyAgreementFilter,
    PolicyAgreementGate,
    PriorGuidedDDIMSampler,
    PriorGuidedFlowSampler,
    RetrieveThenSteerPolicy,
    SuccessRetriever,
)
from rts_torchrl.modules._background import background_worker, spare_core
from rts_torchrl.policies import DiffusionActorAdapter, FlowMatchingPolicyAdapter, parameter_hash

OBS, H, A = 5, 3, 2


def flow_policy(obs_dim=OBS, horizon=H, action_dim=A, num_steps=10, seed=0, **kwargs):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim + horizon * action_dim + 1, 32),
                              torch.nn.Tanh(), torch.nn.Linear(32, horizon * action_dim))
    actor = FlowMatchingPolicy(net, action_dim=horizon * action_dim, num_steps=num_steps, **kwargs)
    return actor, FlowMatchingPolicyAdapter(actor, horizon, action_dim)


def base_chunk(policy, obs, noise):
    cond = policy.encode(TensorDict(observation=obs, batch_size=obs.shape[:1]))
    return policy.unnormalize(FlowEulerSampler()(policy, cond, noise))


def decide(rts, obs, noise):
    td = TensorDict({"observation": obs, ("rts", "noise"): noise}, batch_size=obs.shape[:-1])
    return rts(td)


def test_empty_memory_is_the_base_sampler():
    _, policy = flow_policy()
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
    obs, noise = torch.randn(4, OBS), torch.randn(4, H, A)
    td = decide(rts, obs, noise)
    assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs, noise))
    assert not td["rts", "has_prior"].any()
    assert torch.equal(td["rts", "t0"], torch.ones(4))


def test_nothing_passing_the_gate_is_the_base_sampler():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.eye(OBS)[:2], torch.rand(2, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory, gamma_sim=0.999)
    obs = torch.eye(OBS)[2:4] + 0.0  # orthogonal to every stored key
    noise = torch.randn(2, H, A)
    td = decide(rts, obs, noise)
    assert not td["rts", "cand_mask"].any() and not td["rts", "has_prior"].any()
    assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs, noise))


def stored_chunk():
    return torch.linspace(-0.8, 0.8, H * A).reshape(H, A)


def test_matching_memory_gives_the_stored_chunk_as_prior():
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    chunk = stored_chunk()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(6, OBS), chunk.expand(6, H, A), episode=torch.arange(6))
    rts = RetrieveThenSteerPolicy(policy, memory, k=4)
    noise = torch.randn(1, H, A)
    td = decide(rts, obs.unsqueeze(0), noise)
    assert td["rts", "has_prior"].tolist() == [True]
    assert td["rts", "cand_mask"].tolist() == [[True] * 4]
    torch.testing.assert_close(td["rts", "sims"], torch.ones(1, 4))
    torch.testing.assert_close(td["rts", "prior"][0], chunk)
    t0 = td["rts", "t0"]
    assert 0.0 < t0.item() < 1.0
    # the chunk is the prior-guided flow from that prior and t0, recomputed independently
    cond = policy.encode(TensorDict(observation=obs.unsqueeze(0), batch_size=[1]))
    expected = PriorGuidedFlowSampler()(policy, cond, noise, prior=chunk.unsqueeze(0), t0=t0,
                                        has_prior=torch.tensor([True]))
    torch.testing.assert_close(td["vla_action", "chunk"], policy.unnormalize(expected))
    assert not torch.allclose(td["vla_action", "chunk"], base_chunk(policy, obs[None], noise))


def test_direct_replay_executes_the_stored_chunk():
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(3, OBS), stored_chunk().expand(3, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory, sampler=DirectReplay(FlowEulerSampler()))
    td = decide(rts, obs.unsqueeze(0), torch.randn(1, H, A))
    torch.testing.assert_close(td["vla_action", "chunk"][0], stored_chunk())


def test_best_of_n_through_the_policy_picks_the_memorys_chunk_and_is_base_without_one():
    from rts_torchrl.modules import BestOfNSampler

    _, policy = flow_policy()
    obs = torch.randn(OBS)
    noise = torch.randn(1, H, A)
    sampler = BestOfNSampler(FlowEulerSampler(), num_samples=6, bandwidth=0.1)
    empty = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A), sampler=sampler)
    td = decide(empty, obs.unsqueeze(0), noise)
    assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs[None], noise))
    # the memory holds (three copies of) the executed chunk of one of the extra noises; the
    # verifier scores every sample against it in the normalised space (unnormalize clamps
    # to the action bounds, so the stored chunk is not exactly that sample)
    cond = policy.encode(TensorDict(observation=obs.unsqueeze(0), batch_size=[1]))
    samples = torch.stack([FlowEulerSampler()(policy, cond, z) for z in sampler.noises(noise)])
    stored = policy.unnormalize(samples[3])
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(3, OBS), stored.expand(3, H, A), episode=torch.arange(3))
    td = decide(RetrieveThenSteerPolicy(policy, memory, sampler=sampler, k=3), obs[None], noise)
    assert td["rts", "has_prior"].tolist() == [True]
    nearest = int(((samples - policy.normalize(stored)) ** 2).flatten(1).mean(-1).argmin())
    assert nearest != 0  # not the base sampler's own chunk
    torch.testing.assert_close(td["vla_action", "chunk"], policy.unnormalize(samples[nearest]))


def test_dtw_filter_and_top_k_shape_the_prior():
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    base = stored_chunk()
    chunks = torch.stack([base, base + 0.01, base - 0.01, -base])  # the last one disagrees
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(4, OBS), chunks)
    sampler = DirectReplay(FlowEulerSampler())
    with_dtw = decide(RetrieveThenSteerPolicy(policy, memory, sampler=sampler, k=4),
                      obs[None], torch.randn(1, H, A))
    # identical keys -> identical similarities -> equal weights over the kept candidates
    kept = with_dtw["rts", "cand_index"][with_dtw["rts", "cand_mask"]]
    assert sorted(kept.tolist()) == [0, 1, 2]
    torch.testing.assert_close(with_dtw["rts", "prior"][0], chunks[:3].mean(0))
    no_dtw = decide(RetrieveThenSteerPolicy(policy, memory, sampler=sampler, use_dtw=False),
                    obs[None], torch.randn(1, H, A))
    torch.testing.assert_close(no_dtw["rts", "prior"][0], chunks.mean(0))
    assert ("rts", "dtw_r") not in no_dtw.keys(include_nested=True)
    top1 = decide(RetrieveThenSteerPolicy(policy, memory, sampler=sampler, k=1),
                  obs[None], torch.randn(1, H, A))
    row = int(top1["rts", "cand_index"][0, 0])
    torch.testing.assert_close(top1["vla_action", "chunk"][0], chunks[row])


def test_batched_rows_without_match_follow_the_base_sampler():
    _, policy = flow_policy()
    obs = torch.eye(OBS)[:3] + 0.0
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs[:1].expand(3, OBS), stored_chunk().expand(3, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory, gamma_sim=0.99)
    noise = torch.randn(3, H, A)
    td = decide(rts, obs, noise)
    assert td["rts", "has_prior"].tolist() == [True, False, False]
    assert td["rts", "t0"][0] < 1.0 and td["rts", "t0"][1:].tolist() == [1.0, 1.0]
    base = base_chunk(policy, obs, noise)
    assert torch.equal(td["vla_action", "chunk"][1:], base[1:])
    assert not torch.allclose(td["vla_action", "chunk"][0], base[0])


def test_unbatched_input():
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(2, OBS) + 0.01 * torch.randn(2, OBS), stored_chunk().expand(2, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory)
    noise = torch.randn(H, A)
    single = decide(rts, obs, noise)
    assert single.batch_size == torch.Size([])
    assert single["vla_action", "chunk"].shape == (H, A)
    assert single["rts", "t0"].shape == () and single["rts", "has_prior"].shape == ()
    batched = decide(rts, obs.unsqueeze(0), noise.unsqueeze(0))
    torch.testing.assert_close(single["vla_action", "chunk"], batched["vla_action", "chunk"][0])
    torch.testing.assert_close(single["rts", "t0"], batched["rts", "t0"][0])


@pytest.mark.parametrize("batched", [False, True])
def test_decisions_run_under_inference_mode_and_return_ordinary_tensors(batched):
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    memory = SuccessMemory(OBS, H, A, float16_search=True)
    memory.extend(obs.expand(4, OBS) + 0.01 * torch.randn(4, OBS), stored_chunk().expand(4, H, A),
                  episode=torch.arange(4))
    seen = []

    class Recording(SuccessRetriever):
        def search(self, query):
            seen.append((torch.is_inference_mode_enabled(), torch.is_grad_enabled()))
            return super().search(query)

    rts = RetrieveThenSteerPolicy(policy, memory, k=2)
    rts.retriever = Recording(memory, k=2)
    noise = torch.randn(H, A)
    obs_in, noise_in = (obs[None], noise[None]) if batched else (obs, noise)
    codes, min_values = memory._float16, type(memory._float16).MIN_VALUES
    type(memory._float16).MIN_VALUES = 0  # the float16 copy is built by this decision's search
    try:
        td = decide(rts, obs_in, noise_in)
    finally:
        type(memory._float16).MIN_VALUES = min_values
    assert seen == [(True, False)]
    assert td["rts", "has_prior"].all()
    for key in rts.out_keys:  # what a collector's buffers and wrappers may update in place
        value = td.get(key)
        assert not value.is_inference(), key
        value.add_(0) if value.dtype != torch.bool else value.logical_or_(value)
    assert codes._codes is not None and not codes._codes.is_inference()
    memory.extend(torch.randn(2, OBS), stored_chunk().expand(2, H, A))  # updates it in place
    rts.inference_mode = False  # the escape hatch: torch.no_grad only, the same chunk
    again = decide(rts, obs_in, noise_in)
    assert seen == [(True, False), (False, False)]
    first = decide(RetrieveThenSteerPolicy(policy, memory, k=2), obs_in, noise_in)
    assert torch.equal(again["vla_action", "chunk"], first["vla_action", "chunk"])


def test_a_failing_decision_leaves_the_input_unchanged():
    _, policy = flow_policy()
    obs = torch.randn(2, OBS)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs, stored_chunk().expand(2, H, A), episode=torch.arange(2))

    class Failing(FlowEulerSampler):
        uses_prior = True

        def __call__(self, *args, **kwargs):
            raise RuntimeError("sampler failed")

    rts = RetrieveThenSteerPolicy(policy, memory, sampler=Failing())
    td = TensorDict({"observation": obs, ("rts", "noise"): torch.randn(2, H, A)}, batch_size=[2])
    before = set(td.keys(True, True))
    with pytest.raises(RuntimeError, match="sampler failed"):
        rts(td)
    assert set(td.keys(True, True)) == before


@pytest.mark.parametrize("batched", [False, True])
def test_entries_a_stage_of_your_own_adds_come_back_too(batched):
    _, policy = flow_policy()
    obs = torch.randn(OBS)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(3, OBS) + 0.01 * torch.randn(3, OBS), stored_chunk().expand(3, H, A))

    class LoggingGuidance(AdaptiveGuidance):
        def forward(self, tensordict):
            sims = tensordict.get(self.tensor_keys.sims)
            tensordict.set(("rts", "mean_sim"), sims.mean(-1))
            tensordict.set(("rts", "log", "top"), sims[..., 0])
            tensordict.set("guidance_calls", torch.ones(sims.shape[:-1]))
            return super().forward(tensordict)

    rts = RetrieveThenSteerPolicy(policy, memory, guidance=LoggingGuidance(s_ref=0.5))
    rts.consistency_filter = None  # replaced without set_keys(): its dtw_r is not written
    obs_in, noise_in = (obs[None], torch.randn(1, H, A)) if batched else (obs, torch.randn(H, A))
    td = decide(rts, obs_in, noise_in)
    shape = (1,) if batched else ()
    assert td["rts", "mean_sim"].shape == shape and td["rts", "log", "top"].shape == shape
    assert td["guidance_calls"].shape == shape and not td["guidance_calls"].is_inference()
    assert ("rts", "dtw_r") not in td.keys(True, True)
    assert td["rts", "has_prior"].all()


def test_a_locked_input_is_refused_before_the_decision_runs():
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(0)
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A), generator=gen)
    td = TensorDict(observation=torch.randn(2, OBS), batch_size=[2]).lock_()
    state = gen.get_state()
    with pytest.raises(RuntimeError, match="the input tensordict is locked"):
        rts(td)
    assert torch.equal(gen.get_state(), state)  # no noise drawn, nothing decided


def test_generator_gives_repeatable_noise():
    _, policy = flow_policy()
    obs = torch.randn(2, OBS)
    outs = []
    for _ in range(2):
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A),
                                      generator=torch.Generator().manual_seed(3))
        outs.append(rts(TensorDict(observation=obs, batch_size=[2]))["vla_action", "chunk"])
    assert torch.equal(outs[0], outs[1])
    noise = torch.randn(2, H, A, generator=torch.Generator().manual_seed(3))
    assert torch.equal(outs[0], base_chunk(policy, obs, noise))


def test_under_multistep_actor_wrapper_on_toy_vla_env():
    env_a, state_dim, steps = 2, 4, 8
    _, policy = flow_policy(obs_dim=state_dim, action_dim=env_a,
                            in_keys=[("observation", "state")])
    memory = SuccessMemory(state_dim, H, env_a)
    gen = torch.Generator().manual_seed(0)
    memory.extend(torch.randn(6, state_dim, generator=gen),
                  0.5 * torch.rand(6, H, env_a, generator=gen))
    rts = RetrieveThenSteerPolicy(policy, memory, generator=torch.Generator().manual_seed(1))
    env = TransformedEnv(ToyVLAEnv(action_dim=env_a, state_dim=state_dim, batch_size=[2], seed=0),
                         InitTracker())
    rollout = env.rollout(steps, MultiStepActorWrapper(rts, n_steps=H))
    actions = rollout["action"]  # [2, steps, A]
    chunks = rollout["vla_action", "chunk"]  # [2, steps, H, A]: the chunk in use at each step
    assert actions.shape == (2, steps, env_a)
    for j in range(steps):
        # chunk rows are consumed in order, one per control step
        assert torch.equal(actions[:, j], chunks[:, j, j % H])
        if j % H:
            assert torch.equal(chunks[:, j], chunks[:, j - 1])  # no re-plan inside a chunk
        else:
            if j:
                assert not torch.equal(chunks[:, j], chunks[:, j - 1])  # a new decision
    # the environment executed exactly those actions (ToyVLAEnv echoes them in the state)
    torch.testing.assert_close(rollout["next", "observation", "state"][..., :env_a], actions)
    # the memory steered those chunks: the same rollout with an empty memory differs
    plain = RetrieveThenSteerPolicy(policy, SuccessMemory(state_dim, H, env_a),
                                    generator=torch.Generator().manual_seed(1))
    env = TransformedEnv(ToyVLAEnv(action_dim=env_a, state_dim=state_dim, batch_size=[2], seed=0),
                         InitTracker())
    unsteered = env.rollout(steps, MultiStepActorWrapper(plain, n_steps=H))
    assert not torch.allclose(unsteered["action"][:, 0], actions[:, 0])


def test_frozen_policy_unchanged_after_deployment():
    actor, policy = flow_policy()
    before_actor, before_policy = parameter_hash(actor), parameter_hash(policy)
    memory = SuccessMemory(OBS, H, A)
    rts = RetrieveThenSteerPolicy(policy, memory, gamma_sim=0.5,
                                  generator=torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)
    centres = torch.randn(3, OBS, generator=gen)
    guided = 0
    for i in range(100):
        obs = centres[torch.randint(0, 3, (2,), generator=gen)] + 0.1 * torch.randn(2, OBS, generator=gen)
        td = rts(TensorDict(observation=obs, batch_size=[2]))
        guided += int(td["rts", "has_prior"].sum())
        # the memory grows with what was executed
        memory.extend(td["rts", "key"], td["vla_action", "chunk"], episode=i)
    assert len(memory) == 200
    assert guided > 100  # most decisions were steered by retrieved successes
    assert parameter_hash(actor) == before_actor
    assert parameter_hash(policy) == before_policy
    assert not policy.training and not actor.training
    assert all(not p.requires_grad for p in policy.parameters())


def test_diffusion_policy_defaults_to_prior_guided_ddim():
    torch.manual_seed(0)
    actor = DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20)
    policy = DiffusionActorAdapter(actor, H, A)
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
    assert type(rts.sampler).__name__ == "PriorGuidedDDIMSampler"
    obs, noise = torch.randn(2, OBS), torch.randn(2, H, A)
    td = decide(rts, obs, noise)
    cond = policy.encode(TensorDict(observation=obs, batch_size=[2]))
    assert torch.equal(td["vla_action", "chunk"], DDIMSampler()(policy, cond, noise))
    with pytest.raises(ValueError, match="diffusion"):
        RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A), sampler="prior_guided_flow")
    RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A), sampler=DDPMSampler())


def test_diffusion_policy_with_matching_memory():
    torch.manual_seed(0)
    actor = DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20)
    policy = DiffusionActorAdapter(actor, H, A)
    obs = torch.randn(OBS)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(3, OBS), stored_chunk().expand(3, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory)
    noise = torch.randn(1, H, A)
    td = decide(rts, obs[None], noise)
    torch.testing.assert_close(td["rts", "prior"][0], stored_chunk())
    assert td["rts", "has_prior"].item() and td["rts", "t0"].item() < 1.0
    cond = policy.encode(TensorDict(observation=obs[None], batch_size=[1]))
    expected = PriorGuidedDDIMSampler()(policy, cond, noise, prior=stored_chunk()[None],
                                        t0=td["rts", "t0"], has_prior=torch.tensor([True]))
    torch.testing.assert_close(td["vla_action", "chunk"], expected)


def test_partial_replans_after_resets():
    # tracking mode: episodes end at different times, so only some envs re-plan at a step
    env_a, state_dim, steps = 2, 4, 12
    _, policy = flow_policy(obs_dim=state_dim, action_dim=env_a,
                            in_keys=[("observation", "state")])
    memory = SuccessMemory(state_dim, H, env_a)
    memory.extend(torch.randn(5, state_dim), 0.3 * torch.randn(5, H, env_a))
    rts = RetrieveThenSteerPolicy(policy, memory, generator=torch.Generator().manual_seed(0))
    env = TransformedEnv(
        ToyVLAEnv(action_dim=env_a, state_dim=state_dim, success_steps=1, success_tol=0.5,
                  batch_size=[3], seed=0),
        InitTracker(),
    )
    rollout = env.rollout(steps, MultiStepActorWrapper(rts, n_steps=H), break_when_any_done=False)
    is_init = rollout["is_init"].squeeze(-1)
    counter = rollout["counter"].squeeze(-1)
    replans = is_init | (counter == 1)
    assert (replans.sum(0) % 3 != 0).any()  # some steps re-plan a strict subset of the envs
    for b in range(3):
        for j in range(steps):
            # the executed action is the chunk row the wrapper's counter points at
            assert torch.equal(rollout["action"][b, j],
                               rollout["vla_action", "chunk"][b, j, counter[b, j] - 1])
            if is_init[b, j]:
                assert counter[b, j] == 1  # a reset starts a fresh chunk


def test_set_keys_renames_the_chunk():
    _, policy = flow_policy()
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A)).set_keys(action_chunk="plan")
    assert "plan" in rts.out_keys
    td = decide(rts, torch.randn(1, OBS), torch.randn(1, H, A))
    assert td["plan"].shape == (1, H, A)
    assert ("vla_action", "chunk") not in td.keys(include_nested=True)


class TestErrors:
    def test_mismatched_memory(self):
        _, policy = flow_policy()
        with pytest.raises(ValueError, match="H="):
            RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H + 1, A))
        with pytest.raises(ValueError, match="A="):
            RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A + 1))

    def test_not_a_generative_policy(self):
        actor, _ = flow_policy()
        with pytest.raises(TypeError, match="GenerativePolicy"):
            RetrieveThenSteerPolicy(actor, SuccessMemory(OBS, H, A))

    def test_wrong_noise_shape(self):
        _, policy = flow_policy()
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
        with pytest.raises(ValueError, match="noise"):
            decide(rts, torch.randn(2, OBS), torch.randn(2, H + 1, A))

    def test_two_batch_dims(self):
        _, policy = flow_policy()
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
        with pytest.raises(ValueError, match="batch"):
            rts(TensorDict(observation=torch.randn(2, 3, OBS), batch_size=[2, 3]))


# --------------------------------------------------------------------------- key contract
class RenamableFlowAdapter(FlowMatchingPolicyAdapter):
    """A FlowMatchingPolicyAdapter that declares its observation key in ``tensor_keys``, the
    adapter protocol RetrieveThenSteerPolicy forwards observation renames to."""

    @dataclasses.dataclass
    class _AcceptedKeys:
        observation: object = "observation"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.tensor_keys = self._AcceptedKeys(observation=self.observation_key)

    def set_keys(self, **kwargs):
        rename_keys(self, kwargs)
        self.observation_key = self.tensor_keys.observation
        self.observation_keys = (self.observation_key,)
        return self


def consistent_memory(obs):
    """Five entries at ``obs`` (all pass the gate); the last chunk disagrees (DTW drops it)."""
    base = stored_chunk()
    chunks = torch.stack([base, base + 0.01, base - 0.01, base + 0.02, -base])
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(5, OBS) + 0.01 * torch.randn(5, OBS, generator=torch.Generator().manual_seed(0)),
                  chunks, episode=torch.arange(5))
    return memory


def written_keys(rts, td_in):
    inputs = set(td_in.keys(True, True))
    out = rts(td_in.clone())
    return out, set(out.keys(True, True)) - inputs


def all_renames(rts, namespace="mine"):
    """Every key the policy declares, moved under ``namespace``."""
    return {name: (namespace, name) for name, value in dataclasses.asdict(rts.tensor_keys).items()
            if value is not None}


@pytest.mark.parametrize("use_dtw", [True, False])
@pytest.mark.parametrize("sampler", ["prior_guided_flow", "flow_euler", "direct_replay"])
@pytest.mark.parametrize("filled", [True, False])
def test_out_keys_are_exactly_what_every_branch_writes(use_dtw, sampler, filled):
    _, policy = flow_policy()
    obs = torch.randn(2, OBS)
    memory = consistent_memory(obs[0]) if filled else SuccessMemory(OBS, H, A)
    rts = RetrieveThenSteerPolicy(policy, memory, sampler=sampler, use_dtw=use_dtw, k=5,
                                  gamma_sim=0.5)
    td = TensorDict({"observation": obs, ("rts", "noise"): torch.randn(2, H, A)}, [2])
    out, written = written_keys(rts, td)
    assert written == set(rts.out_keys)
    assert (("rts", "dtw_r") in written) == use_dtw
    assert len(rts.out_keys) == len(set(rts.out_keys))
    if filled and sampler != "flow_euler":
        assert out["rts", "has_prior"][0]  # the retrieval branch ran
    else:
        # no retrieval: the entries an empty memory gives
        assert not out["rts", "cand_mask"].any() and not out["rts", "has_prior"].any()
        assert torch.equal(out["rts", "sims"], torch.full((2, 5), float("-inf")))
        assert torch.equal(out["rts", "t0"], torch.ones(2))
        assert torch.equal(out["rts", "confidence"], torch.zeros(2))
        assert torch.equal(out["rts", "weights"], torch.zeros_like(out["rts", "sims"]))


def test_retrieval_entries_without_prior_match_an_empty_memory_run():
    # the no-retrieval fill writes what the stages write on an empty memory
    _, policy = flow_policy()
    obs, noise = torch.randn(3, OBS), torch.randn(3, H, A)
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
    filled = decide(rts, obs, noise)
    td = decide(rts, obs, noise).exclude(*[k for k in rts.out_keys if k[0] == "rts" and k[1] != "key"])
    for stage in rts.stages()[1:]:
        td = stage(td)
    for key in rts.out_keys:
        if key[0] == "rts" and key[1] not in ("tokens", "key"):
            assert torch.equal(filled.get(key), td.get(key)), key


@pytest.mark.parametrize("filled", [True, False])
def test_renaming_every_key_reaches_every_stage(filled):
    _, plain = flow_policy()
    actor, _ = flow_policy()
    renamable = RenamableFlowAdapter(actor, H, A)
    obs, noise = torch.randn(2, OBS), torch.randn(2, H, A)
    memory = consistent_memory(obs[0]) if filled else SuccessMemory(OBS, H, A)
    kwargs = dict(k=5, gamma_sim=0.5, generator=torch.Generator().manual_seed(0))

    def stages():
        # evidence guidance and a gate wide enough to pass the toy policy's priors: their keys
        # must follow renames too
        return dict(guidance=EvidenceGuidance(memory, s_ref=0.5, min_episodes=1, full_episodes=1,
                                              spread_low=0.0, spread_high=1e6),
                    agreement_gate=PolicyAgreementGate(low=0.0, high=1e6))

    reference = RetrieveThenSteerPolicy(plain, memory, **kwargs, **stages())
    rts = RetrieveThenSteerPolicy(renamable, memory, **kwargs, **stages())
    renames = all_renames(rts)
    assert set(renames) == {f.name for f in dataclasses.fields(rts.tensor_keys)} - {
        "image", "state", "instruction"}  # the adapter declares only its observation key
    rts.set_keys(**renames)
    # every stage and the adapter hold the new names
    for stage in [*rts.stages(), renamable]:
        for f in dataclasses.fields(stage.tensor_keys):
            assert getattr(stage.tensor_keys, f.name) == ("mine", f.name), (stage, f.name)
    assert rts.in_keys == [("mine", "observation")]
    read_only = ("observation", "noise", "steer")
    assert set(rts.out_keys) == {v for n, v in renames.items() if n not in read_only}

    expected = decide(reference, obs, noise)
    td = TensorDict({("mine", "observation"): obs, ("mine", "noise"): noise}, [2])
    out, written = written_keys(rts, td)
    assert written == set(rts.out_keys)
    assert all(key[0] == "mine" for key in out.keys(True, True))  # nothing at a default key
    if filled:
        assert expected["rts", "has_prior"][0] and not expected["rts", "cand_mask"].all()
    defaults = {"observation": "observation"}
    for name, key in renames.items():
        if name == "steer":
            continue  # read only, and absent here
        default = defaults.get(name, getattr(reference.tensor_keys, name))
        assert torch.equal(out.get(key), expected.get(default)), name
    steered = not torch.equal(out["mine", "action_chunk"], base_chunk(plain, obs, noise))
    assert steered == filled


def test_retrieval_key_and_unbatched_decisions_follow_renames():
    actor, _ = flow_policy()
    obs = torch.randn(OBS)
    rts = RetrieveThenSteerPolicy(RenamableFlowAdapter(actor, H, A), consistent_memory(obs),
                                  gamma_sim=0.5)
    rts.set_keys(**all_renames(rts, "x"))
    td = TensorDict({("x", "observation"): obs, ("x", "noise"): torch.randn(H, A)}, [])
    out = rts(td.clone())
    assert out["x", "t0"].shape == () and bool(out["x", "has_prior"])
    torch.testing.assert_close(rts.retrieval_key(td), out["x", "key"])
    assert "rts" not in out.keys() and "vla_action" not in out.keys()


def test_set_keys_none_restores_the_default_everywhere():
    _, policy = flow_policy()
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A)).set_keys(t0="start", cand_mask="m")
    assert rts.guidance.tensor_keys.t0 == "start" and rts.retriever.tensor_keys.cand_mask == "m"
    assert rts.consistency_filter.tensor_keys.cand_mask == "m" and rts.aggregator.tensor_keys.cand_mask == "m"
    rts.set_keys(t0=None, cand_mask=None)
    assert rts.guidance.tensor_keys.t0 == ("rts", "t0")
    assert all(s.tensor_keys.cand_mask == ("rts", "cand_mask") for s in rts.stages()[1:4])


def test_set_keys_after_replacing_a_stage():
    _, policy = flow_policy()
    obs = torch.randn(1, OBS)
    rts = RetrieveThenSteerPolicy(policy, consistent_memory(obs[0]), gamma_sim=0.5).set_keys(t0="start")
    rts.guidance = AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4)
    assert rts.guidance.tensor_keys.t0 == ("rts", "t0")
    rts.set_keys()
    td = decide(rts, obs, torch.randn(1, H, A))
    torch.testing.assert_close(td["start"], torch.tensor([0.4]))
    assert ("rts", "t0") not in td.keys(True)


def test_set_keys_errors():
    _, policy = flow_policy()
    rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
    with pytest.raises(ValueError, match="valid keys"):
        rts.set_keys(t0="x", not_a_key="y")
    assert rts.tensor_keys.t0 == ("rts", "t0")  # nothing changed
    with pytest.raises(ValueError, match="FlowMatchingPolicyAdapter.*'observation'"):
        rts.set_keys(observation=("my", "obs"), t0="x")
    assert rts.tensor_keys.t0 == ("rts", "t0") and rts.tensor_keys.observation is None
    actor, _ = flow_policy()
    renamable = RetrieveThenSteerPolicy(RenamableFlowAdapter(actor, H, A), SuccessMemory(OBS, H, A))
    assert renamable.tensor_keys.observation == "observation"
    with pytest.raises(ValueError, match="'state'"):
        renamable.set_keys(state=("my", "state"))


class CountingFlow(FlowMatchingPolicyAdapter):
    """A flow adapter that counts its velocity evaluations."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def velocity(self, x, t, cond):
        self.calls += 1
        return super().velocity(x, t, cond)


@pytest.mark.parametrize("near", [True, False])
def test_agreement_gate_drops_priors_the_policy_disagrees_with_at_no_extra_cost(near):
    actor, plain = flow_policy()
    policy = CountingFlow(actor, H, A)
    obs, noise = torch.randn(1, OBS), torch.randn(1, H, A)
    # the policy's own mean action for obs (flow_mean_action on its t = 1 velocity)
    cond = plain.encode(TensorDict(observation=obs, batch_size=[1]))
    mean = plain.unnormalize(noise - plain.velocity(noise, torch.ones(1), cond))[0]
    chunk = mean + (0.01 if near else 3.0)  # stored as a success at this observation
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(5, OBS), chunk.expand(5, H, A), episode=torch.arange(5))
    gate = PolicyAgreementGate(low=0.15, high=0.30, num_steps=policy.num_steps,
                               action_transform=policy.normalize)
    rts = RetrieveThenSteerPolicy(policy, memory, k=5, gamma_sim=0.5, agreement_gate=gate,
                                  guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4))
    td = decide(rts, obs, noise)
    delta = (plain.normalize(chunk) - plain.normalize(mean)).pow(2).mean().sqrt()
    torch.testing.assert_close(td["rts", "agreement"], delta.reshape(1), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(td["rts", "mean_action"], mean.unsqueeze(0))
    if near:
        # full agreement: the guidance's t0 stands, 1 + ceil(0.4 N) evaluations (< N)
        assert td["rts", "has_prior"].item() and td["rts", "t0"].item() == pytest.approx(0.4)
        assert policy.calls == 1 + 4
        assert not torch.equal(td["vla_action", "chunk"], base_chunk(plain, obs, noise))
    else:
        # a prior from elsewhere: the base sampler bit for bit, N evaluations as the base
        assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0
        assert policy.calls == policy.num_steps
        assert torch.equal(td["vla_action", "chunk"], base_chunk(plain, obs, noise))


def test_agreement_gate_needs_a_sampler_with_a_first_evaluation():
    _, policy = flow_policy()
    with pytest.raises(ValueError, match="first velocity.*first denoised estimate"):
        RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A), sampler="direct_replay",
                                agreement_gate=PolicyAgreementGate())
    torch.manual_seed(0)
    diffusion = DiffusionActorAdapter(DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20), H, A)
    with pytest.raises(ValueError, match="DDPMSampler sampler has none"):
        RetrieveThenSteerPolicy(diffusion, SuccessMemory(OBS, H, A), sampler=DDPMSampler(),
                                agreement_gate=PolicyAgreementGate())


class CountingDiffusion(DiffusionActorAdapter):
    """A diffusion adapter that counts its denoiser evaluations."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def denoise(self, x, n, cond):
        self.calls += 1
        return super().denoise(x, n, cond)


@pytest.mark.parametrize("near", [True, False])
def test_agreement_gate_on_ddim_reads_the_first_denoised_estimate_at_no_extra_cost(near):
    torch.manual_seed(0)
    actor = DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20)
    plain, policy = DiffusionActorAdapter(actor, H, A), CountingDiffusion(actor, H, A)
    obs, noise = torch.randn(1, OBS), torch.randn(1, H, A)
    cond = plain.encode(TensorDict(observation=obs, batch_size=[1]))
    sampler = PriorGuidedDDIMSampler()  # grid 0, 2, ..., 18 of T = 20
    # x0_hat = (x - sqrt(1 - abar) eps) / sqrt(abar) at the top grid step, from pure noise
    abar = plain.alphas_cumprod[18].double()
    eps = plain.denoise(noise, torch.tensor([18]), cond)
    mean = ((noise - (1 - abar).sqrt() * eps) / abar.sqrt()).float()[0]
    chunk = mean + (0.01 if near else 3.0)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(5, OBS), chunk.expand(5, H, A), episode=torch.arange(5))
    gate = PolicyAgreementGate(low=0.15, high=0.30, num_steps=10, action_transform=policy.normalize,
                               step_count=lambda t0: sampler.start_steps(t0, 20, 20))
    rts = RetrieveThenSteerPolicy(policy, memory, k=5, gamma_sim=0.5, agreement_gate=gate,
                                  sampler=sampler, guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4))
    td = decide(rts, obs, noise)
    torch.testing.assert_close(td["rts", "mean_action"], mean.unsqueeze(0), rtol=1e-5, atol=1e-5)
    base = DDIMSampler()(plain, cond, noise)
    if near:
        # t0 = 0.4: n0 = 7, the grid step closest is 6 (index 3): 1 + 4 evaluations (< 10)
        assert td["rts", "has_prior"].item() and td["rts", "t0"].item() == pytest.approx(0.4)
        assert policy.calls == 1 + 4
        assert not torch.equal(td["vla_action", "chunk"], base)
    else:
        # a prior from elsewhere: the base chain bit for bit, with its 10 evaluations
        assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0
        assert policy.calls == 10
        assert torch.equal(td["vla_action", "chunk"], base)


def test_agreement_gate_step_count_follows_the_ddim_grid():
    gate = PolicyAgreementGate(num_steps=10, step_count=lambda t0: DDIMSampler().start_steps(t0, 100, 10))
    # n0 = round(100 t0) - 1; the closest grid step (the lower one on a tie) saves one only
    # from n0 = 85 down (t0 = 0.87: n0 = 86, step 90, no step saved)
    t0 = torch.tensor([1.0, 0.9, 0.87, 0.86, 0.5])
    assert gate.saves_a_step(t0).tolist() == [False, False, False, True, True]
    with pytest.raises(ValueError, match="step_count needs num_steps"):
        PolicyAgreementGate(step_count=lambda t0: t0)


def test_the_guards_switch_drops_the_prior_whatever_the_guidance():
    _, policy = flow_policy()
    obs, noise = torch.randn(2, OBS), torch.randn(2, H, A)
    rts = RetrieveThenSteerPolicy(policy, consistent_memory(obs[0]), k=5, gamma_sim=0.5,
                                  guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4))
    td = TensorDict({"observation": obs[:1].expand(2, OBS), ("rts", "noise"): noise,
                     ("rts", "steer"): torch.tensor([True, False])}, [2])
    td = rts(td)
    assert td["rts", "has_prior"].tolist() == [True, False]
    assert td["rts", "t0"].tolist() == [pytest.approx(0.4), 1.0]
    base = base_chunk(policy, obs[:1].expand(2, OBS), noise)
    assert torch.equal(td["vla_action", "chunk"][1], base[1])
    assert not torch.equal(td["vla_action", "chunk"][0], base[0])


class Counting:
    """Mixin: counts ``forward`` calls of a stage."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def forward(self, tensordict):
        self.calls += 1
        return super().forward(tensordict)


class CountingDTW(Counting, DTWConsistencyFilter):
    pass


def counting_dtw(rts, policy):
    """``rts`` with its DTW filter replaced by a :class:`CountingDTW` (same settings)."""
    rts.consistency_filter = CountingDTW(kappa=2.0, action_transform=policy.normalize)
    rts.set_keys()
    return rts


def test_agreement_filter_drops_far_candidates_and_skips_dtw_when_none_is_left():
    actor, plain = flow_policy()
    obs, noise = torch.randn(1, OBS), torch.randn(1, H, A)
    cond = plain.encode(TensorDict(observation=obs, batch_size=[1]))
    mean = plain.unnormalize(noise - plain.velocity(noise, torch.ones(1), cond))[0]
    memory = SuccessMemory(OBS, H, A)
    # two candidates near the policy's mean action, three far from it
    chunks = torch.stack([mean, mean + 0.01, mean + 3.0, mean - 3.0, mean + 4.0])
    memory.extend(obs.expand(5, OBS), chunks, episode=torch.arange(5))

    def filtered(memory):
        return counting_dtw(RetrieveThenSteerPolicy(
            plain, memory, k=5, gamma_sim=0.5, agreement_filter=PolicyAgreementFilter(
                high=0.3, action_transform=plain.normalize),
            guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4)), plain)

    rts = filtered(memory)
    td = decide(rts, obs, noise)
    kept = td["rts", "cand_actions"][0][td["rts", "cand_mask"][0]]
    assert kept.shape[0] == 2 and (kept - mean).abs().max() <= 0.01 + 1e-6
    assert rts.consistency_filter.calls == 1 and td["rts", "has_prior"].item()
    # a memory whose candidates all disagree: no DTW, no aggregation, the base chunk
    far = SuccessMemory(OBS, H, A)
    far.extend(obs.expand(3, OBS), chunks[2:], episode=torch.arange(3))
    rts = filtered(far)
    td = decide(rts, obs, noise)
    assert rts.consistency_filter.calls == 0 and not td["rts", "has_prior"].any()
    assert not td["rts", "cand_mask"].any() and td["rts", "t0"].item() == 1.0
    assert torch.equal(td["vla_action", "chunk"], base_chunk(plain, obs, noise))


@pytest.mark.parametrize("episodes", [2, 3])
def test_dtw_is_skipped_when_too_few_source_episodes_are_left(episodes):
    _, plain = flow_policy()
    obs, noise = torch.randn(1, OBS), torch.randn(1, H, A)
    memory = SuccessMemory(OBS, H, A)  # five entries ...
    chunk = stored_chunk()
    memory.extend(obs.expand(5, OBS), torch.stack([chunk + 0.01 * i for i in range(5)]),
                  episode=torch.arange(5) % episodes)  # ... from 2 or 3 episodes
    rts = counting_dtw(RetrieveThenSteerPolicy(
        plain, memory, k=5, gamma_sim=0.5,
        guidance=EvidenceGuidance(memory, s_ref=0.5, min_episodes=3, full_episodes=3,
                                  spread_low=0.0, spread_high=1e6, fixed_t0=0.4)), plain)
    td = decide(rts, obs, noise)
    assert rts.consistency_filter.calls == (1 if episodes == 3 else 0)
    assert td["rts", "has_prior"].item() == (episodes == 3)
    assert td["rts", "source_episodes"].item() == episodes  # logged also where skipped
    if episodes == 2:
        assert torch.equal(td["vla_action", "chunk"], base_chunk(plain, obs, noise))


def test_agreement_gate_online_scale_is_the_policys_own_spread():
    actor, policy = flow_policy()
    obs = torch.randn(1, OBS)
    cond = policy.encode(TensorDict(observation=obs, batch_size=[1]))
    noise = torch.randn(1, H, A)
    mean = policy.unnormalize(noise - policy.velocity(noise, torch.ones(1), cond))[0]
    memory = SuccessMemory(OBS, H, A)
    memory.extend(obs.expand(5, OBS), mean.expand(5, H, A), episode=torch.arange(5))
    gate = PolicyAgreementGate(low=0.15, high=0.30, num_steps=policy.num_steps,
                               action_transform=policy.normalize, calibrate=2)
    rts = RetrieveThenSteerPolicy(policy, memory, k=5, gamma_sim=0.5, agreement_gate=gate,
                                  guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=0.4))
    spreads = []
    for step in range(3):
        td = decide(rts, obs, noise)
        if step < 2:
            # not calibrated yet: no prior passes, the chunk is the policy's own
            assert not td["rts", "has_prior"].item()
            own = td["vla_action", "chunk"]
            spreads.append(float((policy.normalize(own) - policy.normalize(td["rts", "mean_action"]))
                                 .pow(2).mean().sqrt()))
            assert torch.equal(own, base_chunk(policy, obs, noise))
    # the scale after two own chunks: their median distance, twice that as the upper bound
    low, high = gate.scale()
    assert low == pytest.approx(float(torch.tensor(spreads).median()), rel=1e-5)
    assert high == pytest.approx(2 * low, rel=1e-5)
    assert td["rts", "has_prior"].item()  # the prior is the mean action itself: distance 0
    assert gate._spread == pytest.approx(spreads)  # steered decisions are not observed


class ThreadRecordingRetriever(SuccessRetriever):
    """The stock retriever (its own ``forward``), recording which thread ran each search once
    it has finished (after ``delay`` seconds more) and the torch threads it ran on."""

    def __init__(self, *args, delay=0.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.threads, self.torch_threads, self.delay = [], [], delay

    def search(self, query):
        found = super().search(query)
        time.sleep(self.delay)
        self.torch_threads.append(torch.get_num_threads())
        self.threads.append(threading.current_thread().name)
        return found


def _rts_with_gate(policy, memory, kind, background, retriever=None, *, fixed_t0=0.4,
                   gate_steps=10, agreement_filter=None):
    gate = PolicyAgreementGate(low=0.15, high=0.30, num_steps=gate_steps,
                               action_transform=policy.normalize)
    sampler = "prior_guided_flow" if kind == "flow" else "prior_guided_ddim"
    rts = RetrieveThenSteerPolicy(policy, memory, k=5, gamma_sim=0.5, agreement_gate=gate,
                                  agreement_filter=agreement_filter,
                                  sampler=sampler, background_search=background,
                                  guidance=AdaptiveGuidance(s_ref=0.5, fixed_t0=fixed_t0))
    if retriever is not None:
        rts.retriever = retriever
        rts.set_keys()
    return rts


@pytest.mark.parametrize("kind", ["flow", "ddim"])
def test_background_search_decides_as_the_serial_search(kind):
    if kind == "flow":
        _, policy = flow_policy()
    else:
        torch.manual_seed(0)
        policy = DiffusionActorAdapter(DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20),
                                       H, A)
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(6, OBS, generator=gen)
    noise = torch.randn(6, H, A, generator=gen)
    memory = SuccessMemory(OBS, H, A)
    # rows 0-2 have matching entries near and far from the policy's own action, 3-5 none
    cond = policy.encode(TensorDict(observation=obs[:3], batch_size=[3]))
    near = policy.unnormalize(torch.zeros(3, H, A)) if kind == "ddim" else policy.unnormalize(
        noise[:3] - policy.velocity(noise[:3], torch.ones(3), cond))
    chunks = torch.cat([near[:2] + 0.01, near[2:] + 3.0])
    memory.extend(obs[:3].repeat(4, 1), chunks.repeat(4, 1, 1), episode=torch.arange(12))
    serial = _rts_with_gate(policy, memory, kind, False)
    recorder = ThreadRecordingRetriever(memory, k=5, gamma_sim=0.5)
    background = _rts_with_gate(policy, memory, kind, True, recorder)
    a, b = decide(serial, obs, noise), decide(background, obs, noise)
    assert recorder.threads == ["rts-search_0"]  # the search ran on the worker thread
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    if kind == "flow":
        assert a["rts", "has_prior"].tolist() == [True, True, False, False, False, False]


def test_background_search_through_the_index_and_a_task_decides_as_the_serial_search():
    """The approximate index in use, a task mask (its exact fallback where the index finds too
    few valid rows), and the caller's torch thread count on the worker."""
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(5)
    memory = SuccessMemory(OBS, H, A, index=ApproximateKeyIndex(min_size=30, nprobe=2))
    keys = torch.randn(60, OBS, generator=gen)
    memory.extend(keys[:40], torch.randn(40, H, A, generator=gen), episode=torch.arange(40),
                  task="lift")
    memory.extend(keys[40:], torch.randn(20, H, A, generator=gen),
                  episode=torch.arange(40, 60), task="insert")
    assert memory.index.ready(memory)
    obs = keys[[0, 3, 45, 50]] + 0.01 * torch.randn(4, OBS, generator=gen)
    noise = torch.randn(4, H, A, generator=gen)
    threads = torch.get_num_threads()
    try:
        for task in (None, "insert"):
            serial = _rts_with_gate(policy, memory, "flow", False)
            recorder = ThreadRecordingRetriever(memory, k=5, gamma_sim=0.5, task=task)
            background = _rts_with_gate(policy, memory, "flow", True, recorder)
            serial.retriever.task = task
            assert background._search_in_background(None)
            for n in (1, 2):  # the worker follows the caller's thread count
                torch.set_num_threads(n)
                a, b = decide(serial, obs, noise), decide(background, obs, noise)
                for key in a.keys(True, True):
                    assert torch.equal(a[key], b[key]), (task, key)
            assert recorder.threads == ["rts-search_0"] * 2 and recorder.torch_threads == [1, 2]
    finally:
        torch.set_num_threads(threads)


class _CountingVelocity:
    """Wraps a policy's ``velocity``: counts its calls, and those made while ``busy()``."""

    def __init__(self, policy, busy):
        self.velocity, self.busy, self.calls, self.during = policy.velocity, busy, 0, 0

    def __call__(self, *args):
        self.calls += 1
        self.during += bool(self.busy())
        return self.velocity(*args)


def _own_action(policy, obs, noise):
    """The flow policy's own (mean) action from ``noise``: what the agreement gate compares."""
    cond = policy.encode(TensorDict(observation=obs, batch_size=obs.shape[:1]))
    return policy.unnormalize(noise - policy.velocity(noise, torch.ones(len(obs)), cond))


def test_base_steps_during_a_slow_search_decide_as_waiting_for_it():
    """While the background search runs, the base schedule's Euler steps go on: kept by a
    decision without a prior (no evaluation taken twice), dropped by one that steers, and
    taken only where the last such decision did not steer; every entry is the serial
    decision's. (The memory searches its approximate index: one cell, so it finds what the
    exact search finds.)"""
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(2, OBS, generator=gen)
    noise = torch.randn(2, H, A, generator=gen)
    memory = SuccessMemory(OBS, H, A, index=ApproximateKeyIndex(min_size=4, nlist=1))
    near = _own_action(policy, obs[:1], noise[:1])
    memory.extend(obs[:1].repeat(4, 1), near.repeat(4, 1, 1) + 0.01, episode=torch.arange(4))
    assert memory.index.ready(memory)
    serial = _rts_with_gate(policy, memory, "flow", False)
    recorders = [ThreadRecordingRetriever(memory, k=5, gamma_sim=0.5, delay=0.2) for _ in "ab"]
    stepping = _rts_with_gate(policy, memory, "flow", True, recorders[0])
    waiting = _rts_with_gate(policy, memory, "flow", True, recorders[1])
    waiting.base_steps_during_search = False
    assert stepping._steps_during_search() and not waiting._steps_during_search()
    # row 0 steers (t0 = 0.4), row 1 finds nothing; the steps are taken after a decision
    # that did not steer (the first one too)
    rows = [1, 1, 0, 0, 1, 1]
    stepped = [True, True, True, False, False, True]
    for row, steps in zip(rows, stepped):
        steered = row == 0
        a = decide(serial, obs[row:row + 1], noise[row:row + 1])
        assert a["rts", "has_prior"].item() is steered
        for rts, recorder, taken in ((stepping, recorders[0], 9 * steps), (waiting, recorders[1], 0)):
            done = len(recorder.threads)
            counter = _CountingVelocity(
                policy, lambda r=recorder, n=done: len(r.threads) == n)
            policy.velocity = counter
            try:
                b = decide(rts, obs[row:row + 1], noise[row:row + 1])
            finally:
                del policy.velocity
            for key in a.keys(True, True):
                assert torch.equal(a[key], b[key]), (row, key)
            # the first evaluation and (stepping) the 9 base steps ran during the 0.2 s search
            assert counter.during == 1 + taken
            # steered at t0 = 0.4: 4 steps from the prior (the base steps dropped); without a
            # prior the base steps are the chunk: 10 evaluations in all, as the base sampler
            assert counter.calls == (1 + taken + 4 if steered else 10)
        assert stepping._steered_last is steered


@pytest.mark.parametrize("fixed_t0", [0.4, 1.0])
def test_base_steps_during_the_search_alone_decide_mixed_batches_as_the_serial_search(
        fixed_t0, monkeypatch):
    """With the agreement filter only the search runs in the background (the filter reads the
    mean action before DTW); batches mixing rows that steer, rows the gate drops and rows
    without a match, and priors at t0 = 1 (their start is the noise: the run is finished).
    Every entry is the serial decision's."""
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(7)
    obs = torch.randn(4, OBS, generator=gen)
    noise = torch.randn(4, H, A, generator=gen)
    memory = SuccessMemory(OBS, H, A, index=ApproximateKeyIndex(min_size=4, nlist=1))
    own = _own_action(policy, obs[:2], noise[:2])
    # row 0: entries near the policy's own action; row 1: far from it (the gate drops them);
    # rows 2-3: nothing similar
    actions = torch.cat([own[:1].repeat(3, 1, 1) + 0.01, own[1:].repeat(3, 1, 1) + 5.0])
    memory.extend(obs[:2].repeat_interleave(3, 0), actions, episode=torch.arange(6))

    def make(background, retriever=None):
        return _rts_with_gate(
            policy, memory, "flow", background, retriever, fixed_t0=fixed_t0,
            gate_steps=None if fixed_t0 == 1.0 else 10,
            agreement_filter=PolicyAgreementFilter(high=1e6, action_transform=policy.normalize))

    serial = make(False)
    recorder = ThreadRecordingRetriever(memory, k=5, gamma_sim=0.5, delay=0.05)
    stepping = make(True, recorder)
    assert not stepping._prior_in_background(None) and stepping._search_in_background(None)
    finished = []
    original = PriorGuidedFlowSampler.__call__

    def call(sampler, *args, base_run=None, **kwargs):
        out = original(sampler, *args, base_run=base_run, **kwargs)
        finished.append(base_run is not None and out is base_run.x)  # the run's own state
        return out

    monkeypatch.setattr(PriorGuidedFlowSampler, "__call__", call)
    for rows in ([3, 2], [0, 1, 2, 3], [2, 3], [1, 0], [0]):
        stepping._steered_last = False  # take the steps in every decision
        a = decide(serial, obs[rows], noise[rows])
        b = decide(stepping, obs[rows], noise[rows])
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), (rows, key)
        steered = bool((a["rts", "has_prior"] & (a["rts", "t0"] < 1)).any())
        # the base run is finished (it is the chunk) exactly where no row steers
        assert finished[-1] is not steered
        if 0 in rows:  # row 0 keeps its prior: at t0 = 1 it starts from the noise
            assert a["rts", "has_prior"][rows.index(0)].item() is True
            assert steered is (fixed_t0 < 1)
    assert recorder.threads == ["rts-search_0"] * 5


def test_base_steps_during_the_search_only_with_the_shipped_prior_guided_flow_sampler():
    """And only where the memory searches its approximate index: an exact memory's background
    job (the whole prior at this size) holds the GIL, which the steps' torch calls would slow."""
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A, index=ApproximateKeyIndex(min_size=8, nlist=1))
    memory.extend(torch.randn(7, OBS), torch.randn(7, H, A), episode=torch.arange(7))
    rts = _rts_with_gate(policy, memory, "flow", True)
    assert rts._search_in_background(None) and not rts._steps_during_search()  # exact yet
    memory.extend(torch.randn(1, OBS), torch.randn(1, H, A), episode=torch.arange(7, 8))
    assert memory.index.ready(memory) and rts._steps_during_search()
    exact = SuccessMemory(OBS, H, A)
    exact.extend(torch.randn(8, OBS), torch.randn(8, H, A), episode=torch.arange(8))
    assert not _rts_with_gate(policy, exact, "flow", True)._steps_during_search()

    class MySampler(PriorGuidedFlowSampler):
        pass

    rts.sampler = MySampler()  # its __call__ may not take a base run
    assert not rts._steps_during_search()
    torch.manual_seed(0)
    diffusion = DiffusionActorAdapter(DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=20),
                                      H, A)
    assert not _rts_with_gate(diffusion, memory, "ddim", True)._steps_during_search()


def test_a_hooked_or_replaced_retriever_runs_on_the_calling_thread():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(8, OBS), torch.randn(8, H, A), episode=torch.arange(8))
    rts = _rts_with_gate(policy, memory, "flow", True)
    assert rts._search_in_background(None)
    calls = []
    handle = rts.retriever.register_forward_hook(lambda module, args, out: calls.append(1))
    assert not rts._search_in_background(None)
    decide(rts, torch.randn(1, OBS), torch.randn(1, H, A))
    assert calls == [1]  # the hook saw the retrieval
    handle.remove()
    rts.retriever.forward = lambda td: SuccessRetriever.forward(rts.retriever, td)
    assert not rts._search_in_background(None)


def _stage_threads(rts):
    """Records the thread each stage after retrieval ran on."""
    seen = []
    for name in ("consistency_filter", "guidance", "aggregator", "agreement_gate"):
        stage = getattr(rts, name)
        stage.register_forward_hook(
            lambda module, args, out, name=name: seen.append((name, threading.current_thread().name)))
    return seen


def test_without_an_agreement_filter_the_whole_prior_is_built_in_the_background():
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(3)
    obs, noise = torch.randn(2, OBS, generator=gen), torch.randn(2, H, A, generator=gen)
    memory = SuccessMemory(OBS, H, A)
    cond = policy.encode(TensorDict(observation=obs, batch_size=[2]))
    near = policy.unnormalize(noise - policy.velocity(noise, torch.ones(2), cond))  # mean action
    memory.extend(obs.repeat(3, 1), near.repeat(3, 1, 1) + 0.01 * torch.randn(6, H, A, generator=gen),
                  episode=torch.arange(6))
    serial, background = (_rts_with_gate(policy, memory, "flow", flag) for flag in (False, True))
    assert background._prior_in_background(None) and not serial._prior_in_background(None)
    seen = _stage_threads(background)
    td = TensorDict({"observation": obs, ("rts", "noise"): noise, ("rts", "mine"): obs},
                    batch_size=[2])
    a, b = serial(td.clone()), background(td.clone())
    # DTW, guidance and aggregation on the worker; the gate after the first evaluation, here
    assert seen == [("consistency_filter", "rts-search_0"), ("guidance", "rts-search_0"),
                    ("aggregator", "rts-search_0"), ("agreement_gate", "MainThread")]
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
        assert not b[key].is_inference(), key  # the worker's entries leave as ordinary tensors
    assert b["rts", "has_prior"].all()  # the prior came back and the gate passed it
    # with the agreement filter (it reads the mean action before DTW) only the search moves
    filtered = _rts_with_gate(policy, memory, "flow", True)
    filtered.agreement_filter = PolicyAgreementFilter(high=1e6, action_transform=policy.normalize)
    filtered.set_keys()
    assert filtered._search_in_background(None) and not filtered._prior_in_background(None)
    seen = _stage_threads(filtered)
    filtered(td.clone())
    assert {thread for _, thread in seen} == {"MainThread"}


def test_a_background_prior_ignores_a_stale_mean_action_in_the_input():
    """step_mdp keeps the last decision's ("rts", ...) entries in the next input: the worker's
    copy must not bring the old mean action back over the one the gate reads."""
    from torchrl.envs.utils import step_mdp

    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(3)
    obs, noise = torch.randn(2, OBS, generator=gen), torch.randn(2, H, A, generator=gen)
    memory = SuccessMemory(OBS, H, A)
    cond = policy.encode(TensorDict(observation=obs, batch_size=[2]))
    near = policy.unnormalize(noise - policy.velocity(noise, torch.ones(2), cond))
    memory.extend(obs.repeat(3, 1), near.repeat(3, 1, 1) + 0.01 * torch.randn(6, H, A, generator=gen),
                  episode=torch.arange(6))
    later = obs + 0.05 * torch.randn(2, OBS, generator=gen)
    out = {}
    for flag in (False, True):
        rts = _rts_with_gate(policy, memory, "flow", flag)
        td = rts(TensorDict({"observation": obs, ("rts", "noise"): noise}, [2]))
        td.set("next", TensorDict({"observation": later}, [2]))
        td = step_mdp(td).set(("rts", "noise"), noise.flip(0))  # what env.rollout does
        assert ("rts", "mean_action") in td.keys(True)
        out[flag] = rts(td)
    for key in out[False].keys(True, True):
        assert torch.equal(out[False][key], out[True][key]), key


class FailingAggregator(EliteAggregator):
    def forward(self, tensordict):
        raise RuntimeError("the aggregation failed")


def test_a_stage_failing_in_the_background_fails_the_decision_and_writes_nothing():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    obs = torch.randn(1, OBS)
    memory.extend(obs.repeat(3, 1), torch.zeros(3, H, A), episode=torch.arange(3))
    rts = _rts_with_gate(policy, memory, "flow", True)
    rts.aggregator = FailingAggregator(rts.aggregator.layout)
    rts.set_keys()
    td = TensorDict({"observation": obs, ("rts", "noise"): torch.randn(1, H, A)}, [1])
    before = set(td.keys(True, True))
    with pytest.raises(RuntimeError, match="the aggregation failed"):
        rts(td)
    assert set(td.keys(True, True)) == before


def test_background_search_runs_where_it_pays():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(40, OBS), torch.randn(40, H, A), episode=torch.arange(40))
    auto = _rts_with_gate(policy, memory, "flow", None)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert not auto._search_in_background(None)  # 200 key values: a hand-off costs more
        auto.BACKGROUND_SEARCH_MIN_VALUES = 40 * OBS
        cores = len(os.sched_getaffinity(0))
        assert spare_core() == (cores >= 2)
        assert auto._search_in_background(None) == spare_core()
        assert not auto._search_in_background(torch.tensor([False]))  # no retrieval at all
        torch.set_num_threads(max(1, cores // 2 + 1))
        assert not auto._search_in_background(None)  # no room for a second set of threads
        auto.BACKGROUND_SEARCH_MIN_VALUES = 1 << 20
        indexed = SuccessMemory(OBS, H, A, index=ApproximateKeyIndex(min_size=30))
        indexed.extend(torch.randn(40, OBS), torch.randn(40, H, A), episode=torch.arange(40))
        torch.set_num_threads(1)
        # 200 key values, but the index is in use
        assert _rts_with_gate(policy, indexed, "flow", None)._search_in_background(None) == (
            cores >= 2)
    finally:
        torch.set_num_threads(threads)
    assert not _rts_with_gate(policy, memory, "flow", False)._search_in_background(None)
    plain = RetrieveThenSteerPolicy(policy, memory, background_search=True)
    assert not plain._search_in_background(None)  # no evaluation comes before retrieval
    for bad in ("yes", 0, 1.0):
        with pytest.raises(ValueError, match="background_search must be None, True or False"):
            RetrieveThenSteerPolicy(policy, memory, background_search=bad)


class FailingFlow(FlowMatchingPolicyAdapter):
    def velocity(self, x, t, cond):
        raise RuntimeError("the policy failed")


def test_a_failing_first_evaluation_waits_for_the_background_search():
    actor, _ = flow_policy()
    policy = FailingFlow(actor, H, A)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(8, OBS), torch.randn(8, H, A), episode=torch.arange(8))
    # a search slower than the failing evaluation: without the wait it would still run
    recorder = ThreadRecordingRetriever(memory, k=5, gamma_sim=0.5, delay=0.3)
    rts = _rts_with_gate(policy, memory, "flow", True, recorder)
    with pytest.raises(RuntimeError, match="the policy failed"):
        decide(rts, torch.randn(1, OBS), torch.randn(1, H, A))
    # the search had finished when the error came out: nothing of the decision runs on
    assert recorder.threads == ["rts-search_0"]


def test_a_forked_child_gets_its_own_background_thread():
    ctx = multiprocessing.get_context("fork")
    background_worker().submit(lambda: None).result()  # the parent's thread exists
    with ctx.Pool(1) as pool:
        name, pid = pool.apply(_child_runs_on_its_worker)
    assert name == "rts-search_0" and pid != os.getpid()


def _child_runs_on_its_worker():
    return background_worker().submit(
        lambda: (threading.current_thread().name, os.getpid())).result(timeout=10)
