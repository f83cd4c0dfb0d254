"""The stages after retrieval of a one-decision batch in one compiled call.

``RetrieveThenSteerPolicy._one_call`` (``csrc/steer.cpp``) replaces the DTW filter,
the guidance, the agreement gate's step rule and the aggregation of a one-decision batch
whose stages are the shipped classes. Every test compares it with the stages' own forwards
(``one_call_steering = False``) or with the paper's equations.
"""

import math

import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.functional import _dtw_kernel
from rts_torchrl.functional.dtw import consistency_filter
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import (
    ActionLayout,
    AdaptiveGuidance,
    EvidenceGuidance,
    PolicyAgreementGate,
    RetrieveThenSteerPolicy,
)
from tests.modules.test_policy import OBS, A, Counting, H, flow_policy
from tests.modules.test_shortcuts import GUIDANCES, mixed_memory, reference

pytestmark = pytest.mark.skipif(not _dtw_kernel.kernel_available(),
                                reason="needs the compiled kernel (a C++ compiler)")

EXACT = (torch.bool, torch.int64, torch.uint8)


@pytest.fixture
def calls(monkeypatch):
    """Counts the kernel calls the policy prepares (the real kernel still runs)."""
    count = {"n": 0}
    real = _dtw_kernel.steer_one_call

    def counting(*args, **kwargs):
        count["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(_dtw_kernel, "steer_one_call", counting)
    return count


def both_paths(rts, td):
    """The decision with the stages' forwards and with the one call."""
    rts.one_call_steering = False
    staged = rts(td.clone())
    rts.one_call_steering = True
    fused = rts(td.clone())
    return staged, fused


def assert_same_entries(staged, fused, atol=1e-5):
    assert set(staged.keys(True, True)) == set(fused.keys(True, True))
    for key in staged.keys(True, True):
        x, y = staged[key], fused[key]
        assert x.dtype == y.dtype and x.shape == y.shape, key
        if x.dtype in EXACT:
            assert torch.equal(x, y), key
        else:
            torch.testing.assert_close(y, x, atol=atol, rtol=1e-5, msg=str(key))


def assert_unchanged(td, before):
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    for key in td.keys(True, True):
        torch.testing.assert_close(td[key], before[key], rtol=0, atol=0, equal_nan=True)


def mixed_setup():
    """A policy, three observations and noises, and the shortcut tests' mixed memory."""
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(3, OBS, generator=gen)
    noise = torch.randn(3, H, A, generator=gen)
    return policy, obs, noise, mixed_memory(policy, obs, noise)


def gated_rts(policy, memory, guidance, gate):
    agreement = None
    if gate != "none":
        agreement = PolicyAgreementGate(low=0.15, high=0.3, action_transform=policy.normalize,
                                        num_steps=policy.num_steps if gate == "gate" else None)
    return RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                   guidance=GUIDANCES[guidance](memory), agreement_gate=agreement)


@pytest.mark.parametrize("guidance", sorted(GUIDANCES))
@pytest.mark.parametrize("gate", ["none", "gate", "gate without step rule"])
@pytest.mark.parametrize("steer", [None, True, False])
def test_one_call_writes_the_stages_entries(guidance, gate, steer, calls):
    policy, obs, noise, memory = mixed_setup()
    rts = gated_rts(policy, memory, guidance, gate)
    priors = candidates_left = 0
    for row in range(3):
        td = TensorDict({"observation": obs[row:row + 1], ("rts", "noise"): noise[row:row + 1]},
                        [1])
        if steer is not None:
            td["rts", "steer"] = torch.tensor([steer])
        staged, fused = both_paths(rts, td)
        assert_same_entries(staged, fused)
        # and the paper's pipeline stage by stage, every stage on every decision
        expected, ref = reference(rts, obs[row:row + 1], noise[row:row + 1],
                                  None if steer is None else torch.tensor([steer]))
        torch.testing.assert_close(fused["vla_action", "chunk"], expected, atol=1e-5, rtol=1e-5)
        assert torch.equal(fused["rts", "has_prior"], ref["rts", "has_prior"])
        priors += int(fused["rts", "has_prior"])
        candidates_left += int(ref["rts", "cand_mask"].any())
    if steer is False:  # the steering switch off: no decision can get a prior, no call
        assert priors == 0 and calls["n"] == 0
    elif gate != "gate" and not guidance.startswith("evidence"):
        # nothing drops a decision before DTW: the call ran wherever candidates were left
        assert calls["n"] == candidates_left > 0


