"""Evidence math: distinct source episodes, strength ramp, t0 scaling — against brute force."""

import pytest
import torch

from rts_torchrl.functional.evidence import distinct_count, evidence_strength, evidence_t0


def test_distinct_count_matches_a_python_set_per_row():
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 6, (200, 10), generator=gen)
    mask = torch.rand(200, 10, generator=gen) < 0.6
    expected = torch.tensor([len({int(i) for i, m in zip(r, k) if m}) for r, k in zip(ids, mask)])
    assert torch.equal(distinct_count(ids, mask), expected)
    assert distinct_count(torch.zeros(3, 0, dtype=torch.long), torch.zeros(3, 0, dtype=torch.bool)).tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="differ"):
        distinct_count(ids, mask[:, :3])


def test_strength_ramps_from_min_to_full_episodes_and_t0_follows():
    n = torch.arange(0, 10)
    lam = evidence_strength(n, min_episodes=3, full_episodes=6)
    # (n - 3 + 1) / 4 clipped: 0 below 3 episodes, 1/4 at 3, ..., 1 from 6 on
    assert lam.tolist() == [0, 0, 0, 0.25, 0.5, 0.75, 1, 1, 1, 1]
    t0 = evidence_t0(torch.full((10,), 0.3), lam)
    assert torch.allclose(t0, 1 - lam * 0.7)
    assert t0[:3].tolist() == [1.0, 1.0, 1.0]  # no evidence: the base sampler
    with pytest.raises(ValueError, match="min_episodes <= full_episodes"):
        evidence_strength(n, min_episodes=4, full_episodes=3)
