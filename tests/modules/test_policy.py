"""RetrieveThenSteerPolicy end to end on real TorchRL actors, memories and environments."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import DiffusionActor, FlowMatchingPolicy, MultiStepActorWrapper

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import (
    DDIMSampler,
    DDPMSampler,
    DirectReplay,
    FlowEulerSampler,
    PriorGuidedDDIMSampler,
    PriorGuidedFlowSampler,
    RetrieveThenSteerPolicy,
)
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
