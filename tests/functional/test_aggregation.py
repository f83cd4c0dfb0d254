"""softmax_weights and gripper_vote (Sec. 3.2 and App. "Component-Aware Aggregation")."""

import math

import numpy as np
import pytest
import torch

from rts_torchrl.functional import gripper_vote, softmax_weights

F64 = torch.float64


def numpy_softmax(sims, mask, tau):
    """w_i = exp((s_i - max_I s) / tau) / sum_I exp((s_j - max_I s) / tau) on I, 0 elsewhere."""
    out = np.zeros_like(sims)
    if mask.any():
        top = sims[mask].max()
        e = np.exp((sims[mask] - top) / tau)
        out[mask] = e / e.sum()
    return out


def naive_vote(commands, weights, sims, contested=0.7):
    """P(c) = sum_i w_i [g_i = c] / sum_i w_i over w_i > 0; the nearest neighbour if contested."""
    active = [i for i, w in enumerate(weights) if w > 0]
    total = sum(weights[i] for i in active)
    share = {}
    for i in active:
        share[commands[i]] = share.get(commands[i], 0.0) + weights[i] / total
    winner = max(share, key=share.get)
    if share[winner] >= contested:
        return winner
    return commands[max(active, key=lambda i: sims[i])]


class TestSoftmaxWeights:
    def test_hand_values(self):
        w = softmax_weights(
            torch.tensor([0.9, 0.8, 0.1], dtype=F64), torch.tensor([True, True, False]), 0.1
        )
        # exp(0) and exp(-1) over their sum; the masked candidate gets nothing
        z = 1.0 + math.exp(-1.0)
        torch.testing.assert_close(w, torch.tensor([1.0 / z, math.exp(-1.0) / z, 0.0], dtype=F64))

    def test_uniform_for_equal_sims(self):
        w = softmax_weights(
            torch.full((5,), 0.3, dtype=F64), torch.tensor([1, 1, 0, 1, 1]).bool(), 0.05
        )
        torch.testing.assert_close(w, torch.tensor([0.25, 0.25, 0.0, 0.25, 0.25], dtype=F64))

    @pytest.mark.parametrize("tau", [0.01, 0.1, 1.0, 7.0])
    def test_matches_formula_batched(self, tau):
        gen = torch.Generator().manual_seed(0)
        sims = torch.rand(6, 4, 9, generator=gen, dtype=F64)
        mask = torch.rand(6, 4, 9, generator=gen) > 0.4
        mask[0, 0] = False  # an empty row
        w = softmax_weights(sims, mask, tau)
        assert w.shape == sims.shape
        for idx in np.ndindex(6, 4):
            ref = numpy_softmax(sims[idx].numpy(), mask[idx].numpy(), tau)
            np.testing.assert_allclose(w[idx].numpy(), ref, rtol=1e-12, atol=0)
        torch.testing.assert_close(w.sum(-1), mask.any(-1).to(F64))
        assert (w[~mask] == 0).all()
        assert (w[mask] > 0).all()

    def test_empty_mask_gives_zero_row(self):
        w = softmax_weights(
            torch.tensor([[0.5, 0.2], [0.1, 0.9]]),
            torch.tensor([[False, False], [True, False]]),
            0.1,
        )
        assert torch.equal(w, torch.tensor([[0.0, 0.0], [1.0, 0.0]]))
        assert torch.isfinite(w).all()

    @pytest.mark.parametrize("shift", [-3.0, 5.0, 1e3])
    def test_invariant_to_constant_shift(self, shift):
        gen = torch.Generator().manual_seed(1)
        sims = torch.rand(3, 7, generator=gen, dtype=F64)
        mask = torch.rand(3, 7, generator=gen) > 0.3
        torch.testing.assert_close(
            softmax_weights(sims + shift, mask, 0.2), softmax_weights(sims, mask, 0.2)
        )

    def test_no_overflow_for_large_gaps(self):
        w = softmax_weights(
            torch.tensor([1000.0, 0.0, -1000.0]), torch.ones(3, dtype=torch.bool), 1.0
        )
        assert torch.isfinite(w).all()
        torch.testing.assert_close(w, torch.tensor([1.0, 0.0, 0.0]))

    def test_masked_minus_inf_sims_are_harmless(self):
        # cosine_topk pads with sims = -inf and mask = False
        sims = torch.tensor([0.8, 0.7, -math.inf, -math.inf])
        w = softmax_weights(sims, torch.tensor([True, True, False, False]), 0.1)
        z = 1.0 + math.exp(-1.0)
        torch.testing.assert_close(w, torch.tensor([1.0 / z, math.exp(-1.0) / z, 0.0, 0.0]))

    @pytest.mark.parametrize("tau", [0.0, -0.5, float("nan")])
    def test_bad_tau_raises(self, tau):
        with pytest.raises(ValueError):
            softmax_weights(torch.rand(3), torch.ones(3, dtype=torch.bool), tau)

    def test_dtype_and_device(self, dtype, device):
        sims = torch.tensor([0.9, 0.8, 0.1], dtype=dtype, device=device)
        w = softmax_weights(sims, torch.tensor([True, True, False], device=device), 0.1)
        assert w.dtype == dtype and w.device == device
        z = 1.0 + math.exp(-1.0)
        torch.testing.assert_close(
            w, torch.tensor([1.0 / z, math.exp(-1.0) / z, 0.0], dtype=dtype, device=device)
        )


