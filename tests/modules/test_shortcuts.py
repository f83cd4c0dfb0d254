"""The RtS policy's shortcuts: the chunks of the full pipeline, run only where they can matter.

The policy drops, before DTW, the decisions that cannot get a prior (steering switch off,
too few source episodes, a guidance ``t0_floor`` that saves no Euler step under the agreement
gate), runs the guidance before the aggregation and aggregates only where a prior is kept.
Every test here compares with the paper's pipeline run stage by stage without a shortcut.
"""

import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import (
    AdaptiveGuidance,
    EliteAggregator,
    EvidenceGuidance,
    PolicyAgreementGate,
    RetrieveThenSteerPolicy,
    SuccessRetriever,
)
from tests.modules.test_policy import (
    OBS,
    A,
    Counting,
    CountingDTW,
    H,
    base_chunk,
    decide,
    flow_policy,
)


class CountingAggregator(Counting, EliteAggregator):
    pass


class CountingRetriever(Counting, SuccessRetriever):
    pass


def counted(rts):
    """``rts`` with counting DTW filter, aggregator and retriever (same settings)."""
    rts.consistency_filter = CountingDTW(kappa=rts.consistency_filter.kappa,
                                         action_transform=rts.policy.normalize)
    rts.aggregator = CountingAggregator(rts.aggregator.layout, tau=rts.aggregator.tau)
    rts.retriever = CountingRetriever(rts.memory, k=rts.retriever.k,
                                      gamma_sim=rts.retriever.gamma_sim)
    rts.set_keys()
    return rts


def reference(rts, obs, noise, steer=None):
    """The paper's pipeline stage by stage, every stage on every decision (no shortcut)."""
    policy, keys = rts.policy, rts.tensor_keys
    td = TensorDict({"observation": obs}, obs.shape[:1])
    cond = policy.encode(td)
    td.set(keys.tokens, cond.get("tokens"))
    rts.key_encoder(td)
    first = policy.velocity(noise, noise.new_ones(noise.shape[0]), cond)
    td.set(keys.mean_action, policy.unnormalize(noise - first))
    if steer is not None:
        td.set(keys.steer, steer)
    for stage in (rts.retriever, rts.agreement_filter, rts.consistency_filter, rts.aggregator,
                  rts.guidance):
        if stage is not None:
            stage(td)
    if steer is not None:
        has = td.get(keys.has_prior) & steer
        td.set(keys.has_prior, has)
        td.set(keys.t0, torch.where(has, td.get(keys.t0), torch.ones_like(td.get(keys.t0))))
    if rts.agreement_gate is not None:
        rts.agreement_gate(td)
    extra = {} if rts.agreement_gate is None else {"first_velocity": first}
    x = rts.sampler(policy, cond, noise, prior=policy.normalize(td.get(keys.prior)),
                    t0=td.get(keys.t0), has_prior=td.get(keys.has_prior), **extra)
    return policy.unnormalize(x), td


def mixed_memory(policy, obs, noise):
    """Entries at ``obs[0]`` from 4 episodes, half of them near the policy's mean action there
    (the agreement gate keeps their prior), and entries at ``obs[1]`` from 2 episodes."""
    cond = policy.encode(TensorDict(observation=obs, batch_size=obs.shape[:1]))
    mean = policy.unnormalize(noise - policy.velocity(noise, torch.ones(obs.shape[0]), cond))
    gen = torch.Generator().manual_seed(1)
    memory = SuccessMemory(OBS, H, A)
    near = mean[0] + 0.02 * torch.randn(4, H, A, generator=gen)
    far = mean[0] + 2.0 + 0.02 * torch.randn(4, H, A, generator=gen)
    keys = obs[0] + 0.01 * torch.randn(8, OBS, generator=gen)
    memory.extend(keys, torch.cat([near, far]), episode=torch.arange(8) % 4)
    memory.extend(obs[1] + 0.01 * torch.randn(4, OBS, generator=gen),
                  mean[1] + 0.02 * torch.randn(4, H, A, generator=gen),
                  episode=10 + torch.arange(4) % 2)
    return memory