def test_one_call_runs_on_the_shipped_stages_and_builds_priors(calls):
    policy, obs, noise, memory = mixed_setup()
    rts = gated_rts(policy, memory, "evidence", "gate")
    td = TensorDict({"observation": obs[:1], ("rts", "noise"): noise[:1]}, [1])
    staged, fused = both_paths(rts, td)
    assert calls["n"] == 1
    # the call built a prior (the agreement gate measures it after the first evaluation)
    assert fused["rts", "weights"].any() and fused["rts", "prior"].any()
    assert int(fused["rts", "source_episodes"]) >= 2
    assert_same_entries(staged, fused)


def test_one_call_matches_the_stages_on_random_memories():
    # layouts with a rotation block and grippers, DTW on, evidence guidance and the step rule
    for seed in range(8):
        gen = torch.Generator().manual_seed(seed)
        _, policy = flow_policy(action_dim=6, seed=seed)
        memory = SuccessMemory(OBS, H, 6)
        memory.extend(torch.randn(40, OBS, generator=gen),
                      0.3 * torch.randn(40, H, 6, generator=gen),
                      episode=torch.arange(40) % 7)
        layout = ActionLayout(6, rotations=[1], grippers=[5])
        guidance = EvidenceGuidance(memory, s_ref=0.2, s_scale=0.05, min_episodes=2,
                                    full_episodes=4, spread_low=0.1, spread_high=1.5,
                                    action_transform=policy.normalize)
        rts = RetrieveThenSteerPolicy(
            policy, memory, layout=layout, k=8, gamma_sim=-1.0, guidance=guidance,
            agreement_gate=PolicyAgreementGate(low=5.0, high=10.0, num_steps=policy.num_steps))
        for _ in range(4):
            td = TensorDict({"observation": torch.randn(1, OBS, generator=gen),
                             ("rts", "noise"): torch.randn(1, H, 6, generator=gen)}, [1])
            staged, fused = both_paths(rts, td)
            assert_same_entries(staged, fused)


