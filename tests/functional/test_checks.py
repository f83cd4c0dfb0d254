"""Bad numbers stop at the door of the functional API (issue 11, item 5).

Every entry point where a NaN/Inf would travel on silently raises a ``ValueError`` naming
the function, the argument and what was wrong; each case below asserts the exact message.
Values outside a mask (``-inf`` placeholders of missing candidates) are never read.
"""

import math

import pytest
import torch

from rts_torchrl.functional import (
    cosine_topk,
    dtw,
    dtw_keep_mask,
    gripper_vote,
    guidance_t0,
    inconsistency_scores,
    pairwise_dtw,
    prior_init,
    progress_peak,
    retrieval_confidence,
    so3_weighted_mean,
    softmax_weights,
)
from rts_torchrl.functional._checks import check_finite, check_number
from rts_torchrl.functional._masked import masked_mean, masked_std

NAN, INF = float("nan"), float("inf")
ALL3 = torch.ones(3, dtype=torch.bool)


def raises(fn, message):
    with pytest.raises(ValueError) as info:
        fn()
    assert str(info.value) == message


class TestCheckFinite:
    def test_counts_and_first_index(self):
        x = torch.tensor([[0.0, 1.0], [NAN, INF], [-INF, NAN]])
        raises(lambda: check_finite(x, "f", "x"),
               "f: x must be finite, got 2 NaN and 2 Inf among its 6 values (first at index "
               "(1, 0)).")

    def test_mask_and_hint(self):
        x = torch.tensor([-INF, 1.0, NAN])
        check_finite(x, "f", "x", where=torch.tensor([False, True, False]))
        raises(lambda: check_finite(x, "f", "x", where=torch.tensor([False, True, True]),
                                    where_name="m", hint="Do this."),
               "f: x must be finite where m is True, got 1 NaN and 0 Inf among its 3 values "
               "(first at index (2,)). Do this.")

    def test_an_overflowing_sum_of_finite_values_passes(self):
        big = torch.full((4,), 3e38, dtype=torch.float32)
        assert not math.isfinite(big.sum().item())
        check_finite(big, "f", "x")

    def test_integer_and_bool_tensors_pass(self):
        check_finite(torch.arange(5), "f", "x")
        check_finite(torch.ones(2, dtype=torch.bool), "f", "x")
        check_finite(torch.zeros(2, 3, dtype=torch.uint8), "f", "x")

    def test_number(self):
        raises(lambda: check_number(NAN, "f", "p"), "f: p must be a finite number, got nan.")
        raises(lambda: check_number(0.0, "f", "p", low=0.0, low_open=True),
               "f: p must be a finite number in (0, inf), got 0.0.")
        raises(lambda: check_number(1.5, "f", "p", low=0.0, high=1.0),
               "f: p must be a finite number in [0, 1], got 1.5.")
        raises(lambda: check_number("x", "f", "p"), "f: p must be a finite number, got 'x'.")
        check_number(1, "f", "p", low=0.0, high=1.0)


class TestDTW:
    def test_dtw(self):
        a = torch.tensor([[0.0], [NAN], [2.0]])
        raises(lambda: dtw(a, torch.zeros(2, 1)),
               "dtw: a must be finite, got 1 NaN and 0 Inf among its 3 values (first at index "
               "(1, 0)).")
        raises(lambda: dtw(torch.zeros(2, 1), torch.tensor([[INF], [0.0]])),
               "dtw: b must be finite, got 0 NaN and 1 Inf among its 2 values (first at index "
               "(0, 0)).")

    def test_pairwise_dtw_reads_valid_chunks_only(self):
        chunks = torch.randn(4, 5, 2, generator=torch.Generator().manual_seed(0))
        bad = chunks.clone()
        bad[2, 3, 1] = NAN
        raises(lambda: pairwise_dtw(bad),
               "pairwise_dtw: chunks must be finite, got 1 NaN and 0 Inf among its 40 values "
               "(first at index (2, 3, 1)).")
        raises(lambda: pairwise_dtw(bad, torch.tensor([True, False, True, True])),
               "pairwise_dtw: chunks must be finite where mask is True, got 1 NaN and 0 Inf "
               "among its 40 values (first at index (2, 3, 1)).")
        mask = torch.tensor([True, True, False, True])  # the bad chunk is not a candidate
        torch.testing.assert_close(pairwise_dtw(bad, mask), pairwise_dtw(chunks, mask))

    def test_inconsistency_scores(self):
        d = torch.tensor([[0.0, 1.0, INF], [1.0, 0.0, NAN], [INF, NAN, 0.0]])
        mask = torch.tensor([True, True, False])
        assert inconsistency_scores(d, mask).tolist() == [1.0, 1.0, 0.0]
        raises(lambda: inconsistency_scores(d, ALL3),
               "inconsistency_scores: dist must be finite where the pair mask (both candidates "
               "valid) is True, got 2 NaN and 2 Inf among its 9 values (first at index (0, 2)).")

    def test_dtw_keep_mask(self):
        r = torch.tensor([1.0, NAN, 1.0])
        assert dtw_keep_mask(r, torch.tensor([True, False, True])).tolist() == [True, False, True]
        raises(lambda: dtw_keep_mask(r, ALL3),
               "dtw_keep_mask: r must be finite where mask is True, got 1 NaN and 0 Inf among "
               "its 3 values (first at index (1,)).")
        raises(lambda: dtw_keep_mask(torch.ones(3), ALL3, kappa=NAN),
               "dtw_keep_mask: kappa must be a finite number in [0, inf), got nan.")
        raises(lambda: dtw_keep_mask(torch.ones(3), ALL3, kappa=-1.0),
               "dtw_keep_mask: kappa must be a finite number in [0, inf), got -1.0.")