GUIDANCES = {
    "schedule": lambda m: AdaptiveGuidance(s_ref=0.9, s_scale=0.05),
    "fixed 0.4": lambda m: AdaptiveGuidance(s_ref=0.9, fixed_t0=0.4),
    "fixed 0.95": lambda m: AdaptiveGuidance(s_ref=0.9, fixed_t0=0.95),
    "fixed 1": lambda m: AdaptiveGuidance(s_ref=0.9, fixed_t0=1.0),
    "evidence": lambda m: EvidenceGuidance(m, s_ref=0.9, s_scale=0.05, min_episodes=2,
                                           full_episodes=4, spread_low=0.1, spread_high=2.0),
    "evidence, strict spread": lambda m: EvidenceGuidance(m, s_ref=0.9, fixed_t0=0.3,
                                                          min_episodes=2, full_episodes=4,
                                                          spread_low=0.01, spread_high=0.05),
}


@pytest.mark.parametrize("guidance", sorted(GUIDANCES))
@pytest.mark.parametrize("gate", ["none", "gate", "gate without step rule"])
@pytest.mark.parametrize("steer", [None, (True, False, True)])
def test_shortcuts_give_the_chunks_of_the_full_pipeline(guidance, gate, steer):
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(3, OBS, generator=gen)
    noise = torch.randn(3, H, A, generator=gen)
    memory = mixed_memory(policy, obs, noise)
    agreement = None
    if gate != "none":
        agreement = PolicyAgreementGate(low=0.15, high=0.3, action_transform=policy.normalize,
                                        num_steps=policy.num_steps if gate == "gate" else None)
    rts = RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                  guidance=GUIDANCES[guidance](memory), agreement_gate=agreement)
    steer = None if steer is None else torch.tensor(steer)
    expected, ref = reference(rts, obs, noise, steer)
    td = TensorDict({"observation": obs, ("rts", "noise"): noise}, [3])
    if steer is not None:
        td["rts", "steer"] = steer
    td = rts(td)
    assert torch.equal(td["vla_action", "chunk"], expected)
    assert torch.equal(td["rts", "has_prior"], ref["rts", "has_prior"])
    assert torch.equal(td["rts", "t0"], ref["rts", "t0"])
    # an aggregated prior is the full pipeline's (kept, or dropped by the gate's distance);
    # rows dropped before the aggregation log zeros
    built = td["rts", "weights"].any(-1)
    assert built[td["rts", "has_prior"]].all()
    assert torch.equal(td["rts", "prior"][built], ref["rts", "prior"][built])
    assert torch.equal(td["rts", "weights"][built], ref["rts", "weights"][built])
    assert not td["rts", "prior"][~built].any()


def test_a_start_time_that_saves_no_step_skips_dtw_and_aggregation():
    # t0 forced to 1 under the agreement gate: the gate would drop every prior
    _, policy = flow_policy()
    obs, noise = torch.randn(3, OBS), torch.randn(3, H, A)
    memory = mixed_memory(policy, obs, noise)
    gate = PolicyAgreementGate(low=0.15, high=0.3, num_steps=policy.num_steps,
                               action_transform=policy.normalize)
    for t0 in (1.0, 0.95):
        rts = counted(RetrieveThenSteerPolicy(
            policy, memory, k=6, gamma_sim=0.9, agreement_gate=gate,
            guidance=AdaptiveGuidance(s_ref=0.9, fixed_t0=t0)))
        td = decide(rts, obs, noise)
        assert rts.retriever.calls == 1
        assert rts.consistency_filter.calls == 0 and rts.aggregator.calls == 0
        assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs, noise))
        assert not td["rts", "has_prior"].any() and torch.equal(td["rts", "t0"], torch.ones(3))
        assert not td["rts", "cand_mask"].any()
        for name in ("agreement", "confidence", "dtw_r", "weights", "prior"):
            assert not td["rts", name].any(), name
    # a start time that saves a step: the whole pipeline runs
    rts = counted(RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9, agreement_gate=gate,
                                          guidance=AdaptiveGuidance(s_ref=0.9, fixed_t0=0.9)))
    td = decide(rts, obs, noise)
    assert rts.consistency_filter.calls == 1 and rts.aggregator.calls == 1
    assert torch.equal(td["vla_action", "chunk"], reference(rts, obs, noise)[0])


