"""DTW, pairwise DTW and the DTW consistency filter (Sec. 3.2, DESIGN "DTW").

References: a brute-force Python recursion over the full cumulative-cost matrix,
dtaidistance's ``dtw_ndim`` and tslearn's ``dtw`` / ``cdist_dtw``.
"""

import math

import numpy as np
import pytest
import torch
from dtaidistance import dtw_ndim
from tslearn.metrics import cdist_dtw
from tslearn.metrics import dtw as tslearn_dtw

from rts_torchrl.functional import dtw, dtw_keep_mask, inconsistency_scores, pairwise_dtw
from rts_torchrl.functional._dtw_kernel import dtw_pairs, dtw_pairs_torch, kernel_available


def brute_force_dtw(a, b):
    """sqrt of C[H, W], C[i, j] = ||a_i - b_j||^2 + min(C[i-1, j], C[i, j-1], C[i-1, j-1])."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    rows, cols = len(a), len(b)
    acc = [[math.inf] * (cols + 1) for _ in range(rows + 1)]
    acc[0][0] = 0.0
    for i in range(1, rows + 1):
        for j in range(1, cols + 1):
            cost = float(((a[i - 1] - b[j - 1]) ** 2).sum())
            acc[i][j] = cost + min(acc[i - 1][j], acc[i][j - 1], acc[i - 1][j - 1])
    return math.sqrt(acc[rows][cols])


def numpy_inconsistency(dist, mask):
    """r_i = numpy.median of d_ij over valid j != i; 0 where i is invalid or alone."""
    k = len(mask)
    out = np.zeros(k)
    for i in range(k):
        peers = [dist[i, j] for j in range(k) if mask[i] and mask[j] and j != i]
        out[i] = np.median(peers) if peers else 0.0
    return out


def numpy_keep(r, mask, kappa):
    """keep_i = r_i <= median(r) + kappa * median(|r - median(r)|) over valid; < 3 valid keeps all."""
    mask = np.asarray(mask, dtype=bool)
    if mask.sum() < 3:
        return mask.copy()
    rv = r[mask]
    med = np.median(rv)
    mad = np.median(np.abs(rv - med))
    return mask & (r <= med + kappa * mad)


def randn(*shape, seed, dtype=torch.float64):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


UNEQUAL = [(1, 1, 1), (1, 7, 3), (7, 1, 3), (2, 3, 1), (13, 29, 5), (50, 37, 14)]


class TestDTW:
    def test_hand_values(self):
        # docstring: path (0,0),(1,0)|(1,1),(2,1): 0 + 1 + 0
        a = torch.tensor([[0.0], [1.0], [2.0]], dtype=torch.float64)
        b = torch.tensor([[0.0], [2.0]], dtype=torch.float64)
        assert dtw(a, b).item() == pytest.approx(1.0, abs=1e-15)
        # a time-warped copy costs nothing
        a = torch.tensor([[0.0, 1.0], [0.0, 1.0], [3.0, -1.0]], dtype=torch.float64)
        b = torch.tensor([[0.0, 1.0], [3.0, -1.0], [3.0, -1.0], [3.0, -1.0]], dtype=torch.float64)
        assert dtw(a, b).item() == 0.0
        # one step against W steps: every b_j is matched to a_0
        a = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
        b = torch.tensor([[1.0, 2.0], [2.0, 2.0], [1.0, 0.0]], dtype=torch.float64)
        assert dtw(a, b).item() == pytest.approx(math.sqrt(0 + 1 + 4), abs=1e-15)

    @pytest.mark.parametrize(("h", "w", "d"), UNEQUAL)
    def test_matches_brute_force_and_libraries(self, h, w, d):
        a = randn(h, d, seed=h * 100 + w)
        b = randn(w, d, seed=h * 100 + w + 1) + 0.5
        got = dtw(a, b)
        assert got.dtype == torch.float64 and got.shape == ()
        ref = brute_force_dtw(a.numpy(), b.numpy())
        assert got.item() == pytest.approx(ref, rel=1e-9)
        assert got.item() == pytest.approx(dtw_ndim.distance(a.numpy(), b.numpy()), rel=1e-9)
        assert got.item() == pytest.approx(tslearn_dtw(a.numpy(), b.numpy()), rel=1e-9)

    def test_symmetric(self):
        a, b = randn(11, 4, seed=1), randn(17, 4, seed=2)
        assert dtw(a, b).item() == pytest.approx(dtw(b, a).item(), rel=1e-12)

    def test_broadcasts_batch_dims(self):
        a = randn(3, 1, 9, 2, seed=3)
        b = randn(4, 6, 2, seed=4)
        out = dtw(a, b)
        assert out.shape == (3, 4)
        for i in range(3):
            for j in range(4):
                assert out[i, j].item() == pytest.approx(brute_force_dtw(a[i, 0], b[j]), rel=1e-9)
        # an unbatched sequence against a batch
        out = dtw(a[0, 0], b)
        torch.testing.assert_close(out, torch.stack([dtw(a[0, 0], bj) for bj in b]))

    def test_non_contiguous_input(self):
        a = randn(8, 3, seed=5).T.contiguous().T  # same values, transposed strides
        b = randn(12, 3, seed=6)[::2]
        assert not a.is_contiguous() and not b.is_contiguous()
        assert dtw(a, b).item() == pytest.approx(brute_force_dtw(a, b), rel=1e-9)

    def test_float32_close_to_float64(self):
        a, b = randn(6, 30, 7, seed=7), randn(6, 45, 7, seed=8)
        out32 = dtw(a.float(), b.float())
        assert out32.dtype == torch.float32
        torch.testing.assert_close(out32.double(), dtw(a, b), rtol=1e-5, atol=1e-5)

    def test_mixed_dtypes_promote(self):
        a, b = randn(5, 2, seed=9), randn(4, 2, seed=10)
        out = dtw(a.float(), b)
        assert out.dtype == torch.float64
        assert out.item() == pytest.approx(brute_force_dtw(a.float().double(), b), rel=1e-9)

    def test_dtype_and_device(self, dtype, device):
        a, b = randn(2, 9, 3, seed=11), randn(2, 5, 3, seed=12)
        out = dtw(a.to(device, dtype), b.to(device, dtype))
        assert out.dtype == dtype and out.device == device and out.shape == (2,)
        ref = torch.tensor([brute_force_dtw(a[i], b[i]) for i in range(2)], dtype=torch.float64)
        torch.testing.assert_close(out.cpu().double(), ref, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize(
        ("a_shape", "b_shape"),
        [((5,), (5, 2)), ((5, 2), (5, 3)), ((0, 2), (4, 2)), ((4, 2), (0, 2))],
    )
    def test_bad_shapes_raise(self, a_shape, b_shape):
        with pytest.raises(ValueError):
            dtw(torch.zeros(a_shape), torch.zeros(b_shape))


@pytest.fixture(scope="module")
def chunks():
    """K = 10 chunks of H = 50 steps, D = 14 dims (the benchmark size of DESIGN.md)."""
    return randn(10, 50, 14, seed=20)


class TestPairwiseDTW:
    K, H, D = 10, 50, 14

    def test_matches_dtaidistance_and_tslearn(self, chunks):
        out = pairwise_dtw(chunks)
        assert out.shape == (self.K, self.K) and out.dtype == torch.float64
        x = chunks.numpy()
        np.testing.assert_allclose(out.numpy(), dtw_ndim.distance_matrix_fast(x), rtol=1e-9, atol=0)
        np.testing.assert_allclose(out.numpy(), cdist_dtw(x), rtol=1e-9, atol=0)

    def test_matches_brute_force(self, chunks):
        out = pairwise_dtw(chunks[:4, :20, :3])
        for i in range(4):
            for j in range(4):
                ref = brute_force_dtw(chunks[i, :20, :3], chunks[j, :20, :3])
                assert out[i, j].item() == pytest.approx(ref, rel=1e-9, abs=1e-12)

    def test_symmetric_zero_diagonal(self, chunks):
        out = pairwise_dtw(chunks)
        assert torch.equal(out, out.T)
        assert (out.diagonal() == 0).all()
        off = ~torch.eye(self.K, dtype=torch.bool)
        assert (out[off] > 0).all()

    def test_docstring_example(self):
        chunks = torch.tensor([[[0.0], [1.0]], [[0.0], [1.0]], [[3.0], [3.0]]], dtype=torch.float64)
        d = math.sqrt(9 + 4)
        expected = torch.tensor([[0, 0, d], [0, 0, d], [d, d, 0]], dtype=torch.float64)
        torch.testing.assert_close(pairwise_dtw(chunks), expected)

    def test_mask_makes_invalid_pairs_inf(self, chunks):
        mask = torch.tensor([True, False, True, True, False, True, True, True, True, False])
        full = pairwise_dtw(chunks)
        out = pairwise_dtw(chunks, mask)
        for i in range(self.K):
            for j in range(self.K):
                if i == j:
                    assert out[i, j].item() == 0.0
                elif mask[i] and mask[j]:
                    assert out[i, j].item() == full[i, j].item()
                else:
                    assert out[i, j].item() == math.inf

    def test_batched_equals_per_element(self):
        chunks = randn(3, 2, 5, 12, 4, seed=21)
        mask = torch.rand(3, 2, 5, generator=torch.Generator().manual_seed(0)) > 0.3
        out = pairwise_dtw(chunks, mask)
        assert out.shape == (3, 2, 5, 5)
        for b in range(3):
            for c in range(2):
                torch.testing.assert_close(
                    out[b, c], pairwise_dtw(chunks[b, c], mask[b, c]), rtol=0, atol=0
                )
        # [B, K, H, D] too
        torch.testing.assert_close(
            out[:, 0], pairwise_dtw(chunks[:, 0], mask[:, 0]), rtol=0, atol=0
        )

    def test_single_chunk(self):
        out = pairwise_dtw(randn(2, 1, 6, 3, seed=22))
        assert out.shape == (2, 1, 1) and (out == 0).all()

    def test_dtype_and_device(self, dtype, device):
        chunks = randn(4, 7, 3, seed=23)
        out = pairwise_dtw(chunks.to(device, dtype), torch.ones(4, dtype=torch.bool, device=device))
        assert out.dtype == dtype and out.device == device
        torch.testing.assert_close(out.cpu().double(), pairwise_dtw(chunks), rtol=1e-5, atol=1e-5)

    def test_rejects_low_rank_input(self):
        with pytest.raises(ValueError):
            pairwise_dtw(torch.zeros(5, 3))


def test_the_fused_filter_is_the_torch_path_bit_for_bit():
    """One kernel call (pairs, medians, outlier rule) against the torch ops around the
    pairwise kernel: decision-sized problems, near-identical and tied candidates, random masks
    and kappas, leading batch dims; float64 and a NaN take the torch path and its check."""
    from rts_torchrl.functional._dtw_kernel import fused_consistency_filter
    from rts_torchrl.functional.dtw import _consistency_filter_torch, consistency_filter

    if not kernel_available():
        pytest.skip("compiled DTW kernel not built here: the torch path is the only one")
    gen = torch.Generator().manual_seed(11)
    for case in range(300):
        b, k = int(torch.randint(1, 4, (1,), generator=gen)), int(torch.randint(1, 21, (1,), generator=gen))
        h, d = int(torch.randint(1, 51, (1,), generator=gen)), int(torch.randint(1, 15, (1,), generator=gen))
        centre = torch.randn(1, 1, h, d, generator=gen)
        chunks = centre + torch.rand(b, k, 1, 1, generator=gen) * torch.randn(b, k, h, d, generator=gen)
        if case % 3 == 0:
            chunks[:, : k // 2] = chunks[:, :1]  # exact ties: MAD 0, r equal to the bound
        mask = torch.rand(b, k, generator=gen) < float(torch.rand(1, generator=gen))
        kappa = float(torch.rand(1, generator=gen)) * 4
        shape = (2, b) if case % 5 == 0 else (b,)
        chunks, mask = chunks.expand(*shape[:-1], b, k, h, d), mask.expand(*shape[:-1], b, k)
        got = fused_consistency_filter(chunks, mask, kappa)
        ref = _consistency_filter_torch(chunks, mask, kappa)
        assert got is not None
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1]), case
        assert got[0].shape == mask.shape and got[1].dtype == torch.bool
    chunks = torch.randn(1, 5, 4, 2, dtype=torch.float64)
    mask = torch.ones(1, 5, dtype=torch.bool)
    assert fused_consistency_filter(chunks, mask, 2.0) is None  # float64: the torch path
    r, keep = consistency_filter(chunks, mask, 2.0)
    assert r.dtype == torch.float64 and keep.shape == (1, 5)
    big = torch.randn(40, 20, 50, 14)  # 19M DTW cells: the pairwise kernel's threads pay
    big_mask = torch.ones(40, 20, dtype=torch.bool)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert fused_consistency_filter(big, big_mask, 2.0) is None
        torch.set_num_threads(1)
        assert fused_consistency_filter(big[:2], big_mask[:2], 2.0) is not None
    finally:
        torch.set_num_threads(threads)
    bad = torch.randn(1, 5, 4, 2)
    bad[0, 2, 1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"pairwise_dtw: .*chunks"):
        consistency_filter(bad, mask, 2.0)
    bad_mask = mask.clone()
    bad_mask[0, 2] = False  # an invalid chunk is never read
    assert not consistency_filter(bad, bad_mask, 2.0)[1][0, 2]


class TestTorchFallbackEquivalence:
    """The pure-torch wavefront (used off-CPU and without a compiler) vs the compiled kernel."""

    @pytest.fixture(autouse=True)
    def _need_kernel(self):
        if not kernel_available():
            pytest.skip("compiled DTW kernel not built here: dtw_pairs is dtw_pairs_torch")

    @pytest.mark.parametrize(("h", "w", "d"), UNEQUAL)
    def test_reference_equivalence_float64(self, h, w, d):
        a, b = randn(9, h, d, seed=30 + h), randn(9, w, d, seed=31 + w)
        torch.testing.assert_close(dtw_pairs_torch(a, b), dtw_pairs(a, b), rtol=1e-9, atol=1e-12)

    def test_reference_equivalence_float32(self):
        a, b = randn(17, 50, 14, seed=32).float(), randn(17, 50, 14, seed=33).float()
        out = dtw_pairs_torch(a, b)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, dtw_pairs(a, b), rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize(("dtype", "rtol"), [(torch.float64, 1e-6), (torch.float32, 1e-3)])
    def test_reference_equivalence_near_duplicates(self, dtype, rtol):
        # Near-identical successful chunks are the filter's everyday input: DTW of a
        # chunk with a slightly perturbed copy must not be swamped by rounding.
        a = randn(8, 50, 14, seed=34).to(dtype)
        b = (a.double() + 1e-4 * randn(8, 50, 14, seed=35)).to(dtype)
        # exact DTW of the very values given (in float64 arithmetic)
        exact = torch.tensor([brute_force_dtw(a[p], b[p]) for p in range(8)], dtype=torch.float64)
        torch.testing.assert_close(dtw_pairs(a, b).double(), exact, rtol=rtol, atol=0)
        torch.testing.assert_close(dtw_pairs_torch(a, b).double(), exact, rtol=rtol, atol=0)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_identical_sequences_have_zero_distance(self, dtype):
        a = randn(4, 50, 14, seed=36).to(dtype)
        assert (dtw_pairs(a, a.clone()) == 0).all()
        torch.testing.assert_close(
            dtw_pairs_torch(a, a.clone()), torch.zeros(4, dtype=dtype), rtol=0, atol=1e-6
        )


class TestInconsistencyScores:
    def test_docstring_values(self):
        d = torch.tensor(
            [[0.0, 1.0, 2.0, 9.0], [1.0, 0.0, 3.0, 9.0], [2.0, 3.0, 0.0, 9.0], [9.0, 9.0, 9.0, 0.0]]
        )
        all_valid = torch.ones(4, dtype=torch.bool)
        torch.testing.assert_close(
            inconsistency_scores(d, all_valid), torch.tensor([2.0, 3.0, 3.0, 9.0])
        )
        last_out = torch.tensor([True, True, True, False])
        torch.testing.assert_close(
            inconsistency_scores(d, last_out), torch.tensor([1.5, 2.0, 2.5, 0.0])
        )

    def test_matches_numpy_median_batched(self):
        gen = torch.Generator().manual_seed(40)
        b, k = 12, 7
        raw = torch.rand(b, k, k, generator=gen, dtype=torch.float64) * 10.0
        dist = raw + raw.transpose(-1, -2)
        dist.diagonal(dim1=-2, dim2=-1).zero_()
        mask = torch.rand(b, k, generator=gen) > 0.35
        mask[0] = True  # all valid: 6 peers each, an even count
        mask[1, :4] = True  # 4 valid: 3 peers each, an odd count
        mask[1, 4:] = False
        mask[2] = False  # nothing valid
        mask[3] = False
        mask[3, 5] = True  # a single valid candidate: no peer
        out = inconsistency_scores(dist, mask)
        assert out.shape == (b, k)
        for i in range(b):
            ref = numpy_inconsistency(dist[i].numpy(), mask[i].numpy())
            np.testing.assert_allclose(out[i].numpy(), ref, rtol=1e-15, atol=0)

    def test_on_pairwise_dtw_with_inf_entries(self):
        chunks = randn(6, 10, 3, seed=41)
        mask = torch.tensor([True, True, False, True, True, True])
        dist = pairwise_dtw(chunks, mask)
        out = inconsistency_scores(dist, mask)
        assert torch.isfinite(out).all()
        np.testing.assert_allclose(
            out.numpy(), numpy_inconsistency(dist.numpy(), mask.numpy()), rtol=1e-15
        )

    def test_dtype_and_device(self, dtype, device):
        dist = torch.tensor(
            [[0.0, 1.0, 4.0], [1.0, 0.0, 2.0], [4.0, 2.0, 0.0]], dtype=dtype, device=device
        )
        out = inconsistency_scores(dist, torch.ones(3, dtype=torch.bool, device=device))
        assert out.dtype == dtype and out.device == device
        torch.testing.assert_close(out, torch.tensor([2.5, 1.5, 3.0], dtype=dtype, device=device))


class TestDTWKeepMask:
    def test_docstring_values(self):
        r = torch.tensor([1.0, 1.1, 0.9, 1.0, 5.0])
        # median 1.0, MAD median(0, .1, .1, 0, 4) = 0.1 -> keep r <= 1.2
        assert dtw_keep_mask(r, torch.ones(5, dtype=torch.bool)).tolist() == [True] * 4 + [False]

    @pytest.mark.parametrize("kappa", [0.0, 1.0, 2.0, 3.5])
    def test_matches_numpy_rule_batched(self, kappa):
        gen = torch.Generator().manual_seed(50)
        b, k = 40, 8
        r = torch.rand(b, k, generator=gen, dtype=torch.float64)
        outliers = torch.rand(b, k, generator=gen) > 0.85
        r = torch.where(outliers, r + 5.0 * torch.rand(b, k, generator=gen, dtype=torch.float64), r)
        mask = torch.rand(b, k, generator=gen) > 0.25
        mask[0] = True
        mask[1] = False
        mask[2, :2] = True  # exactly two valid: kept whatever their scores
        mask[2, 2:] = False
        r[2, 1] = 100.0
        mask[3, :3] = True  # exactly three valid: the rule applies
        mask[3, 3:] = False
        r[3, :3] = torch.tensor([1.0, 1.1, 50.0], dtype=torch.float64)
        out = dtw_keep_mask(r, mask, kappa=kappa)
        assert out.dtype == torch.bool and out.shape == (b, k)
        for i in range(b):
            assert out[i].tolist() == numpy_keep(r[i].numpy(), mask[i].numpy(), kappa).tolist(), i
        assert out[2].tolist() == [True, True] + [False] * 6
        assert out[3, :3].tolist() == [True, True, False]
        assert not (out & ~mask).any()  # a subset of the valid candidates

    def test_invalid_never_kept(self):
        r = torch.tensor([1.0, 1.1, 0.9, 1.0, 0.0, -3.0])
        mask = torch.tensor([True, True, True, True, False, False])
        assert dtw_keep_mask(r, mask).tolist() == [True, True, True, True, False, False]
        assert dtw_keep_mask(r, torch.zeros(6, dtype=torch.bool)).tolist() == [False] * 6

    def test_fewer_than_three_valid_keeps_all_valid(self):
        r = torch.tensor([0.1, 50.0, 0.2])
        assert dtw_keep_mask(r, torch.tensor([True, True, False])).tolist() == [True, True, False]
        assert dtw_keep_mask(r, torch.tensor([False, True, False])).tolist() == [False, True, False]
        # with all three valid, 50 is an outlier (median 0.2, MAD 0.1)
        assert dtw_keep_mask(r, torch.ones(3, dtype=torch.bool)).tolist() == [True, False, True]

    def test_equal_scores_keep_everything(self):
        assert dtw_keep_mask(torch.full((5,), 2.0), torch.ones(5, dtype=torch.bool)).all()

    def test_negative_kappa_raises(self):
        with pytest.raises(ValueError):
            dtw_keep_mask(torch.ones(4), torch.ones(4, dtype=torch.bool), kappa=-1.0)

    def test_dtype_and_device(self, dtype, device):
        r = torch.tensor([1.0, 1.1, 0.9, 1.0, 5.0], dtype=dtype, device=device)
        out = dtw_keep_mask(r, torch.ones(5, dtype=torch.bool, device=device))
        assert out.dtype == torch.bool and out.device == device
        assert out.tolist() == [True, True, True, True, False]


@pytest.mark.parametrize("valid", [0.2, 0.5, 0.9])
def test_consistency_filter_equals_its_three_steps(valid):
    # the module path: only the pairs of valid chunks are computed, and rows with fewer than
    # 3 valid candidates skip the outlier rule; the result is the three public steps bit for bit
    from rts_torchrl.functional.dtw import consistency_filter

    gen = torch.Generator().manual_seed(3)
    for _ in range(20):
        chunks = torch.randn(3, 8, 6, 2, generator=gen)
        mask = torch.rand(3, 8, generator=gen) < valid
        r, keep = consistency_filter(chunks, mask, 2.0)
        full = pairwise_dtw(chunks, mask)
        expected = inconsistency_scores(full, mask)
        assert torch.equal(r, expected)
        assert torch.equal(keep, dtw_keep_mask(expected, mask, 2.0))
