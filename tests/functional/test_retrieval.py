"""cosine_topk against a naive loop: normalise, dot, sort (Sec. 3.2)."""

import math

import pytest
import torch

from rts_torchrl.functional import cosine_topk


def naive_topk(query, keys, k, threshold=-math.inf, valid=None):
    """Per query: cosine similarity to every valid key, sorted, cut at k, padded, gated."""
    sims_out, idx_out, mask_out = [], [], []
    for q in query.tolist():
        qn = math.sqrt(sum(x * x for x in q))
        scored = []
        for i, key in enumerate(keys.tolist()):
            if valid is not None and not bool(valid[i]):
                continue
            kn = math.sqrt(sum(x * x for x in key))
            scored.append((sum(a * b for a, b in zip(q, key)) / (qn * kn), i))
        scored.sort(key=lambda t: -t[0])
        scored = scored[:k] + [(-math.inf, 0)] * max(0, k - len(scored))
        sims_out.append([s for s, _ in scored])
        idx_out.append([i for _, i in scored])
        mask_out.append([math.isfinite(s) and s >= threshold for s, _ in scored])
    return sims_out, idx_out, mask_out


def random_inputs(batch=4, n=20, d=16, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    query = torch.randn(batch, d, generator=gen, dtype=dtype)
    keys = torch.randn(n, d, generator=gen, dtype=dtype) * torch.rand(
        n, 1, generator=gen, dtype=dtype
    )
    return query, keys


def assert_matches_naive(out, ref):
    sims, idx, mask = out
    torch.testing.assert_close(sims, torch.tensor(ref[0], dtype=sims.dtype), rtol=1e-12, atol=1e-12)
    assert idx.tolist() == ref[1]
    assert mask.tolist() == ref[2]


def test_docstring_example_values():
    keys = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    sims, idx, mask = cosine_topk(torch.tensor([[1.0, 0.0]]), keys, k=4, threshold=0.5)
    torch.testing.assert_close(sims[0, :3], torch.tensor([1.0, 1.0 / math.sqrt(2.0), 0.0]))
    assert sims[0, 3].item() == -math.inf
    assert idx.tolist() == [[0, 2, 1, 0]]
    assert mask.tolist() == [[True, True, False, False]]


def test_matches_naive_loop():
    query, keys = random_inputs()
    assert_matches_naive(cosine_topk(query, keys, k=5), naive_topk(query, keys, 5))


def test_invariant_to_key_and_query_scale():
    query, keys = random_inputs(seed=1)
    scale = torch.linspace(0.1, 30.0, keys.shape[0], dtype=keys.dtype).unsqueeze(-1)
    a = cosine_topk(query, keys, k=6)
    b = cosine_topk(query * 7.5, keys * scale, k=6)
    torch.testing.assert_close(a[0], b[0], rtol=1e-12, atol=1e-12)
    assert torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])


def test_pads_when_memory_is_smaller_than_k():
    query, keys = random_inputs(batch=3, n=3, seed=2)
    sims, idx, mask = cosine_topk(query, keys, k=7)
    assert sims.shape == idx.shape == mask.shape == (3, 7)
    assert_matches_naive((sims, idx, mask), naive_topk(query, keys, 7))
    assert mask[:, :3].all() and not mask[:, 3:].any()
    assert torch.isneginf(sims[:, 3:]).all()
    assert (idx[:, 3:] == 0).all()


def test_empty_memory():
    query, keys = random_inputs(batch=2, n=0)
    sims, idx, mask = cosine_topk(query, keys, k=3)
    assert sims.shape == (2, 3) and torch.isneginf(sims).all()
    assert (idx == 0).all() and not mask.any()


@pytest.mark.parametrize("threshold", [0.5, 0.7, 0.9])
def test_threshold_only_gates_the_mask(threshold):
    query, keys = random_inputs(batch=6, n=40, d=4, seed=3)
    gated = cosine_topk(query, keys, k=8, threshold=threshold)
    assert_matches_naive(gated, naive_topk(query, keys, 8, threshold=threshold))
    ungated = cosine_topk(query, keys, k=8)
    # the gate removes candidates with s < gamma_sim, it does not change the ranking
    torch.testing.assert_close(gated[0], ungated[0])
    assert torch.equal(gated[1], ungated[1])
    assert torch.equal(gated[2], ungated[2] & (ungated[0] >= threshold))
    assert 0 < int(gated[2].sum()) < gated[2].numel()  # the gate really cut something here


def test_valid_mask():
    query, keys = random_inputs(batch=4, n=12, seed=4)
    valid = torch.zeros(12, dtype=torch.bool)
    valid[[1, 4, 5, 9, 11]] = True
    sims, idx, mask = cosine_topk(query, keys, k=4, valid=valid)
    assert_matches_naive((sims, idx, mask), naive_topk(query, keys, 4, valid=valid))
    assert valid[idx[mask]].all()