def test_no_aggregation_where_the_guidance_leaves_no_prior():
    _, policy = flow_policy()
    obs, noise = torch.randn(3, OBS), torch.randn(3, H, A)
    memory = mixed_memory(policy, obs, noise)
    # the candidates of obs[0] disagree (near and far windows): spread far above 0.05
    strict = GUIDANCES["evidence, strict spread"](memory)
    rts = counted(RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9, guidance=strict))
    td = decide(rts, obs[:1], noise[:1])
    assert rts.consistency_filter.calls == 1 and rts.aggregator.calls == 0
    assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0
    assert td["rts", "source_episodes"].item() >= 2 and td["rts", "evidence"].item() == 0
    assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs[:1], noise[:1]))


def test_the_steering_switch_off_skips_retrieval():
    _, policy = flow_policy()
    obs, noise = torch.randn(2, OBS), torch.randn(2, H, A)
    memory = mixed_memory(policy, obs, noise)
    rts = counted(RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                          guidance=AdaptiveGuidance(s_ref=0.9, fixed_t0=0.4)))
    td = TensorDict({"observation": obs, ("rts", "noise"): noise,
                     ("rts", "steer"): torch.tensor([False, False])}, [2])
    td = rts(td)
    assert rts.retriever.calls == 0 and not td["rts", "has_prior"].any()
    assert torch.equal(td["rts", "sims"], torch.full((2, 6), float("-inf")))
    assert torch.equal(td["vla_action", "chunk"], base_chunk(policy, obs, noise))
    # one steered row: retrieval runs, the unsteered row's candidates are dropped before DTW
    td["rts", "steer"] = torch.tensor([True, False])
    td = rts(td)
    assert rts.retriever.calls == 1 and td["rts", "has_prior"].tolist() == [True, False]
    assert not td["rts", "cand_mask"][1].any()
    assert torch.equal(td["vla_action", "chunk"][1], base_chunk(policy, obs, noise)[1])


def test_the_gate_without_an_incoming_prior_writes_what_its_full_computation_gives():
    gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
    td = TensorDict({("rts", "prior"): torch.zeros(2, 2, 1),
                     ("rts", "mean_action"): torch.ones(2, 2, 1),
                     ("rts", "has_prior"): torch.zeros(2, dtype=torch.bool),
                     ("rts", "t0"): torch.tensor([0.4, 1.0]),
                     ("rts", "evidence"): torch.tensor([0.5, 0.0])}, [2])
    td = gate(td)
    assert torch.equal(td["rts", "t0"], torch.ones(2))
    assert torch.equal(td["rts", "agreement"], torch.zeros(2))
    assert torch.equal(td["rts", "evidence"], torch.zeros(2))
    assert not td["rts", "has_prior"].any()