class TestAggregation:
    def test_softmax_weights(self):
        mask = torch.tensor([True, True, False])
        w = softmax_weights(torch.tensor([0.9, 0.8, -INF]), mask, 0.1)
        torch.testing.assert_close(w, torch.tensor([0.7311, 0.2689, 0.0]), atol=1e-4, rtol=0)
        assert softmax_weights(torch.tensor([0.9, 0.8, NAN]), mask, 0.1).isfinite().all()
        raises(lambda: softmax_weights(torch.tensor([0.9, NAN, 0.1]), mask, 0.1),
               "softmax_weights: sims must be finite where mask is True, got 1 NaN and 0 Inf "
               "among its 3 values (first at index (1,)).")
        raises(lambda: softmax_weights(torch.tensor([INF, 0.8, 0.1]), mask, 0.1),
               "softmax_weights: sims must be finite where mask is True, got 0 NaN and 1 Inf "
               "among its 3 values (first at index (0,)).")
        for tau in (NAN, INF, 0.0):
            raises(lambda tau=tau: softmax_weights(torch.zeros(3), mask, tau),
                   f"softmax_weights: tau must be a finite number in (0, inf), got {tau!r}.")

    def test_gripper_vote(self):
        g, w, s = torch.tensor([1.0, 1.0, 0.0]), torch.tensor([0.4, 0.4, 0.2]), torch.ones(3)
        raises(lambda: gripper_vote(torch.tensor([1.0, NAN, 0.0]), w, s),
               "gripper_vote: commands must be finite, got 1 NaN and 0 Inf among its 3 values "
               "(first at index (1,)).")
        raises(lambda: gripper_vote(g, torch.tensor([0.4, NAN, 0.2]), s, mode="continuous"),
               "gripper_vote: weights must be finite, got 1 NaN and 0 Inf among its 3 values "
               "(first at index (1,)).")
        raises(lambda: gripper_vote(g, torch.tensor([0.6, 0.6, -0.2]), s),
               "gripper_vote: weights must be >= 0, got min -0.20000000298023224.")
        raises(lambda: gripper_vote(g, w, torch.tensor([1.0, NAN, 1.0])),
               "gripper_vote: sims must not be NaN where weights > 0.")
        raises(lambda: gripper_vote(g, w, s, mode="continuous", low=NAN),
               "gripper_vote: low must be finite, got 1 NaN and 0 Inf among its 1 values "
               "(first at index ()).")

    def test_so3_weighted_mean(self):
        z = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.6]])
        # a NaN weight used to return the identity rotation
        raises(lambda: so3_weighted_mean(z, torch.tensor([1.0, NAN])),
               "so3_weighted_mean: weights must be finite, got 1 NaN and 0 Inf among its 2 "
               "values (first at index (1,)).")
        # a zero weight does not excuse a NaN rotation: 0 * NaN poisons the mean
        raises(lambda: so3_weighted_mean(torch.tensor([[0.0, 0.0, 0.2], [NAN, 0.0, 0.0]]),
                                         torch.tensor([1.0, 0.0])),
               "so3_weighted_mean: rotvecs must be finite, got 1 NaN and 0 Inf among its 6 "
               "values (first at index (1, 0)).")
        raises(lambda: so3_weighted_mean(z, torch.tensor([1.0, -0.5])),
               "so3_weighted_mean: weights must be >= 0, got min -0.5.")
        raises(lambda: so3_weighted_mean(z, torch.ones(2), tol=0.0),
               "so3_weighted_mean: tol must be a finite number in (0, inf), got 0.0.")
        raises(lambda: so3_weighted_mean(z, torch.ones(2), max_iter=0),
               "so3_weighted_mean: max_iter must be an int >= 1, got 0.")


