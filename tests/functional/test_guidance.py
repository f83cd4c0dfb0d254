"""guidance_t0 and prior_init against the equations of Sec. 3.3."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rts_torchrl.functional import guidance_t0, prior_init

F64 = torch.float64


def hand_t0(
    mean_sim, sigma, s_ref, s_scale=5e-4, c_max=50.0, alpha=1.0, beta=0.05, gamma=2.0, t_min=0.3
):
    """s~ = clip((s - s_ref) / s_scale, -c_max, c_max); c = alpha s~ - beta sigma;
    t0 = t_min + (1 - t_min) sigmoid(-gamma c)."""
    s_tilde = min(max((mean_sim - s_ref) / s_scale, -c_max), c_max)
    c = alpha * s_tilde - beta * sigma
    return t_min + (1.0 - t_min) / (1.0 + math.exp(gamma * c))


def t0_of(mean_sim, sigma, **kw):
    return guidance_t0(torch.tensor(mean_sim, dtype=F64), torch.tensor(sigma, dtype=F64), **kw)


finite = st.floats(allow_nan=False, allow_infinity=False)
finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


class TestGuidanceT0:
    def test_docstring_value(self):
        # s = s_ref and sigma = 0: c = 0, sigmoid(0) = 1/2, t0 = 0.3 + 0.7 / 2
        assert t0_of(0.9992, 0.0, s_ref=0.9992).item() == pytest.approx(0.65, abs=1e-12)

    @pytest.mark.parametrize(
        ("mean_sim", "sigma"),
        [
            (0.9994, 0.0),
            (0.9990, 0.0),
            (0.9993, 4.0),
            (0.99925, 0.5),
            (0.9992, 30.0),
            (0.9989, 2.0),
        ],
    )
    def test_hand_formula_defaults(self, mean_sim, sigma):
        got = t0_of(mean_sim, sigma, s_ref=0.9992).item()
        assert got == pytest.approx(hand_t0(mean_sim, sigma, 0.9992), rel=1e-12)

    def test_hand_formula_custom_parameters(self):
        params = dict(s_scale=0.02, c_max=3.0, alpha=0.7, beta=0.4, gamma=1.3, t_min=0.1)
        gen = torch.Generator().manual_seed(0)
        mean_sim = 0.8 + 0.1 * torch.randn(5, 4, generator=gen, dtype=F64)
        sigma = torch.rand(5, 4, generator=gen, dtype=F64) * 3.0
        out = guidance_t0(mean_sim, sigma, s_ref=0.8, **params)
        assert out.shape == (5, 4)
        expected = [
            [hand_t0(m, s, 0.8, **params) for m, s in zip(mr, sr)]
            for mr, sr in zip(mean_sim.tolist(), sigma.tolist())
        ]
        np.testing.assert_allclose(out.numpy(), expected, rtol=1e-12)

    def test_clip_at_c_max(self):
        kw = dict(s_ref=0.5, s_scale=0.01, c_max=2.0)
        # (0.55 - 0.5) / 0.01 = 5 and 50 both clip to 2; likewise -5 and -50 to -2
        for sign in (1.0, -1.0):
            near = t0_of(0.5 + sign * 0.05, 1.0, **kw).item()
            far = t0_of(0.5 + sign * 0.5, 1.0, **kw).item()
            assert near == far
            expected = 0.3 + 0.7 / (1.0 + math.exp(2.0 * (sign * 2.0 - 0.05 * 1.0)))
            assert near == pytest.approx(expected, rel=1e-12)
        # inside the clip range the similarity still matters
        assert t0_of(0.51, 1.0, **kw).item() != t0_of(0.515, 1.0, **kw).item()

    def test_limits(self):
        # confident: t0 -> t_min; unreliable: t0 -> 1 (the base sampler)
        assert t0_of(1.0, 0.0, s_ref=0.9).item() == pytest.approx(0.3, abs=1e-12)
        assert t0_of(0.0, 0.0, s_ref=0.9).item() == pytest.approx(1.0, abs=1e-12)
        assert t0_of(0.9, 1e4, s_ref=0.9).item() == pytest.approx(1.0, abs=1e-12)

    @settings(max_examples=50, deadline=None)
    @given(finite, finite, finite, st.floats(0.0, 1.0))
    def test_within_t_min_and_one(self, mean_sim, sigma, s_ref, t_min):
        t0 = t0_of(mean_sim, sigma, s_ref=s_ref, t_min=t_min).item()
        assert t_min <= t0 <= 1.0

    @settings(max_examples=50, deadline=None)
    @given(finite32, finite32, finite32)
    def test_within_bounds_float32(self, mean_sim, sigma, s_ref):
        t0 = guidance_t0(torch.tensor(mean_sim).float(), torch.tensor(sigma).float(), s_ref=s_ref)
        assert t0.dtype == torch.float32
        assert np.float32(0.3) <= t0.item() <= 1.0

    @settings(max_examples=50, deadline=None)
    @given(st.floats(0.9, 1.0), st.floats(0.9, 1.0), st.floats(0.0, 50.0))
    def test_higher_similarity_lowers_t0(self, s1, s2, sigma):
        lo, hi = min(s1, s2), max(s1, s2)
        assert t0_of(hi, sigma, s_ref=0.95).item() <= t0_of(lo, sigma, s_ref=0.95).item()

    @settings(max_examples=50, deadline=None)
    @given(st.floats(0.9, 1.0), st.floats(0.0, 200.0), st.floats(0.0, 200.0))
    def test_higher_dispersion_raises_t0(self, mean_sim, d1, d2):
        lo, hi = min(d1, d2), max(d1, d2)
        assert t0_of(mean_sim, hi, s_ref=0.95).item() >= t0_of(mean_sim, lo, s_ref=0.95).item()

    def test_strictly_monotone_off_saturation(self):
        sims = torch.linspace(0.9990, 0.9994, 9, dtype=F64)
        t0 = guidance_t0(sims, torch.zeros(9, dtype=F64), s_ref=0.9992)
        assert (t0.diff() < 0).all()
        sigmas = torch.linspace(0.0, 40.0, 9, dtype=F64)
        t0 = guidance_t0(torch.full((9,), 0.9992, dtype=F64), sigmas, s_ref=0.9992)
        assert (t0.diff() > 0).all()

    @pytest.mark.parametrize(
        ("name", "value"), [("s_scale", 0.0), ("s_scale", -1.0), ("t_min", -0.1), ("t_min", 1.5)]
    )
    def test_bad_parameters_raise(self, name, value):
        with pytest.raises(ValueError):
            guidance_t0(torch.tensor(0.9), torch.tensor(0.0), s_ref=0.9, **{name: value})

    def test_dtype_and_device(self, dtype, device):
        mean_sim = torch.tensor([0.9990, 0.9992, 0.9995], dtype=dtype, device=device)
        sigma = torch.tensor([0.0, 3.0, 1.0], dtype=dtype, device=device)
        out = guidance_t0(mean_sim, sigma, s_ref=0.9992)
        assert out.dtype == dtype and out.device == device
        expected = [
            hand_t0(m, s, 0.9992)
            for m, s in zip(mean_sim.double().tolist(), sigma.double().tolist())
        ]
        # float32 rounds the similarity before the 1 / s_scale = 2000x amplification
        tol = 1e-2 if dtype == torch.float32 else 1e-12
        np.testing.assert_allclose(out.cpu().double().numpy(), expected, rtol=tol)


class TestPriorInit:
    def test_per_batch_t0(self):
        gen = torch.Generator().manual_seed(0)
        prior = torch.randn(4, 5, 3, generator=gen, dtype=F64)
        noise = torch.randn(4, 5, 3, generator=gen, dtype=F64)
        t0 = torch.tensor([0.3, 0.5, 0.9, 1.0], dtype=F64)
        out = prior_init(prior, noise, t0)
        assert out.shape == prior.shape
        for b in range(4):
            t = t0[b].item()
            torch.testing.assert_close(
                out[b], (1 - t) * prior[b] + t * noise[b], rtol=1e-15, atol=1e-15
            )

    def test_docstring_values(self):
        out = prior_init(torch.ones(2, 3), torch.zeros(2, 3), torch.tensor([0.25, 1.0]))
        assert torch.equal(out, torch.tensor([[0.75] * 3, [0.0] * 3]))

    @pytest.mark.parametrize("t0", [0.4, torch.tensor(0.4)])
    def test_scalar_t0(self, t0):
        prior, noise = torch.full((3, 2, 2), 2.0, dtype=F64), torch.full((3, 2, 2), -1.0, dtype=F64)
        torch.testing.assert_close(
            prior_init(prior, noise, t0), torch.full((3, 2, 2), 0.6 * 2.0 - 0.4, dtype=F64)
        )

    @settings(max_examples=50, deadline=None)
    @given(
        st.integers(1, 4),
        st.integers(1, 6),
        st.integers(0, 2**31 - 1),
        st.sampled_from([torch.float32, torch.float64]),
    )
    def test_endpoints_are_exact(self, batch, horizon, seed, dtype):
        gen = torch.Generator().manual_seed(seed)
        prior = (torch.randn(batch, horizon, 2, generator=gen) * 10).to(dtype)
        noise = torch.randn(batch, horizon, 2, generator=gen).to(dtype)
        assert torch.equal(prior_init(prior, noise, 0.0), prior)
        assert torch.equal(prior_init(prior, noise, torch.zeros(batch)), prior)
        assert torch.equal(prior_init(prior, noise, 1.0), noise)
        assert torch.equal(prior_init(prior, noise, torch.ones(batch, dtype=F64)), noise)

    def test_mixed_t0_endpoints_per_element(self):
        prior, noise = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
        out = prior_init(prior, noise, torch.tensor([0.0, 1.0]))
        assert torch.equal(out[0], prior[0]) and torch.equal(out[1], noise[1])

    def test_shape_mismatch_raises(self):
        with pytest.raises(ValueError):
            prior_init(torch.zeros(2, 4, 3), torch.zeros(2, 4, 2), 0.5)

    def test_dtype_and_device(self, dtype, device):
        prior = torch.ones(2, 3, 2, dtype=dtype, device=device)
        noise = torch.zeros(2, 3, 2, dtype=dtype, device=device)
        out = prior_init(prior, noise, torch.tensor([0.25, 0.5], dtype=F64))  # t0 on CPU, float64
        assert out.dtype == dtype and out.device == device
        expected = (
            torch.tensor([0.75, 0.5], dtype=dtype, device=device).view(2, 1, 1).expand(2, 3, 2)
        )
        torch.testing.assert_close(out, expected)