@pytest.mark.parametrize("fixed_t0", [None, 0.5])
def test_t0_floor_bounds_the_guidance_on_every_subset_of_the_candidates(fixed_t0):
    gen = torch.Generator().manual_seed(0)
    memory = SuccessMemory(key_dim=2, horizon=2, action_dim=1)
    memory.extend(torch.randn(12, 2, generator=gen), torch.randn(12, 2, 1, generator=gen),
                  episode=torch.arange(12) % 5)
    guidances = [AdaptiveGuidance(s_ref=0.9, s_scale=s, fixed_t0=fixed_t0, beta=b)
                 for s in (5e-4, 0.05) for b in (0.0, 0.05)]
    guidances += [EvidenceGuidance(memory, s_ref=0.9, s_scale=0.05, fixed_t0=fixed_t0,
                                   min_episodes=2, full_episodes=4, spread_low=0.0,
                                   spread_high=10.0)]
    for _ in range(50):
        b, k = 4, 6
        sims = 0.9 + 0.01 * torch.randn(b, k, generator=gen)
        mask = torch.rand(b, k, generator=gen) < 0.8
        td = TensorDict({("rts", "sims"): sims, ("rts", "cand_mask"): mask,
                         ("rts", "cand_index"): torch.randint(0, 12, (b, k), generator=gen),
                         ("rts", "cand_actions"): torch.randn(b, k, 2, 1, generator=gen)}, [b])
        for g in guidances:
            floor = g.t0_floor(td)
            sub = mask & (torch.rand(b, k, generator=gen) < 0.7)  # what a filter may keep
            run = td.clone().set(("rts", "cand_mask"), sub)
            run.set(("rts", "dtw_r"), torch.rand(b, k, generator=gen))
            run.set(("rts", "has_prior"), sub.any(-1))
            t0 = g(run)["rts", "t0"]
            assert (floor <= t0).all(), (type(g).__name__, floor, t0)
            if fixed_t0 is not None and not isinstance(g, EvidenceGuidance):
                assert torch.equal(floor[mask.any(-1)], torch.full_like(floor, 0.5)[mask.any(-1)])


def test_t0_floor_of_a_changed_schedule_is_no_bound():
    class Other(AdaptiveGuidance):
        def forward(self, tensordict):
            return super().forward(tensordict)

    td = TensorDict({("rts", "sims"): torch.ones(1, 2),
                     ("rts", "cand_mask"): torch.ones(1, 2, dtype=torch.bool)}, [1])
    assert torch.equal(Other(s_ref=0.9, fixed_t0=1.0).t0_floor(td), torch.zeros(1))
    assert torch.equal(AdaptiveGuidance(s_ref=0.9, fixed_t0=1.0).t0_floor(td), torch.ones(1))


def test_one_decision_floor_is_the_same_bound_in_python_numbers():
    """A one-row batch takes the Python-number path of ``t0_floor``: a bound of every subset's
    ``t0`` as well, within 1e-6 of the batched path (which a two-row batch takes)."""
    gen = torch.Generator().manual_seed(1)
    memory = SuccessMemory(key_dim=2, horizon=2, action_dim=1)
    memory.extend(torch.randn(12, 2, generator=gen), torch.randn(12, 2, 1, generator=gen),
                  episode=torch.arange(12) % 5)
    guidances = [AdaptiveGuidance(s_ref=0.9, s_scale=s, beta=b) for s in (5e-4, 0.05)
                 for b in (0.0, 0.05)]
    guidances += [AdaptiveGuidance(s_ref=0.9, fixed_t0=0.5), AdaptiveGuidance(s_ref=0.9, alpha=-1.0)]
    guidances += [EvidenceGuidance(memory, s_ref=0.9, s_scale=0.05, fixed_t0=f, min_episodes=2,
                                   full_episodes=4, spread_low=0.0, spread_high=10.0)
                  for f in (None, 0.4)]
    for _ in range(100):
        k = 6
        sims = 0.9 + 0.01 * torch.randn(2, k, generator=gen)
        mask = torch.rand(2, k, generator=gen) < 0.8
        td = TensorDict({("rts", "sims"): sims, ("rts", "cand_mask"): mask,
                         ("rts", "cand_index"): torch.randint(0, 12, (2, k), generator=gen),
                         ("rts", "cand_actions"): torch.randn(2, k, 2, 1, generator=gen)}, [2])
        one = td[:1]
        sub = mask[:1] & (torch.rand(1, k, generator=gen) < 0.7)
        run = one.clone().set(("rts", "cand_mask"), sub)
        run.set(("rts", "dtw_r"), torch.rand(1, k, generator=gen))
        run.set(("rts", "has_prior"), sub.any(-1))
        for g in guidances:
            batched, single = g.t0_floor(td)[:1], g.t0_floor(one)
            assert (single - batched).abs().max() <= 1e-6, (type(g).__name__, single, batched)
            assert (single <= g(run.clone())["rts", "t0"]).all()
            if g.fixed_t0 is not None and not isinstance(g, EvidenceGuidance) and mask[0].any():
                assert torch.equal(single, batched)  # constants: the same values


