"""RetrievalKeyEncoder: 2x2 pooling of each view's patch grid, concatenation, L2 norm."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.modules import RetrievalKeyEncoder


def naive_key(tokens, pool=2):
    """Loops: per view, average the existing cells of each pool x pool window (row-major
    windows, channels innermost), concatenate views in order, divide by the L2 norm."""
    views, h, w, c = tokens.shape
    feats = []
    for v in range(views):
        for i in range(0, h, pool):
            for j in range(0, w, pool):
                cells = [tokens[v, a, b] for a in range(i, min(i + pool, h))
                         for b in range(j, min(j + pool, w))]
                feats.extend(np.mean(cells, axis=0).tolist())
    feats = np.array(feats)
    return feats / np.linalg.norm(feats)


def run(encoder, tokens, batch):
    td = TensorDict({("rts", "tokens"): tokens}, batch_size=batch)
    return encoder(td)["rts", "key"]


def test_two_views_odd_grid_by_hand():
    # one batch element, 2 views, a 3x3 grid with one channel
    grid = torch.arange(9.0).reshape(3, 3)
    tokens = torch.stack([grid, 10.0 * grid]).reshape(1, 2, 3, 3, 1)
    key = run(RetrievalKeyEncoder(), tokens, [1])[0]
    # windows of view 0: {0,1,3,4} -> 2, {2,5} -> 3.5, {6,7} -> 6.5, {8} -> 8 (edges only
    # average the cells that exist); view 1 is 10x that, concatenated after view 0
    pooled = torch.tensor([2.0, 3.5, 6.5, 8.0, 20.0, 35.0, 65.0, 80.0])
    torch.testing.assert_close(key, pooled / pooled.norm())


def test_matches_loops_batched_multichannel():
    gen = torch.Generator().manual_seed(0)
    tokens = torch.randn(4, 2, 5, 3, 3, generator=gen, dtype=torch.float64)
    key = run(RetrievalKeyEncoder(), tokens, [4])
    # [B, V * ceil(5/2) * ceil(3/2) * C] = [4, 2 * 3 * 2 * 3]
    assert key.shape == (4, 36)
    for b in range(4):
        np.testing.assert_allclose(key[b].numpy(), naive_key(tokens[b].numpy()), rtol=1e-12)
    torch.testing.assert_close(key.norm(dim=-1), torch.ones(4, dtype=torch.float64))


def test_concatenation_order_follows_views():
    gen = torch.Generator().manual_seed(1)
    tokens = torch.rand(1, 3, 2, 2, 4, generator=gen)
    key = run(RetrievalKeyEncoder(), tokens, [1])[0]
    # with a 2x2 grid each view pools to one cell: the key is [mean(view0), mean(view1), ...]
    means = tokens[0].mean(dim=(1, 2)).reshape(-1)
    torch.testing.assert_close(key, means / means.norm())
    swapped = run(RetrievalKeyEncoder(), tokens[:, [2, 0, 1]], [1])[0]
    torch.testing.assert_close(swapped.reshape(3, 4), key.reshape(3, 4)[[2, 0, 1]])


def test_pool_one_is_flatten_and_normalise():
    tokens = torch.randn(2, 1, 3, 2, 2, dtype=torch.float64)
    key = run(RetrievalKeyEncoder(pool=1), tokens, [2])
    flat = tokens.reshape(2, -1)
    torch.testing.assert_close(key, flat / flat.norm(dim=-1, keepdim=True))


def test_pool_three():
    tokens = torch.arange(16.0, dtype=torch.float64).reshape(1, 1, 4, 4, 1)
    key = run(RetrievalKeyEncoder(pool=3), tokens, [1])[0]
    np.testing.assert_allclose(key.numpy(), naive_key(tokens[0].numpy(), pool=3), rtol=1e-12)


def test_unit_norm_and_scale_invariance():
    tokens = torch.randn(3, 2, 4, 4, 8)
    key = run(RetrievalKeyEncoder(), tokens, [3])
    torch.testing.assert_close(key.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(run(RetrievalKeyEncoder(), 7.5 * tokens, [3]), key)


def test_unbatched_tokens():
    tokens = torch.randn(2, 3, 3, 2, dtype=torch.float64)
    enc = RetrievalKeyEncoder()
    key = enc.encode(tokens)
    np.testing.assert_allclose(key.numpy(), naive_key(tokens.numpy()), rtol=1e-12)
    assert torch.equal(enc.encode(tokens.unsqueeze(0))[0], key)


def test_set_keys_renames():
    enc = RetrievalKeyEncoder().set_keys(tokens=("obs", "patches"), key="my_key")
    assert enc.in_keys == [("obs", "patches")] and enc.out_keys == ["my_key"]
    tokens = torch.randn(2, 1, 2, 2, 3)
    td = enc(TensorDict({("obs", "patches"): tokens}, batch_size=[2]))
    expected = RetrievalKeyEncoder().encode(tokens)
    assert torch.equal(td["my_key"], expected)
    assert ("rts", "key") not in td.keys(include_nested=True)


def test_set_keys_unknown_name():
    with pytest.raises(ValueError, match="not_a_key"):
        RetrievalKeyEncoder().set_keys(not_a_key="x")


def test_bad_tokens_and_pool():
    with pytest.raises(ValueError, match="tokens"):
        RetrievalKeyEncoder().encode(torch.randn(4, 4, 3))
    with pytest.raises(ValueError, match="pool"):
        RetrievalKeyEncoder(pool=0)


@pytest.mark.parametrize("pool", [1, 2, 3])
@pytest.mark.parametrize("shape", [(1, 1, 1, 3), (2, 3, 3, 1), (3, 5, 4, 2), (1, 7, 2, 8), (2, 6, 6, 4)])
def test_key_dim_is_the_size_of_the_encoders_key(shape, pool):
    tokens = torch.randn(2, *shape)
    key = RetrievalKeyEncoder(pool=pool).encode(tokens)
    assert RetrievalKeyEncoder.key_dim(shape, pool=pool) == key.shape[-1]
    assert RetrievalKeyEncoder.key_dim(tokens.shape, pool=pool) == key.shape[-1]  # batch dims


def test_key_dim_default_pool_by_hand():
    # 2 views of a 5x3 grid, 4 channels: 2 x ceil(5/2) x ceil(3/2) x 4 = 2 x 3 x 2 x 4
    assert RetrievalKeyEncoder.key_dim((2, 5, 3, 4)) == 48
    assert RetrievalKeyEncoder().key_dim((2, 5, 3, 4)) == 48


def test_key_dim_bad_shape():
    with pytest.raises(ValueError, match="views, h, w, channels"):
        RetrievalKeyEncoder.key_dim((4, 4, 3))
    with pytest.raises(ValueError, match="views, h, w, channels"):
        RetrievalKeyEncoder.key_dim((1, 0, 4, 3))
    with pytest.raises(ValueError, match="pool"):
        RetrievalKeyEncoder.key_dim((1, 4, 4, 3), pool=0)


def test_compact_key_is_the_fixed_projection_of_the_pooled_key():
    from rts_torchrl.functional import project_keys, projection_matrix

    tokens = torch.randn(3, 2, 7, 7, 16, generator=torch.Generator().manual_seed(0))
    full = RetrievalKeyEncoder().encode(tokens)  # [3, 512]
    compact = RetrievalKeyEncoder(dim=64, seed=5).encode(tokens)
    torch.testing.assert_close(compact, project_keys(full, projection_matrix(512, 64, seed=5)))
    # any process with the same (D, dim, seed) computes the same keys
    assert torch.equal(compact, RetrievalKeyEncoder(dim=64, seed=5).encode(tokens))
    assert RetrievalKeyEncoder.key_dim(tokens.shape, dim=64) == 64
    # a first decision runs under inference mode: the projection it builds is an ordinary
    # tensor, kept for the decisions after it
    encoder = RetrievalKeyEncoder(dim=64, seed=5)
    with torch.inference_mode():
        inside = encoder.encode(tokens)
    assert not encoder._projection.is_inference()
    assert torch.equal(inside, compact) and torch.equal(encoder.encode(tokens), compact)
    with pytest.raises(ValueError, match=r"dim must be in \[1, 512\] for these tokens"):
        RetrievalKeyEncoder.key_dim(tokens.shape, dim=513)
    with pytest.raises(ValueError, match="dim=600 is larger than the pooled key"):
        RetrievalKeyEncoder(dim=600).encode(tokens)
    with pytest.raises(ValueError, match="dim must be >= 1"):
        RetrievalKeyEncoder(dim=0)