class TestGuidance:
    @pytest.mark.parametrize("fn", [retrieval_confidence, guidance_t0],
                             ids=["retrieval_confidence", "guidance_t0"])
    def test_inputs_and_parameters(self, fn):
        name = fn.__name__
        ok = torch.tensor([0.99, 0.98])
        raises(lambda: fn(torch.tensor([0.99, NAN]), torch.zeros(2), s_ref=0.9),
               f"{name}: mean_sim must be finite, got 1 NaN and 0 Inf among its 2 values "
               "(first at index (1,)).")
        raises(lambda: fn(ok, torch.tensor([INF, 0.0]), s_ref=0.9),
               f"{name}: sigma_dtw must be finite, got 0 NaN and 1 Inf among its 2 values "
               "(first at index (0,)).")
        raises(lambda: fn(ok, torch.zeros(2), s_ref=NAN),
               f"{name}: s_ref must be a finite number, got nan.")
        raises(lambda: fn(ok, torch.zeros(2), s_ref=0.9, c_max=-1.0),
               f"{name}: c_max must be a finite number in [0, inf), got -1.0.")
        raises(lambda: fn(ok, torch.zeros(2), s_ref=0.9, s_scale=0.0),
               f"{name}: s_scale must be a finite number in (0, inf), got 0.0.")

    def test_guidance_t0_own_parameters(self):
        ok = torch.tensor(0.99)
        raises(lambda: guidance_t0(ok, torch.tensor(0.0), s_ref=0.9, gamma=INF),
               "guidance_t0: gamma must be a finite number, got inf.")
        raises(lambda: guidance_t0(ok, torch.tensor(0.0), s_ref=0.9, t_min=2.0),
               "guidance_t0: t_min must be a finite number in [0, 1], got 2.0.")

    def test_prior_init(self):
        ok = torch.zeros(2, 3)
        bad = ok.clone()
        bad[1, 2] = NAN
        raises(lambda: prior_init(bad, ok, 0.5),
               "prior_init: prior must be finite, got 1 NaN and 0 Inf among its 6 values "
               "(first at index (1, 2)).")
        raises(lambda: prior_init(ok, bad.nan_to_num(nan=INF), 0.5),
               "prior_init: noise must be finite, got 0 NaN and 1 Inf among its 6 values "
               "(first at index (1, 2)).")
        raises(lambda: prior_init(ok, ok, torch.tensor([0.5, NAN])),
               "prior_init: t0 must be finite, got 1 NaN and 0 Inf among its 2 values (first "
               "at index (1,)).")
        raises(lambda: prior_init(ok, ok, torch.tensor([0.5, 1.5])),
               "prior_init: t0 must lie in [0, 1], got min 0.5, max 1.5.")


class TestRetrieval:
    def test_query_keys_threshold(self):
        keys = torch.eye(4)
        raises(lambda: cosine_topk(torch.tensor([[1.0, NAN, 0.0, 0.0]]), keys, 2),
               "cosine_topk: query must be finite, got 1 NaN and 0 Inf among its 4 values "
               "(first at index (0, 1)).")
        bad = keys.clone()
        bad[2, 0] = NAN
        bad[3, 1] = INF
        raises(lambda: cosine_topk(torch.ones(2, 4), bad, 2),
               "cosine_topk: keys must be finite, but rows [2, 3] hold NaN/Inf values (they "
               "give NaN similarities).")
        # a bad row outside `valid` is never served, so it is not an error
        valid = torch.tensor([True, True, False, False])
        _, idx, mask = cosine_topk(torch.tensor([[1.0, 0.5, 0.0, 0.0]]), bad, 3, valid=valid)
        assert idx.tolist() == [[0, 1, 0]] and mask.tolist() == [[True, True, False]]
        raises(lambda: cosine_topk(torch.ones(1, 4), keys, 2, threshold=NAN),
               "cosine_topk: threshold must not be NaN (use -inf for no gate).")


def test_progress_peak():
    raises(lambda: progress_peak(torch.tensor([0.0, NAN, 50.0])),
           "progress_peak: v must be finite, got 1 NaN and 0 Inf among its 3 values (first at "
           "index (1,)).")


def test_masked_reductions_read_only_the_mask():
    x = torch.tensor([1.0, 3.0, -INF, NAN])
    mask = torch.tensor([True, True, False, False])
    assert masked_mean(x, mask).item() == 2.0 and masked_std(x, mask).item() == 1.0
    # inside the mask a NaN is kept, not hidden as 0 (the old nan_to_num did that)
    assert masked_mean(x, torch.tensor([True, False, False, True])).isnan()