@pytest.mark.parametrize("evidence", [False, True])
def test_one_decision_hopeless_test_agrees_with_the_batched_one(evidence):
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(2)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(12, OBS, generator=gen), torch.randn(12, H, A, generator=gen),
                  episode=torch.arange(12) % 4)
    guidance = (EvidenceGuidance(memory, s_ref=0.9, s_scale=0.02, min_episodes=2,
                                 full_episodes=3) if evidence
                else AdaptiveGuidance(s_ref=0.9, s_scale=0.02))
    rts = RetrieveThenSteerPolicy(policy, memory, k=6, guidance=guidance,
                                  agreement_gate=PolicyAgreementGate(low=0.1, high=0.3,
                                                                     num_steps=10))
    seen = set()
    for _ in range(300):
        sims = 0.9 + 0.05 * torch.randn(2, 6, generator=gen)
        td = TensorDict({("rts", "sims"): sims,
                         ("rts", "cand_mask"): torch.rand(2, 6, generator=gen) < 0.6,
                         ("rts", "cand_index"): torch.randint(0, 12, (2, 6), generator=gen)}, [2])
        steer = torch.rand(2, generator=gen) < 0.8
        for s in (None, steer):
            batched = rts._hopeless(td, s)[:1]
            single = rts._hopeless(td[:1], None if s is None else s[:1])
            floor = float(guidance.t0_floor(td)[0])
            if abs(floor * 10 - round(floor * 10)) > 1e-4:  # off the margins' band
                assert torch.equal(single, batched)
            seen.add(bool(single))
    assert seen == {True, False}


def test_one_decision_paths_keep_the_batched_semantics_at_the_edges():
    # a NaN among the kept similarities, wherever it is: no finite floor (the batched NaN)
    g = AdaptiveGuidance(s_ref=0.9, s_scale=0.05)
    for sims in ([0.95, float("nan")], [float("nan"), 0.95]):
        td = TensorDict({("rts", "sims"): torch.tensor([sims]),
                         ("rts", "cand_mask"): torch.ones(1, 2, dtype=torch.bool)}, [1])
        assert torch.isnan(g.t0_floor(td)).all(), sims
    # the step rule of a subclass and of another dtype is the tensor method's
    class Never(PolicyAgreementGate):
        def saves_a_step(self, t0):
            return torch.zeros(t0.shape, dtype=torch.bool)

    never = Never(low=0.1, high=0.3, num_steps=10)
    assert not never.saves_a_step_of(0.4)
    gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
    t = 0.9000000001  # above 0.9 in float64, 0.9 in float32
    assert gate.saves_a_step_of(t) == bool(gate.saves_a_step(torch.tensor([t]))[0])
    assert gate.saves_a_step_of(t, torch.float64) == bool(
        gate.saves_a_step(torch.tensor([t], dtype=torch.float64))[0])
    # the evidence floor is exactly 1 where the batched path's is (no strength, nothing kept)
    memory = SuccessMemory(key_dim=2, horizon=2, action_dim=1)
    memory.extend(torch.randn(4, 2), torch.randn(4, 2, 1), episode=torch.tensor([0, 0, 1, 1]))
    ev = EvidenceGuidance(memory, s_ref=0.9, s_scale=0.05, min_episodes=3, full_episodes=4)
    for mask in ([True, True, True], [False, False, False]):
        td = TensorDict({("rts", "sims"): torch.full((1, 3), 0.95),
                         ("rts", "cand_index"): torch.tensor([[0, 1, 2]]),
                         ("rts", "cand_mask"): torch.tensor([mask])}, [1])
        assert torch.equal(ev.t0_floor(td), torch.ones(1)), mask
