"""accumulate_progress / progress_peak against the recursion and peak rule of Sec. 3.1."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rts_torchrl.functional import accumulate_progress, progress_peak


def loop_progress(deltas):
    """The paper's recursion, term by term: v_0 = 0, v_m = v_{m-1} + (100 - v_{m-1}) c_m / 100."""
    v = [0.0]
    for c in deltas:
        v.append(v[-1] + (100.0 - v[-1]) * c / 100.0)
    return v


def loop_peak(v):
    """P = max v / 100 and the first index attaining the maximum."""
    best = max(v)
    return best / 100.0, next(m for m, x in enumerate(v) if x == best)


class TestAccumulateProgress:
    def test_hand_values(self):
        # 0 -> 50 -> 50 + 50 * 0.5 = 75 -> 75 + 25 * (-0.2) = 70
        out = accumulate_progress(torch.tensor([50.0, 50.0, -20.0], dtype=torch.float64))
        torch.testing.assert_close(out, torch.tensor([0.0, 50.0, 75.0, 70.0], dtype=torch.float64))
        # a regression first: 0 -> -50 -> -50 + 150 * 0.5 = 25
        out = accumulate_progress(torch.tensor([-50.0, 50.0], dtype=torch.float64))
        torch.testing.assert_close(out, torch.tensor([0.0, -50.0, 25.0], dtype=torch.float64))
        # full progress is absorbing: (100 - 100) * c = 0
        out = accumulate_progress(torch.tensor([100.0, -50.0, 30.0], dtype=torch.float64))
        torch.testing.assert_close(
            out, torch.tensor([0.0, 100.0, 100.0, 100.0], dtype=torch.float64)
        )

    def test_matches_loop_batched(self):
        gen = torch.Generator().manual_seed(0)
        deltas = torch.rand(3, 4, 17, generator=gen, dtype=torch.float64) * 200.0 - 100.0
        out = accumulate_progress(deltas)
        assert out.shape == (3, 4, 18)
        expected = torch.tensor(
            [[loop_progress(row) for row in block] for block in deltas.tolist()],
            dtype=torch.float64,
        )
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-9)

    @settings(max_examples=50, deadline=None)
    @given(
        st.lists(
            st.floats(min_value=-100.0, max_value=100.0, allow_nan=False), min_size=1, max_size=30
        )
    )
    def test_matches_loop_property(self, deltas):
        out = accumulate_progress(torch.tensor(deltas, dtype=torch.float64))
        expected = torch.tensor(loop_progress(deltas), dtype=torch.float64)
        torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)

    def test_bounds_are_accepted(self):
        out = accumulate_progress(torch.tensor([-100.0, 100.0], dtype=torch.float64))
        torch.testing.assert_close(out, torch.tensor([0.0, -100.0, 100.0], dtype=torch.float64))

    @pytest.mark.parametrize("bad", [100.5, -101.0, float("nan"), float("inf"), -float("inf")])
    def test_rejects_out_of_range_or_non_finite(self, bad):
        with pytest.raises(ValueError, match="within \\[-100, 100\\]"):
            accumulate_progress(torch.tensor([[10.0, 20.0], [bad, 5.0]]))

    def test_no_interval_gives_v0_only(self):
        # Returns [..., M + 1] with v_0 = 0 prepended: an episode shorter than one
        # interval (M = 0) still has its v_0.
        torch.testing.assert_close(accumulate_progress(torch.zeros(0)), torch.zeros(1))
        assert accumulate_progress(torch.zeros(3, 0)).shape == (3, 1)

    def test_integer_input_is_promoted(self):
        out = accumulate_progress(torch.tensor([50, 50]))
        assert out.dtype == torch.get_default_dtype()
        torch.testing.assert_close(out, torch.tensor([0.0, 50.0, 75.0]))

    def test_dtype_and_device(self, dtype, device):
        deltas = torch.tensor([[20.0, -10.0, 60.0]], dtype=dtype, device=device)
        out = accumulate_progress(deltas)
        assert out.dtype == dtype and out.device == deltas.device
        expected = torch.tensor([loop_progress([20.0, -10.0, 60.0])], dtype=dtype, device=device)
        torch.testing.assert_close(out, expected)


class TestProgressPeak:
    def test_hand_values(self):
        P, idx = progress_peak(torch.tensor([0.0, 60.0, 96.0, 96.0, 80.0], dtype=torch.float64))
        assert P.item() == pytest.approx(0.96, abs=1e-15)
        assert idx.item() == 2  # earliest of the tied maxima
        assert idx.dtype == torch.int64

    def test_all_equal_gives_index_zero(self):
        P, idx = progress_peak(torch.zeros(4, dtype=torch.float64))
        assert P.item() == 0.0 and idx.item() == 0

    def test_batched_against_loop_with_ties(self):
        gen = torch.Generator().manual_seed(1)
        # small integer values: many ties, so the earliest-argmax rule is exercised
        v = torch.randint(0, 4, (5, 6, 9), generator=gen).to(torch.float64) * 25.0
        P, idx = progress_peak(v)
        assert P.shape == idx.shape == (5, 6)
        rows = v.reshape(-1, 9).tolist()
        expected = [loop_peak(r) for r in rows]
        torch.testing.assert_close(
            P.reshape(-1), torch.tensor([e[0] for e in expected], dtype=torch.float64)
        )
        assert idx.reshape(-1).tolist() == [e[1] for e in expected]
        # numpy's argmax returns the first maximiser too
        assert idx.reshape(-1).tolist() == np.argmax(np.array(rows), axis=-1).tolist()

    def test_on_accumulated_progress(self):
        # 0 -> 50 -> 75 -> 70 -> 70 + 30 * 0.5 = 85 -> 85 - 85 * 0.1 = 76.5
        v = accumulate_progress(torch.tensor([50.0, 50.0, -20.0, 50.0, -10.0], dtype=torch.float64))
        P, idx = progress_peak(v)
        assert P.item() == pytest.approx(0.85, abs=1e-12)
        assert idx.item() == 4

    def test_empty_raises(self):
        with pytest.raises(ValueError):
            progress_peak(torch.zeros(3, 0))

    def test_dtype_and_device(self, dtype, device):
        v = torch.tensor([[0.0, 40.0, 30.0], [0.0, 10.0, 90.0]], dtype=dtype, device=device)
        P, idx = progress_peak(v)
        assert P.dtype == dtype and P.device == v.device and idx.device == v.device
        torch.testing.assert_close(P, torch.tensor([0.4, 0.9], dtype=dtype, device=device))
        assert idx.tolist() == [1, 2]
