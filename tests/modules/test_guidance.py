"""AdaptiveGuidance: the confidence-to-t0 schedule computed by hand (Sec. 3.3)."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.modules import AdaptiveGuidance

F64 = torch.float64


def by_hand(sims, mask, r, s_ref, s_scale=5e-4, c_max=50.0, alpha=1.0, beta=0.05, gamma=2.0,
            t_min=0.3):
    kept = [i for i, m in enumerate(mask) if m]
    mean_s = float(np.mean([sims[i] for i in kept]))
    sigma = float(np.std([r[i] for i in kept]))  # population std, 0 for one candidate
    s_tilde = min(max((mean_s - s_ref) / s_scale, -c_max), c_max)
    c = alpha * s_tilde - beta * sigma
    return c, t_min + (1 - t_min) / (1 + math.exp(gamma * c))


def run(guidance, sims, mask, has, r=None):
    data = {("rts", "sims"): sims, ("rts", "cand_mask"): mask, ("rts", "has_prior"): has}
    if r is not None:
        data["rts", "dtw_r"] = r
    return guidance(TensorDict(data, batch_size=[sims.shape[0]]))


def test_docstring_value():
    td = run(AdaptiveGuidance(s_ref=0.9), torch.tensor([[0.9, 0.9]]),
             torch.tensor([[True, True]]), torch.tensor([True]), torch.zeros(1, 2))
    # c = 0 -> t0 = 0.3 + 0.7 / 2
    torch.testing.assert_close(td["rts", "t0"], torch.tensor([0.65]))


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"s_scale": 1e-2, "beta": 0.5, "gamma": 1.0},
        {"s_scale": 0.05, "alpha": 2.0, "t_min": 0.1, "c_max": 3.0},
    ],
)
def test_matches_formula(params):
    gen = torch.Generator().manual_seed(0)
    s_ref = 0.95
    sims = s_ref + 0.002 * torch.randn(4, 5, generator=gen, dtype=F64)
    sims[3] = s_ref + 0.4  # saturates the clip for the small scales
    r = torch.rand(4, 5, generator=gen, dtype=F64) * 3.0
    mask = torch.tensor([[1, 1, 1, 0, 1], [1, 0, 0, 0, 0], [0, 1, 1, 1, 1], [1, 1, 0, 1, 1]]).bool()
    has = torch.ones(4, dtype=torch.bool)
    td = run(AdaptiveGuidance(s_ref=s_ref, **params), sims, mask, has, r)
    for b in range(4):
        c, t0 = by_hand(sims[b].tolist(), mask[b].tolist(), r[b].tolist(), s_ref, **params)
        assert td["rts", "confidence"][b].item() == pytest.approx(c, rel=1e-9, abs=1e-9)
        assert td["rts", "t0"][b].item() == pytest.approx(t0, rel=1e-9, abs=1e-12)
    t_min = params.get("t_min", 0.3)
    assert ((td["rts", "t0"] >= t_min) & (td["rts", "t0"] <= 1.0)).all()


def test_hand_numbers():
    # mean s = 0.9995, s_ref = 0.9992, s_scale = 5e-4 -> s~ = 0.6; r = (1, 3) -> sigma = 1
    # c = 0.6 - 0.05 = 0.55; t0 = 0.3 + 0.7 sigmoid(-1.1)
    sims = torch.tensor([[0.9993, 0.9997]], dtype=F64)
    r = torch.tensor([[1.0, 3.0]], dtype=F64)
    td = run(AdaptiveGuidance(s_ref=0.9992), sims, torch.tensor([[True, True]]),
             torch.tensor([True]), r)
    assert td["rts", "confidence"].item() == pytest.approx(0.55, abs=1e-9)
    assert td["rts", "t0"].item() == pytest.approx(0.3 + 0.7 / (1 + math.exp(1.1)), abs=1e-12)


def test_masked_candidates_do_not_count():
    sims = torch.tensor([[0.99, 0.99, -float("inf")]], dtype=F64)
    r = torch.tensor([[0.0, 0.0, 100.0]], dtype=F64)
    td = run(AdaptiveGuidance(s_ref=0.99), sims, torch.tensor([[True, True, False]]),
             torch.tensor([True]), r)
    assert td["rts", "confidence"].item() == pytest.approx(0.0, abs=1e-12)
    assert td["rts", "t0"].item() == pytest.approx(0.65)


def test_without_dtw_scores_sigma_is_zero():
    sims = torch.tensor([[0.9, 0.91]], dtype=F64)
    g = AdaptiveGuidance(s_ref=0.9, s_scale=0.01)
    td = run(g, sims, torch.tensor([[True, True]]), torch.tensor([True]))
    c, t0 = by_hand([0.9, 0.91], [True, True], [0.0, 0.0], 0.9, s_scale=0.01)
    assert td["rts", "confidence"].item() == pytest.approx(c) == pytest.approx(0.5)
    assert td["rts", "t0"].item() == pytest.approx(t0)


def test_fixed_t0():
    sims = torch.tensor([[0.2, 0.3], [0.99, 0.99], [0.5, 0.5]], dtype=F64)
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    has = torch.tensor([True, True, False])
    td = run(AdaptiveGuidance(s_ref=0.9, fixed_t0=0.4), sims, mask, has)
    assert td["rts", "t0"].tolist() == [0.4, 0.4, 1.0]


def test_no_prior_means_base_sampler():
    sims = torch.tensor([[0.99, 0.99], [0.99, 0.99]], dtype=F64)
    mask = torch.tensor([[True, True], [False, False]])
    td = run(AdaptiveGuidance(s_ref=0.5), sims, mask, torch.tensor([False, False]))
    assert td["rts", "t0"].tolist() == [1.0, 1.0]
    assert td["rts", "confidence"].tolist() == [0.0, 0.0]


def test_strong_match_reaches_t_min():
    td = run(AdaptiveGuidance(s_ref=0.5, t_min=0.2), torch.tensor([[1.0]]),
             torch.tensor([[True]]), torch.tensor([True]))
    # s~ clipped to 50, c = 50: sigmoid(-100) ~ 0
    assert td["rts", "t0"].item() == pytest.approx(0.2, abs=1e-7)  # float32


@pytest.mark.parametrize(
    "kwargs, match",
    [({"fixed_t0": 1.5}, "fixed_t0"), ({"s_scale": 0.0}, "s_scale"), ({"t_min": -0.1}, "t_min")],
)
def test_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveGuidance(s_ref=0.9, **kwargs)


def test_set_keys():
    g = AdaptiveGuidance(s_ref=0.9).set_keys(t0="start", confidence=("x", "c"))
    assert g.out_keys == [("x", "c"), "start"]
    td = run(g, torch.tensor([[0.9]]), torch.tensor([[True]]), torch.tensor([True]))
    assert td["start"].item() == pytest.approx(0.65)
