"""EvidenceGuidance: strength from distinct source episodes x agreement; the guard's switch."""

import torch
from tensordict import TensorDict

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules.evidence import EvidenceGuidance


def _td(actions, steer=None):
    td = TensorDict({("rts", "sims"): torch.ones(1, 4),
                     ("rts", "cand_index"): torch.tensor([[0, 1, 2, 3]]),
                     ("rts", "cand_mask"): torch.ones(1, 4, dtype=torch.bool),
                     ("rts", "cand_actions"): actions,
                     ("rts", "dtw_r"): torch.zeros(1, 4),
                     ("rts", "has_prior"): torch.tensor([True])}, [1])
    if steer is not None:
        td["rts", "steer"] = torch.tensor([steer])
    return td


def test_strength_is_episodes_times_agreement_and_the_switch_turns_it_off():
    memory = SuccessMemory(key_dim=2, horizon=1, action_dim=1)
    memory.extend(torch.eye(2).repeat(2, 1), torch.zeros(4, 1, 1), episode=torch.arange(4))
    g = EvidenceGuidance(memory, s_ref=0.9, min_episodes=2, full_episodes=5, fixed_t0=0.3,
                         spread_low=0.1, spread_high=0.3)
    # 4 distinct episodes: lambda_n = (4 - 2 + 1) / (5 - 2 + 1) = 0.75; identical windows:
    # spread 0, lambda_d = 1 -> t0 = 1 - 0.75 * 0.7
    td = g(_td(torch.zeros(1, 4, 1, 1)))
    assert torch.allclose(td["rts", "evidence"], torch.tensor([0.75]))
    assert torch.allclose(td["rts", "t0"], torch.tensor([1 - 0.75 * 0.7]))
    # windows +-0.2 around their mean: spread 0.2, lambda_d = (0.3 - 0.2) / 0.2 = 0.5
    spread = torch.tensor([0.2, -0.2, 0.2, -0.2]).view(1, 4, 1, 1)
    td = g(_td(spread))
    assert torch.allclose(td["rts", "evidence"], torch.tensor([0.375]))
    # too much disagreement: no prior at all, the base sampler
    td = g(_td(spread * 2))
    assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0
    # the guard's switch: an unsteered episode gets no prior whatever the evidence
    td = g(_td(torch.zeros(1, 4, 1, 1), steer=False))
    assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0
    assert td["rts", "source_episodes"].item() == 4


def _gate_td(deltas, t0=0.4, evidence=None):
    b = len(deltas)
    td = TensorDict({("rts", "prior"): torch.zeros(b, 2, 1),
                     ("rts", "mean_action"): torch.tensor(deltas).reshape(b, 1, 1).expand(b, 2, 1),
                     ("rts", "has_prior"): torch.ones(b, dtype=torch.bool),
                     ("rts", "t0"): torch.full((b,), t0)}, [b])
    if evidence is not None:
        td["rts", "evidence"] = torch.full((b,), evidence)
    return td


def test_agreement_gate_scales_t0_by_the_distance_to_the_policy_mean():
    from rts_torchrl.modules import PolicyAgreementGate

    gate = PolicyAgreementGate(low=0.1, high=0.3)
    # delta = |mean - prior| (RMS of a constant); lambda = clip((0.3 - delta) / 0.2, 0, 1);
    # t0' = 1 - lambda * (1 - 0.4)
    td = gate(_gate_td([0.0, 0.1, 0.15, 0.25, 0.3, 2.0], evidence=0.8))
    lam = torch.tensor([1.0, 1.0, 0.75, 0.25, 0.0, 0.0])
    torch.testing.assert_close(td["rts", "agreement"], torch.tensor([0.0, 0.1, 0.15, 0.25, 0.3, 2.0]))
    assert td["rts", "has_prior"].tolist() == [True, True, True, True, False, False]
    torch.testing.assert_close(td["rts", "t0"], torch.where(lam > 0, 1 - lam * 0.6, torch.ones(6)))
    torch.testing.assert_close(td["rts", "evidence"], 0.8 * lam)
    # a decision already without a prior stays without one
    td = _gate_td([0.0])
    td["rts", "has_prior"] = torch.tensor([False])
    td["rts", "t0"] = torch.ones(1)
    td = gate(td)
    assert not td["rts", "has_prior"].item() and td["rts", "t0"].item() == 1.0


def test_agreement_gate_steers_only_where_an_euler_step_is_saved():
    from rts_torchrl.modules import PolicyAgreementGate

    gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
    # lambda 0.25 -> t0' = 0.85: ceil(8.5) = 9 < 10 steers; lambda 0.1 -> 0.94: ceil(9.4) = 10
    td = gate(_gate_td([0.25, 0.28]))
    assert td["rts", "has_prior"].tolist() == [True, False]
    torch.testing.assert_close(td["rts", "t0"], torch.tensor([0.85, 1.0]))