def test_valid_mask_with_fewer_valid_than_k_pads():
    query, keys = random_inputs(batch=3, n=10, seed=5)
    valid = torch.zeros(10, dtype=torch.bool)
    valid[[2, 7]] = True
    sims, idx, mask = cosine_topk(query, keys, k=5, valid=valid, threshold=-1.0)
    assert_matches_naive((sims, idx, mask), naive_topk(query, keys, 5, valid=valid, threshold=-1.0))
    assert mask[:, :2].all() and not mask[:, 2:].any()
    assert torch.isneginf(sims[:, 2:]).all() and (idx[:, 2:] == 0).all()
    assert {tuple(sorted(r)) for r in idx[:, :2].tolist()} == {(2, 7)}


def test_valid_mask_accepts_non_bool():
    query, keys = random_inputs(batch=2, n=6, seed=6)
    valid = torch.tensor([1, 0, 1, 1, 0, 1])
    a = cosine_topk(query, keys, k=3, valid=valid)
    b = cosine_topk(query, keys, k=3, valid=valid.bool())
    assert torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])


def test_normalized_path_equals_default_on_unit_keys():
    query, keys = random_inputs(batch=5, n=30, seed=7)
    query = torch.nn.functional.normalize(query, dim=-1)
    keys = torch.nn.functional.normalize(keys, dim=-1)
    fast = cosine_topk(query, keys, k=6, threshold=0.1, normalized=True)
    default = cosine_topk(query, keys, k=6, threshold=0.1)
    torch.testing.assert_close(fast[0], default[0], rtol=1e-12, atol=1e-12)
    assert torch.equal(fast[1], default[1]) and torch.equal(fast[2], default[2])


def test_dtype_and_device(dtype, device):
    query, keys = random_inputs(batch=3, n=9, seed=8, dtype=dtype)
    query, keys = query.to(device), keys.to(device)
    sims, idx, mask = cosine_topk(query, keys, k=12, threshold=0.0)
    assert sims.dtype == dtype
    assert idx.dtype == torch.int64 and mask.dtype == torch.bool
    assert sims.device == idx.device == mask.device == query.device
    ref = naive_topk(query.cpu().double(), keys.cpu().double(), 12, threshold=0.0)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(
        sims.cpu().double(), torch.tensor(ref[0], dtype=torch.float64), rtol=tol, atol=tol
    )
    assert idx.tolist() == ref[1] and mask.tolist() == ref[2]


def test_float64_query_is_not_downcast_by_float32_keys():
    query, keys = random_inputs(batch=2, n=5, seed=9)
    sims, _, _ = cosine_topk(query, keys.float(), k=2)
    assert sims.dtype == torch.float64


@pytest.mark.parametrize(
    ("q_shape", "k_shape", "k"),
    [((3,), (4, 3), 2), ((2, 3), (4, 5), 2), ((2, 3), (4, 3), 0)],
)
def test_bad_arguments_raise(q_shape, k_shape, k):
    with pytest.raises(ValueError):
        cosine_topk(torch.randn(q_shape), torch.randn(k_shape), k=k)


def test_projection_matrix_is_fixed_orthonormal_and_checked():
    from rts_torchrl.functional import projection_matrix

    p = projection_matrix(1152, 256, seed=3)
    assert p.shape == (256, 1152) and p.dtype == torch.float32
    torch.testing.assert_close(p @ p.T, torch.eye(256) * 1152 / 256, atol=1e-4, rtol=0)
    assert torch.equal(p, projection_matrix(1152, 256, seed=3))  # the same on every call
    assert not torch.equal(p, projection_matrix(1152, 256, seed=4))
    for bad in (0, 1153):
        with pytest.raises(ValueError, match=r"out_dim must be in \[1, in_dim=1152\]"):
            projection_matrix(1152, bad)


def test_projected_cosines_follow_johnson_lindenstrauss():
    """cos(Pa, Pb) - cos(a, b) has standard deviation ~ (1 - s^2) / sqrt(d) for a random
    orthonormal projection; near-duplicates (s ~ 0.95, the gate's range) move by ~0.01."""
    from rts_torchrl.functional import project_keys, projection_matrix

    gen = torch.Generator().manual_seed(0)
    d_full, d = 1152, 256
    a = torch.nn.functional.normalize(torch.randn(400, d_full, generator=gen), dim=-1)
    noise = torch.nn.functional.normalize(torch.randn(400, d_full, generator=gen), dim=-1)
    b = torch.nn.functional.normalize(a + 0.33 * noise, dim=-1)  # cosine ~0.95
    s = (a * b).sum(-1)
    p = projection_matrix(d_full, d)
    pa, pb = project_keys(a, p), project_keys(b, p)
    torch.testing.assert_close(pa.norm(dim=-1), torch.ones(400))
    err = (pa * pb).sum(-1) - s
    expected = ((1 - s**2) / math.sqrt(d)).mean()
    assert err.abs().mean() < 1.5 * expected  # |N(0, sigma)| has mean 0.8 sigma
    assert err.abs().max() < 6 * expected
    with pytest.raises(ValueError, match="keys have size 10 but the projection takes 1152"):
        project_keys(torch.zeros(2, 10), p)