def test_the_kernel_follows_the_papers_equations():
    # K = 4 windows, the first three kept, no DTW filter; schedule and evidence by hand
    gen = torch.Generator().manual_seed(3)
    k, h, a = 4, 3, 2
    actions = torch.randn(k, h, a, generator=gen)
    sims = torch.tensor([0.93, 0.91, 0.95, 0.99])
    mask = torch.tensor([True, True, True, False])
    episodes = torch.tensor([0, 1, 1, 2])
    counted = torch.ones(k, dtype=torch.bool)
    s_ref, s_scale, c_max, alpha, beta, gamma, t_min = 0.9, 0.05, 50.0, 1.0, 0.05, 2.0, 0.3
    tau, low, high = 0.05, 0.1, 3.0
    out = _dtw_kernel.fused_steer_one(
        actions, None, actions, sims, mask, episodes, counted,
        schedule=(s_ref, s_scale, c_max, alpha, beta, gamma, t_min), fixed_t0=None, kappa=None,
        evidence=(2, 3, low, high), num_steps=None, tau=tau, euclidean=[0, 1], rotations=[],
        grippers=[], gripper_mode="continuous", contested=0.7, low=None, high=None)
    keep, r, weights, prior, confidence, t0, strength, has, n = out
    kept = [0, 1, 2]
    mean_sim = sum(float(sims[i]) for i in kept) / 3
    c = alpha * max(-c_max, min(c_max, (mean_sim - s_ref) / s_scale))  # sigma_DTW = 0
    t0_paper = t_min + (1 - t_min) / (1 + math.exp(gamma * c))
    lam_n = min(max((2 - 2 + 1) / (3 - 2 + 1), 0), 1)  # 2 distinct episodes among the kept
    mean = actions[kept].mean(0)
    d = math.sqrt(sum(float((actions[i] - mean).pow(2).mean()) for i in kept) / 3)
    lam_d = min(max((high - d) / (high - low), 0), 1)
    lam = lam_n * lam_d
    assert keep.tolist() == mask.tolist() and n == 2 and bool(has)
    assert float(confidence) == pytest.approx(c, rel=1e-5)
    assert float(strength) == pytest.approx(lam, rel=1e-5)
    assert float(t0) == pytest.approx(1 - lam * (1 - t0_paper), abs=1e-6)
    w = torch.softmax((sims[:3] - sims[:3].max()) / tau, 0)
    torch.testing.assert_close(weights, torch.cat([w, torch.zeros(1)]), atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(prior, torch.einsum("k,kha->ha", w, actions[:3]), atol=1e-6,
                               rtol=1e-6)


def test_the_kernels_dtw_filter_and_step_rule_are_the_stages():
    gen = torch.Generator().manual_seed(4)
    k, h, a = 6, 8, 2
    actions = torch.randn(k, h, a, generator=gen).cumsum(1) * 0.1
    actions[4] += 3.0  # an outlier the filter drops
    sims = torch.full((k,), 0.95)
    mask = torch.tensor([True] * 5 + [False])
    common = dict(schedule=(0.9, 0.05, 50.0, 1.0, 0.05, 2.0, 0.3), evidence=None,
                  tau=0.05, euclidean=[0, 1], rotations=[], grippers=[],
                  gripper_mode="continuous", contested=0.7, low=None, high=None)
    out = _dtw_kernel.fused_steer_one(actions, actions, None, sims, mask, None, None,
                                      fixed_t0=None, kappa=2.0, num_steps=None, **common)
    r_ref, keep_ref = consistency_filter(actions.unsqueeze(0), mask.unsqueeze(0), 2.0)
    assert torch.equal(out[0], keep_ref[0]) and not bool(out[0][4])
    assert torch.equal(out[1], r_ref[0])
    # the step rule: ceil(t0 N - 1e-6) < N; t0 = 0.95 saves no step of 10, 0.85 does
    for fixed, saves in ((0.95, False), (0.85, True)):
        out = _dtw_kernel.fused_steer_one(actions, None, None, sims, mask, None, None,
                                          fixed_t0=fixed, kappa=None, num_steps=10, **common)
        assert bool(out[7]) == saves
        assert float(out[5]) == (pytest.approx(fixed) if saves else 1.0)
        assert bool(out[2].any()) == saves and bool(out[3].any()) == saves


def test_a_nan_window_declines_and_the_stages_raise():
    gen = torch.Generator().manual_seed(5)
    actions = torch.randn(3, 2, 2, generator=gen)
    actions[1, 0, 0] = float("nan")
    sims = torch.full((3,), 0.95)
    mask = torch.ones(3, dtype=torch.bool)
    assert _dtw_kernel.fused_steer_one(
        actions, actions, None, sims, mask, None, None, schedule=(0.9, 0.05, 50.0, 1.0, 0.05,
                                                                   2.0, 0.3),
        fixed_t0=None, kappa=2.0, evidence=None, num_steps=None, tau=0.05, euclidean=[0, 1],
        rotations=[], grippers=[], gripper_mode="continuous", contested=0.7, low=None,
        high=None) is None
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(4, OBS, generator=gen), torch.randn(4, H, A, generator=gen))
    rts = RetrieveThenSteerPolicy(policy, memory, k=3)
    td = candidates()
    td["rts", "cand_actions"][0, 1, 0, 0] = float("nan")
    before = td.clone()
    call = rts._one_call(td, (1, H, A), None)
    assert call is not True and call is not False  # prepared: the kernel finds the NaN
    assert not rts._write_one_call(td, call)
    assert_unchanged(td, before)  # declined before writing anything
    with pytest.raises(ValueError, match="NaN"):
        rts.consistency_filter(td)