def test_agreement_gate_step_rule_of_one_number_is_the_tensor_rule():
    from rts_torchrl.modules import PolicyAgreementGate

    gen = torch.Generator().manual_seed(0)
    # random start times and dense grids around the step boundaries, where rounding decides
    t0 = torch.cat([torch.rand(20_000, generator=gen), torch.linspace(0.89, 0.91, 20_001),
                    torch.linspace(0.49999, 0.50001, 2_001), torch.tensor([0.0, 0.9, 1.0])])
    for steps in (2, 10, 20):
        gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=steps)
        want = gate.saves_a_step(t0).tolist()
        assert [gate.saves_a_step_of(t) for t in t0.tolist()] == want, steps
        assert True in want and False in want
    assert PolicyAgreementGate(low=0.1, high=0.3).saves_a_step_of(1.0)  # no step rule
    counted = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10,
                                  step_count=lambda t: torch.ceil(t * 4))
    assert [counted.saves_a_step_of(t) for t in (0.7, 0.8)] == [True, False]


def test_agreement_gate_step_rule_patched_on_the_class_is_the_rule_of_one_number(monkeypatch):
    from rts_torchrl.modules import PolicyAgreementGate

    gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
    assert gate.saves_a_step_of(0.3)
    monkeypatch.setattr(PolicyAgreementGate, "saves_a_step",
                        lambda self, t0: torch.zeros(t0.shape, dtype=torch.bool))
    assert not gate.saves_a_step_of(0.3)  # the patched rule, not the shipped one in numpy
    monkeypatch.undo()
    assert gate.saves_a_step_of(0.3)


def test_agreement_gate_refuses_bad_bands():
    import pytest

    from rts_torchrl.modules import PolicyAgreementGate

    with pytest.raises(ValueError, match="low < high"):
        PolicyAgreementGate(low=0.3, high=0.3)
    with pytest.raises(ValueError, match="num_steps"):
        PolicyAgreementGate(num_steps=0)


def test_agreement_filter_keeps_candidates_close_to_the_policy_mean():
    from rts_torchrl.modules import PolicyAgreementFilter

    f = PolicyAgreementFilter(high=0.3, action_transform=lambda a: 2.0 * a)
    # normalised: 2 * (a - 0); RMS over [H=2, A=1]: candidate 0 -> 0.2, 1 -> sqrt((0.04+0.36)/2)
    actions = torch.tensor([[[0.1], [0.1]], [[0.1], [0.3]], [[0.0], [0.0]]]).unsqueeze(0)
    td = TensorDict({("rts", "cand_actions"): actions,
                     ("rts", "cand_mask"): torch.tensor([[True, True, False]]),
                     ("rts", "mean_action"): torch.zeros(1, 2, 1)}, [1])
    # sqrt(0.2) = 0.447 > 0.3 drops candidate 1; candidate 2 was not kept before
    assert f(td)["rts", "cand_mask"].tolist() == [[True, False, False]]


def test_agreement_gate_of_one_decision_is_the_batched_gate_bit_for_bit():
    # the one-row path (numpy float32 scalars) against row 0 of a two-row batch (tensor ops)
    from rts_torchrl.modules.evidence import PolicyAgreementGate

    gen = torch.Generator().manual_seed(0)
    gates = [PolicyAgreementGate(low=0.1, high=0.4, num_steps=10),
             PolicyAgreementGate(low=0.2, high=0.5),
             PolicyAgreementGate(low=0.1, high=0.4, num_steps=10, calibrate=3)]
    gates[2].observe(torch.randn(2, 3, 2, generator=gen), torch.randn(2, 3, 2, generator=gen))
    uncalibrated = PolicyAgreementGate(low=0.1, high=0.4, calibrate=50)  # no prior passes yet
    outcomes = set()
    for gate in [*gates, uncalibrated]:
        for trial in range(200):
            mean = torch.randn(2, 3, 2, generator=gen)
            prior = mean + 0.3 * torch.rand(()) * torch.randn(2, 3, 2, generator=gen)
            td = TensorDict({("rts", "prior"): prior, ("rts", "mean_action"): mean,
                             ("rts", "has_prior"): torch.tensor([True, True]),
                             ("rts", "t0"): 0.3 + 0.7 * torch.rand(2, generator=gen)}, [2])
            if trial % 2:
                td["rts", "evidence"] = torch.rand(2, generator=gen)
            batched = gate(td.clone())[:1]
            single = gate(td[:1].clone())
            for key in batched.keys(True, True):
                assert torch.equal(single[key], batched[key]), (key, trial)
            outcomes.add(bool(single["rts", "has_prior"]))
    assert outcomes == {True, False}


def test_agreement_gate_online_scale_follows_every_observation():
    from rts_torchrl.modules.evidence import PolicyAgreementGate

    gen = torch.Generator().manual_seed(1)
    gate = PolicyAgreementGate(low=0.1, high=0.3, calibrate=4)
    seen = []
    for _ in range(12):
        chunk, mean = torch.randn(1, 3, 2, generator=gen), torch.randn(1, 3, 2, generator=gen)
        gate.observe(chunk, mean)
        seen += ((chunk - mean).pow(2).mean((-2, -1)).sqrt()).tolist()
        if len(seen) < 4:
            assert gate.scale() is None
            continue
        low = float(torch.tensor(seen).median())
        assert gate.scale() == (low, low * 0.3 / 0.1) == gate.scale()  # cached, the same
    gate.high = 0.5  # a changed setting is not served from the cache
    assert gate.scale()[1] == low * 0.5 / 0.1
