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


def test_candidate_spread_and_agreement_against_the_equation():
    from rts_torchrl.functional.evidence import agreement_strength, candidate_spread

    gen = torch.Generator().manual_seed(1)
    actions = torch.randn(5, 6, 4, 3, generator=gen)
    mask = torch.rand(5, 6, generator=gen) < 0.7
    mask[0] = False
    mask[1] = torch.tensor([True, False, False, False, False, False])
    got = candidate_spread(actions, mask)
    for b in range(5):
        kept = actions[b][mask[b]]
        if kept.shape[0] < 2:
            assert got[b] == 0  # fewer than two candidates: no spread
            continue
        mean = kept.mean(0)
        expected = ((kept - mean).pow(2).mean((1, 2)).mean()).sqrt()
        assert torch.allclose(got[b], expected, atol=1e-6)
    lam = agreement_strength(torch.tensor([0.0, 0.15, 0.2, 0.25, 1.0]), low=0.15, high=0.25)
    assert torch.allclose(lam, torch.tensor([1.0, 1.0, 0.5, 0.0, 0.0]))
    with pytest.raises(ValueError, match="low < high"):
        agreement_strength(lam, low=0.3, high=0.2)
    with pytest.raises(ValueError, match="do not match"):
        candidate_spread(actions, mask[:, :3])