class CountingGuidance(Counting, AdaptiveGuidance):
    pass


def test_a_stage_of_your_own_runs_its_forward(calls):
    policy, obs, noise, memory = mixed_setup()
    td = TensorDict({"observation": obs[:1], ("rts", "noise"): noise[:1]}, [1])
    # a subclass
    rts = RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                  guidance=CountingGuidance(s_ref=0.9, s_scale=0.05))
    rts(td.clone())
    assert rts.guidance.calls == 1 and calls["n"] == 0
    # a hook on a shipped stage
    rts = RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                  guidance=AdaptiveGuidance(s_ref=0.9, s_scale=0.05))
    seen = []
    handle = rts.aggregator.register_forward_hook(lambda m, i, o: seen.append(1))
    rts(td.clone())
    assert seen == [1] and calls["n"] == 0
    handle.remove()
    rts(td.clone())
    assert calls["n"] == 1
    # a key renamed on one stage alone, a batch of two, float64 candidates
    rts.aggregator.set_keys(prior=("mine", "prior"))
    assert rts._one_call_stages() is None
    rts.set_keys()
    assert rts._one_call_stages() is not None
    rts(TensorDict({"observation": obs[:2], ("rts", "noise"): noise[:2]}, [2]))
    assert calls["n"] == 1
    # the switch
    rts.one_call_steering = False
    rts(td.clone())
    assert calls["n"] == 1


