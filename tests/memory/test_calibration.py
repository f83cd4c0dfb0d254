"""calibrate_similarity against an independent computation of cross-episode top-k similarities."""

import numpy as np
import pytest
import torch

from rts_torchrl.memory import SuccessMemory, calibrate_similarity


def clustered_memory(episodes=4, per_episode=15, key_dim=8, spread=0.15, seed=0):
    """Every episode revisits the same 3 scene clusters (known centres) with small noise."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.randn(3, key_dim, generator=gen)
    memory = SuccessMemory(key_dim, 2, 1)
    for ep in range(episodes):
        which = torch.arange(per_episode) % 3
        keys = centres[which] + spread * torch.randn(per_episode, key_dim, generator=gen)
        memory.extend(keys, torch.zeros(per_episode, 2, 1), episode=ep)
    return memory


def naive_cross_episode_sims(memory, k, rows=None):
    """For each query row: cosine to every row of another episode, sorted, top k (numpy)."""
    keys = memory.keys().numpy().astype(np.float64)
    keys = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    episodes = memory.get(slice(0, len(memory)))["episode"].numpy()
    values = []
    for i in range(len(keys)) if rows is None else rows:
        other = np.flatnonzero(episodes != episodes[i])
        sims = np.sort(keys[other] @ keys[i])[::-1][:k]
        values.extend(sims.tolist())
    return np.array(values)


@pytest.mark.parametrize("k", [1, 5, 10])
def test_matches_numpy_quantiles_all_rows(k):
    memory = clustered_memory()
    cal = calibrate_similarity(memory, k=k, max_queries=1000)
    values = naive_cross_episode_sims(memory, k)
    assert values.size == len(memory) * k
    q25, q50, q75 = np.quantile(values, [0.25, 0.5, 0.75])
    assert cal.num_queries == len(memory) == 60
    assert cal.gamma_sim == pytest.approx(q25, abs=1e-6)
    assert cal.s_ref == cal.gamma_sim
    assert cal.s_scale == pytest.approx((q75 - q25) / 2.0, abs=1e-6)
    assert cal.quantiles["q50"] == pytest.approx(q50, abs=1e-6)
    assert cal.quantiles["q75"] == pytest.approx(q75, abs=1e-6)
    assert cal.quantiles["gate"] == cal.gamma_sim


def test_gate_quantile():
    memory = clustered_memory()
    cal = calibrate_similarity(memory, k=5, gate_quantile=0.1)
    values = naive_cross_episode_sims(memory, 5)
    assert cal.gamma_sim == pytest.approx(np.quantile(values, 0.1), abs=1e-6)
    assert cal.quantiles["q25"] == pytest.approx(np.quantile(values, 0.25), abs=1e-6)


def test_subsampled_queries():
    memory = clustered_memory()
    cal = calibrate_similarity(memory, k=4, max_queries=17, seed=3)
    rows = torch.randperm(len(memory), generator=torch.Generator().manual_seed(3))[:17].tolist()
    values = naive_cross_episode_sims(memory, 4, rows)
    assert cal.num_queries == 17
    assert cal.gamma_sim == pytest.approx(np.quantile(values, 0.25), abs=1e-6)


def test_k_larger_than_other_episodes():
    # 2 episodes of 3 entries: each query has only 3 cross-episode neighbours
    memory = SuccessMemory(2, 1, 1)
    memory.extend(torch.tensor([[1.0, 0.0], [1.0, 0.1], [1.0, 0.3]]), torch.zeros(3, 1, 1),
                  episode=0)
    memory.extend(torch.tensor([[1.0, 0.2], [0.0, 1.0], [1.0, -0.1]]), torch.zeros(3, 1, 1),
                  episode=1)
    cal = calibrate_similarity(memory, k=10)
    values = naive_cross_episode_sims(memory, 10)
    assert values.size == 18  # never a same-episode or padded slot
    assert cal.gamma_sim == pytest.approx(np.quantile(values, 0.25), abs=1e-6)


def test_separated_clusters_give_a_high_gate():
    memory = clustered_memory(spread=0.01)
    cal = calibrate_similarity(memory, k=3)
    # the 3 nearest cross-episode neighbours are always the same-cluster revisits
    assert cal.gamma_sim > 0.99
    assert cal.gamma_sim <= cal.quantiles["q50"] <= cal.quantiles["q75"] <= 1.0 + 1e-6


def test_one_episode_is_an_error():
    memory = SuccessMemory(4, 1, 1)
    memory.extend(torch.randn(5, 4), torch.zeros(5, 1, 1), episode=3)
    with pytest.raises(ValueError, match="two episodes"):
        calibrate_similarity(memory)


def test_empty_memory_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        calibrate_similarity(SuccessMemory(4, 1, 1))


@pytest.mark.parametrize("q", [0.0, 1.0, -0.2])
def test_invalid_gate_quantile(q):
    with pytest.raises(ValueError, match="gate_quantile"):
        calibrate_similarity(clustered_memory(), gate_quantile=q)