class TestGripperVoteDiscrete:
    def test_docstring_values(self):
        g = torch.tensor([1.0, 1.0, 0.0])
        sims = torch.tensor([0.7, 0.8, 0.9])
        assert gripper_vote(g, torch.tensor([0.4, 0.4, 0.2]), sims).item() == 1.0  # 0.8 >= 0.7
        assert gripper_vote(g, torch.tensor([0.3, 0.3, 0.4]), sims).item() == 0.0  # 0.6: contested

    def test_clear_vote(self):
        g = torch.tensor([1.0, 0.0, 1.0, 0.0])
        w = torch.tensor([0.5, 0.1, 0.3, 0.1])
        sims = torch.tensor([0.1, 0.9, 0.2, 0.8])  # the nearest neighbour disagrees
        assert gripper_vote(g, w, sims).item() == 1.0

    def test_contested_uses_most_similar(self):
        g = torch.tensor([1.0, 0.0, 1.0, 0.0])
        w = torch.tensor([0.3, 0.3, 0.2, 0.2])  # 0.5 / 0.5
        assert gripper_vote(g, w, torch.tensor([0.1, 0.2, 0.3, 0.9])).item() == 0.0
        assert gripper_vote(g, w, torch.tensor([0.1, 0.2, 0.9, 0.3])).item() == 1.0

    def test_threshold_is_inclusive(self):
        g = torch.tensor([1.0, 1.0, 1.0, 0.0])
        w = torch.tensor([1.0, 1.0, 1.0, 1.0])  # share 0.75, exactly representable
        sims = torch.tensor([0.1, 0.2, 0.3, 0.9])
        assert gripper_vote(g, w, sims, contested=0.75).item() == 1.0
        assert gripper_vote(g, w, sims, contested=0.76).item() == 0.0

    def test_unnormalised_weights(self):
        g = torch.tensor([0.0, 0.0, 1.0])
        assert (
            gripper_vote(g, torch.tensor([2.0, 2.0, 1.0]), torch.tensor([0.1, 0.2, 0.3])).item()
            == 0.0
        )

    def test_zero_weight_candidates_ignored(self):
        sims = torch.tensor([0.1, 0.2, 0.3, 0.99])
        # the zero-weight candidate would make the vote 0.5 / 0.5 if it counted
        g = torch.tensor([1.0, 1.0, 0.0, 0.0])
        assert gripper_vote(g, torch.tensor([0.45, 0.45, 0.1, 0.0]), sims).item() == 1.0
        # and is not the "most similar" candidate of a contested vote, however similar
        g = torch.tensor([1.0, 1.0, 0.0, 1.0])
        w = torch.tensor([0.35, 0.35, 0.3, 0.0])
        assert gripper_vote(g, w, sims, contested=0.75).item() == 0.0

    def test_three_commands(self):
        g = torch.tensor([-1.0, 0.0, 1.0, 1.0, 0.0])
        w = torch.tensor([0.05, 0.1, 0.4, 0.35, 0.1])
        sims = torch.tensor([0.9, 0.1, 0.2, 0.3, 0.4])
        assert gripper_vote(g, w, sims).item() == 1.0  # 0.75
        assert gripper_vote(g, w, sims, contested=0.8).item() == -1.0  # fallback: sims 0.9

    def test_batched_matches_naive(self):
        gen = torch.Generator().manual_seed(2)
        b, h, k = 8, 6, 7
        commands = torch.randint(0, 2, (b, h, k), generator=gen).to(F64)
        weights = torch.rand(b, 1, k, generator=gen, dtype=F64)
        weights = weights.masked_fill(torch.rand(b, 1, k, generator=gen) < 0.3, 0.0)
        weights[:, :, 0] += 0.1  # at least one active candidate per row
        sims = torch.rand(b, 1, k, generator=gen, dtype=F64)
        out = gripper_vote(commands, weights, sims)
        assert out.shape == (b, h)
        expected = [
            [
                naive_vote(commands[i, j].tolist(), weights[i, 0].tolist(), sims[i, 0].tolist())
                for j in range(h)
            ]
            for i in range(b)
        ]
        assert out.tolist() == expected
        # contested rows really occur, so both branches were exercised
        picks = [
            [
                naive_vote(
                    commands[i, j].tolist(), weights[i, 0].tolist(), sims[i, 0].tolist(), 0.0
                )
                for j in range(h)
            ]
            for i in range(b)
        ]
        assert picks != expected

    @pytest.mark.parametrize("contested", [-0.1, 1.5])
    def test_bad_contested_raises(self, contested):
        with pytest.raises(ValueError):
            gripper_vote(torch.ones(3), torch.ones(3), torch.ones(3), contested)

    def test_bad_mode_raises(self):
        with pytest.raises(ValueError):
            gripper_vote(torch.ones(3), torch.ones(3), torch.ones(3), mode="median")

    def test_dtype_and_device(self, dtype, device):
        g = torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
        out = gripper_vote(
            g,
            torch.tensor([0.4, 0.4, 0.2], device=device),
            torch.tensor([0.7, 0.8, 0.9], device=device),
        )
        assert out.dtype == dtype and out.device == device
        assert out.tolist() == [1.0, 0.0]


