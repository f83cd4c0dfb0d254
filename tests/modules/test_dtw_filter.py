"""DTWConsistencyFilter against a brute-force numpy DTW and the median/MAD rule."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.modules import DTWConsistencyFilter

F64 = torch.float64


def brute_dtw(a, b):
    """Dependent DTW: local cost ||a_i - b_j||^2, sqrt of the minimal cumulative cost."""
    n, m = len(a), len(b)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = float(np.sum((a[i - 1] - b[j - 1]) ** 2))
            acc[i, j] = cost + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return np.sqrt(acc[n, m])


def reference(chunks, mask, kappa):
    """(r, keep) for one batch element, numpy medians, unscaled MAD, < 3 valid: keep all."""
    k = len(chunks)
    valid = [i for i in range(k) if mask[i]]
    r = np.zeros(k)
    for i in valid:
        peers = [brute_dtw(chunks[i], chunks[j]) for j in valid if j != i]
        r[i] = np.median(peers) if peers else 0.0
    keep = np.array(mask, dtype=bool)
    if len(valid) >= 3:
        med = np.median(r[valid])
        mad = np.median(np.abs(r[valid] - med))
        keep = keep & (r <= med + kappa * mad)
    return r, keep


def run(filt, chunks, mask):
    td = TensorDict(
        {("rts", "cand_actions"): chunks, ("rts", "cand_mask"): mask},
        batch_size=[chunks.shape[0]],
    )
    return filt(td)


def candidates(batch=3, k=7, h=5, a=2, seed=0):
    """Chunks around one smooth pattern, with one far-off outlier per batch element."""
    gen = torch.Generator().manual_seed(seed)
    base = torch.linspace(0, 1, h, dtype=F64).unsqueeze(-1).expand(h, a)
    chunks = base + 0.1 * torch.randn(batch, k, h, a, generator=gen, dtype=F64)
    for b in range(batch):
        chunks[b, b % k] += 2.0 + b
    return chunks


@pytest.mark.parametrize("kappa", [0.0, 1.0, 2.0, 3.5])
def test_matches_brute_force(kappa):
    chunks = candidates()
    gen = torch.Generator().manual_seed(1)
    mask = torch.rand(3, 7, generator=gen) > 0.2
    mask[:, :3] = True
    td = run(DTWConsistencyFilter(kappa=kappa), chunks, mask.clone())
    for b in range(3):
        r, keep = reference(chunks[b].numpy(), mask[b].numpy(), kappa)
        np.testing.assert_allclose(td["rts", "dtw_r"][b].numpy(), r, rtol=1e-10, atol=1e-12)
        assert td["rts", "cand_mask"][b].tolist() == keep.tolist()


def test_outlier_removed_with_default_kappa():
    chunks = candidates(batch=2, k=6)
    td = run(DTWConsistencyFilter(), chunks, torch.ones(2, 6, dtype=torch.bool))
    keep = td["rts", "cand_mask"]
    assert not keep[0, 0] and not keep[1, 1]
    assert keep.sum().item() == 10
    for b in range(2):
        _, expected = reference(chunks[b].numpy(), [True] * 6, 2.0)
        assert keep[b].tolist() == expected.tolist()


@pytest.mark.parametrize("valid", [[0], [2, 4]])
def test_fewer_than_three_candidates_nothing_removed(valid):
    chunks = candidates(batch=1, k=5)
    chunks[0, valid[-1]] += 50.0  # as far off as it gets
    mask = torch.zeros(1, 5, dtype=torch.bool)
    mask[0, valid] = True
    td = run(DTWConsistencyFilter(kappa=0.0), chunks, mask.clone())
    assert torch.equal(td["rts", "cand_mask"], mask)
    r, _ = reference(chunks[0].numpy(), mask[0].numpy(), 0.0)
    np.testing.assert_allclose(td["rts", "dtw_r"][0].numpy(), r, rtol=1e-10)


def test_empty_rows():
    chunks = candidates(batch=2, k=4)
    mask = torch.tensor([[False] * 4, [True, True, True, False]])
    td = run(DTWConsistencyFilter(), chunks, mask.clone())
    assert not td["rts", "cand_mask"][0].any()
    assert torch.equal(td["rts", "dtw_r"][0], torch.zeros(4, dtype=F64))
    r, keep = reference(chunks[1].numpy(), mask[1].numpy(), 2.0)
    np.testing.assert_allclose(td["rts", "dtw_r"][1].numpy(), r, rtol=1e-10)
    td = run(DTWConsistencyFilter(), chunks, torch.zeros(2, 4, dtype=torch.bool))
    assert not td["rts", "cand_mask"].any()
    assert torch.equal(td["rts", "dtw_r"], torch.zeros(2, 4, dtype=F64))


def test_identical_candidates_all_kept():
    chunks = torch.ones(1, 5, 4, 2, dtype=F64)
    td = run(DTWConsistencyFilter(), chunks, torch.ones(1, 5, dtype=torch.bool))
    assert td["rts", "cand_mask"].all()
    assert torch.equal(td["rts", "dtw_r"], torch.zeros(1, 5, dtype=F64))


def test_action_transform_applied_before_dtw():
    # dimension 1 holds a large raw-scale offset for candidate 3; the transform maps actions to
    # the policy's normalised space, where that dimension is scaled down 1000x
    chunks = candidates(batch=1, k=6, a=2)
    chunks[0, 0] -= 2.0  # undo the built-in outlier
    chunks[0, 3, :, 1] += 5.0
    scale = torch.tensor([1.0, 1e-3], dtype=F64)
    calls = []

    def to_normalised(x):
        calls.append(tuple(x.shape))
        return x * scale

    mask = torch.ones(1, 6, dtype=torch.bool)
    raw = run(DTWConsistencyFilter(), chunks.clone(), mask.clone())
    assert not raw["rts", "cand_mask"][0, 3]  # an outlier in raw units
    td = run(DTWConsistencyFilter(action_transform=to_normalised), chunks.clone(), mask.clone())
    assert calls == [(1, 6, 5, 2)]
    r, keep = reference((chunks * scale)[0].numpy(), [True] * 6, 2.0)
    np.testing.assert_allclose(td["rts", "dtw_r"][0].numpy(), r, rtol=1e-10)
    assert td["rts", "cand_mask"][0].tolist() == keep.tolist()
    assert td["rts", "cand_mask"][0, 3]
    # the stored candidate actions are left in environment units
    assert torch.equal(td["rts", "cand_actions"], chunks)


def test_float32_input():
    chunks = candidates().float()
    mask = torch.ones(3, 7, dtype=torch.bool)
    td = run(DTWConsistencyFilter(), chunks, mask.clone())
    for b in range(3):
        r, keep = reference(chunks[b].double().numpy(), [True] * 7, 2.0)
        np.testing.assert_allclose(td["rts", "dtw_r"][b].numpy(), r, rtol=1e-5)
        assert td["rts", "cand_mask"][b].tolist() == keep.tolist()


def test_set_keys_and_invalid_kappa():
    filt = DTWConsistencyFilter().set_keys(cand_mask="m", dtw_r="r")
    assert filt.in_keys == [("rts", "cand_actions"), "m"]
    assert filt.out_keys == ["m", "r"]
    chunks = candidates(batch=1, k=4)
    td = filt(TensorDict({("rts", "cand_actions"): chunks, "m": torch.ones(1, 4, dtype=torch.bool)},
                         batch_size=[1]))
    assert td["r"].shape == (1, 4)
    with pytest.raises(ValueError, match="kappa"):
        DTWConsistencyFilter(kappa=-0.1)