@pytest.mark.parametrize("cls, name", [
    ("EliteAggregator", "forward"),
    ("DTWConsistencyFilter", "forward"),
    ("AdaptiveGuidance", "_schedule_floor"),
    ("EvidenceGuidance", "can_steer"),
    ("PolicyAgreementGate", "saves_a_step_of"),
])
def test_a_method_patched_on_a_shipped_class_runs_the_stages(cls, name, calls, monkeypatch):
    from rts_torchrl.modules import DTWConsistencyFilter, EliteAggregator

    classes = {c.__name__: c for c in (EliteAggregator, DTWConsistencyFilter, AdaptiveGuidance,
                                       EvidenceGuidance, PolicyAgreementGate)}
    policy, obs, noise, memory = mixed_setup()
    td = TensorDict({"observation": obs[:1], ("rts", "noise"): noise[:1]}, [1])
    rts = gated_rts(policy, memory, "evidence", "gate")
    expected = rts(td.clone())
    assert calls["n"] == 1  # the one call, as shipped
    seen = []
    original = getattr(classes[cls], name)

    def counting(self, *args, **kwargs):  # e.g. instrumentation: the same result, counted
        seen.append(name)
        return original(self, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(classes[cls], name, counting)
        assert rts._one_call_stages() is None
        out = rts(td.clone())
    assert seen and calls["n"] == 1  # the patched method ran, the kernel did not
    rts.one_call_steering = False
    staged = rts(td.clone())
    assert_same_entries(staged, out, atol=0)  # the stages' own result
    assert_same_entries(staged, expected)
    rts.one_call_steering = True
    rts(td.clone())  # the patch undone: the one call again
    assert calls["n"] == 2


def test_one_call_in_the_background_decides_as_on_the_caller():
    policy, obs, noise, memory = mixed_setup()
    gate = dict(agreement_gate=PolicyAgreementGate(low=0.15, high=0.3,
                                                   action_transform=policy.normalize,
                                                   num_steps=policy.num_steps))
    outs = []
    for background in (False, True):
        rts = RetrieveThenSteerPolicy(policy, memory, k=6, gamma_sim=0.9,
                                      guidance=GUIDANCES["evidence"](memory),
                                      background_search=background, **gate)
        assert rts._prior_in_background(None) == background
        outs.append(rts(TensorDict({"observation": obs[:1], ("rts", "noise"): noise[:1]}, [1])))
    for key in outs[0].keys(True, True):
        assert torch.equal(outs[0][key], outs[1][key]), key


def candidates(k=3, seed=5):
    """A one-decision tensordict as retrieval leaves it."""
    gen = torch.Generator().manual_seed(seed)
    return TensorDict({("rts", "sims"): torch.full((1, k), 0.95),
                       ("rts", "cand_index"): torch.arange(k).unsqueeze(0),
                       ("rts", "cand_actions"): torch.randn(1, k, H, A, generator=gen),
                       ("rts", "cand_mask"): torch.ones(1, k, dtype=torch.bool),
                       ("rts", "key"): torch.randn(1, OBS, generator=gen)}, [1])


def test_an_aggregator_layout_the_kernel_does_not_take_runs_the_stages():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(4, OBS), torch.randn(4, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory, k=3)
    td = candidates()
    assert rts._one_call(td.clone(), (1, H, A), None) not in (True, False)
    rts.aggregator.layout.grippers.append(A + 3)  # edited after its checks
    before = td.clone()
    assert rts._one_call(td, (1, H, A), None) is False
    assert_unchanged(td, before)


def test_a_kept_candidate_without_a_memory_row_counts_for_neither_episodes_nor_spread():
    # a retriever of your own may keep a slot with cand_index -1: EvidenceGuidance measures
    # the spread and the episodes over the valid rows only, and so does the call
    _, policy = flow_policy()
    gen = torch.Generator().manual_seed(7)
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(4, OBS, generator=gen), torch.randn(4, H, A, generator=gen),
                  episode=torch.arange(4))
    guidance = EvidenceGuidance(memory, s_ref=0.9, s_scale=0.05, min_episodes=2,
                                full_episodes=3, spread_low=0.1, spread_high=3.0)
    rts = RetrieveThenSteerPolicy(policy, memory, k=4, use_dtw=False, guidance=guidance)
    td = candidates(k=4, seed=7)
    td["rts", "cand_index"] = torch.tensor([[0, 1, 2, -1]])
    td["rts", "cand_actions"][0, 3] += 5.0  # far away: it would widen the spread
    staged, fused = td.clone(), td.clone()
    rts.one_call_steering = False
    rts._steer_retrieved(staged, (1, H, A), None)
    rts.one_call_steering = True
    rts._steer_retrieved(fused, (1, H, A), None)
    assert int(fused["rts", "source_episodes"]) == 3
    assert_same_entries(staged, fused)


def test_candidates_the_call_cannot_read_run_the_stages():
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    memory.extend(torch.randn(4, OBS), torch.randn(4, H, A), episode=torch.arange(4))
    rts = RetrieveThenSteerPolicy(policy, memory, k=3, guidance=EvidenceGuidance(
        memory, s_ref=0.9, min_episodes=1, full_episodes=2))
    assert rts._one_call(candidates(), (1, H, A), None) not in (True, False)
    cases = {"an integer mask": ("cand_mask", torch.tensor([[0, 1, 1]])),
             "similarities of another K": ("sims", torch.full((1, 2), 0.95)),
             "a mask of another K": ("cand_mask", torch.ones(1, 4, dtype=torch.bool)),
             "rows of another K": ("cand_index", torch.arange(2).unsqueeze(0))}
    for name, (key, value) in cases.items():
        td = candidates()
        td["rts", key] = value
        assert rts._one_call(td, (1, H, A), None) is False, name
    # an input's dtw_r where no DTW filter runs: the guidance reads it
    plain = RetrieveThenSteerPolicy(policy, memory, k=3, use_dtw=False)
    td = candidates()
    assert plain._one_call(td.clone(), (1, H, A), None) not in (True, False)
    td["rts", "dtw_r"] = torch.rand(1, 3)
    assert plain._one_call(td, (1, H, A), None) is False
    # a method replaced on a stage's instance
    plain.aggregator.aggregate = lambda actions, sims, mask: None
    assert plain._one_call_stages() is None