class TestGripperVoteContinuous:
    def test_weighted_mean(self):
        g = torch.tensor([0.2, 0.6, 1.0], dtype=F64)
        w = torch.tensor([0.5, 0.25, 0.25], dtype=F64)
        out = gripper_vote(g, w, torch.zeros(3, dtype=F64), mode="continuous")
        assert out.item() == pytest.approx(0.5 * 0.2 + 0.25 * 0.6 + 0.25 * 1.0, abs=1e-15)

    def test_unnormalised_weights_and_zero_weights(self):
        g = torch.tensor([0.2, 0.6, 100.0], dtype=F64)
        out = gripper_vote(
            g,
            torch.tensor([2.0, 6.0, 0.0], dtype=F64),
            torch.zeros(3, dtype=F64),
            mode="continuous",
        )
        assert out.item() == pytest.approx((2 * 0.2 + 6 * 0.6) / 8, abs=1e-15)

    def test_batched_clipped_to_bounds(self):
        gen = torch.Generator().manual_seed(3)
        b, h, k = 4, 5, 6
        commands = torch.rand(b, h, k, generator=gen, dtype=F64) * 6.0 - 2.5  # in [-2.5, 3.5]
        weights = torch.rand(b, 1, k, generator=gen, dtype=F64)
        out = gripper_vote(
            commands, weights, torch.zeros(b, 1, k, dtype=F64), mode="continuous", low=0.0, high=1.0
        )
        c, w = commands.numpy(), weights.numpy()
        mean = (w * c).sum(-1) / w.sum(-1)
        np.testing.assert_allclose(out.numpy(), np.clip(mean, 0.0, 1.0), rtol=1e-12)
        outside = (mean < 0) | (mean > 1)
        assert outside.any() and not outside.all()  # the clip acted on some entries only
        extreme = gripper_vote(
            torch.tensor([[2.0, 3.0], [-2.0, -1.0]], dtype=F64),
            torch.ones(2, dtype=F64),
            torch.zeros(2),
            mode="continuous",
            low=0.0,
            high=1.0,
        )
        assert extreme.tolist() == [1.0, 0.0]

    def test_one_sided_and_tensor_bounds(self):
        g = torch.tensor([[2.0, 4.0], [-3.0, -1.0]], dtype=F64)  # means 3 and -2
        w = torch.ones(2, dtype=F64)
        sims = torch.zeros(2, dtype=F64)
        assert gripper_vote(g, w, sims, mode="continuous", high=1.0).tolist() == [1.0, -2.0]
        assert gripper_vote(g, w, sims, mode="continuous", low=-1.0).tolist() == [3.0, -1.0]
        assert gripper_vote(g, w, sims, mode="continuous").tolist() == [3.0, -2.0]
        low, high = torch.tensor([0.0, -2.5], dtype=F64), torch.tensor([2.5, 0.0], dtype=F64)
        assert gripper_vote(g, w, sims, mode="continuous", low=low, high=high).tolist() == [
            2.5,
            -2.0,
        ]

    def test_dtype_and_device(self, dtype, device):
        g = torch.tensor([0.2, 0.6, 1.4], dtype=dtype, device=device)
        w = torch.tensor([0.25, 0.25, 0.5], dtype=torch.float64, device=device)
        out = gripper_vote(
            g, w, torch.zeros(3, device=device), mode="continuous", low=0.0, high=1.0
        )
        assert out.dtype == dtype and out.device == device
        assert out.item() == pytest.approx(0.9, abs=1e-6)
