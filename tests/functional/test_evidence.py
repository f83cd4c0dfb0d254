"""Evidence math: distinct source episodes, strength ramp, t0 scaling — against brute force."""

import pytest
import torch

from rts_torchrl.functional.evidence import distinct_count, evidence_strength, evidence_t0


def test_distinct_count_matches_a_python_set_per_row():
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 6, (200, 10), generator=gen)
    mask = torch.rand(200, 10, generator=gen) < 0.6
    expected = torch.tensor([len({int(i) for i, m in zip(r, k) if m}) for r, k in zip(ids, mask)])
    assert torch.equal(distinct_count(ids, mask), expected)  # the tensor path (2,000 ids)
    for rows in (1, 3, 25):  # the Python path of small inputs: the same counts, dtype, shape
        small = distinct_count(ids[:rows], mask[:rows])
        assert small.dtype == torch.int64 and torch.equal(small, expected[:rows])
    one = distinct_count(ids[0], mask[0])  # unbatched [K]
    assert one.shape == () and int(one) == int(expected[0])
    assert torch.equal(distinct_count(ids[:4].reshape(2, 2, 10), mask[:4].reshape(2, 2, 10)),
                       expected[:4].reshape(2, 2))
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


def test_flow_mean_action_is_the_target_of_a_linear_field():
    # v(x, 1) = x - c (the velocity of a flow whose data is the point c): x - v = c for any x
    from rts_torchrl.functional import flow_mean_action

    c = torch.tensor([[1.0, -2.0], [0.5, 3.0]])
    for seed in range(3):
        x = torch.randn(4, 2, 2, generator=torch.Generator().manual_seed(seed))
        torch.testing.assert_close(flow_mean_action(x, x - c), c.expand(4, 2, 2))
    with pytest.raises(ValueError, match="differ"):
        flow_mean_action(torch.zeros(1, 2, 2), torch.zeros(1, 2, 3))


def test_prior_disagreement_is_the_rms_distance():
    from rts_torchrl.functional import prior_disagreement

    prior = torch.zeros(2, 2, 2)
    mean = torch.tensor([[[3.0, 0.0], [0.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])
    # sqrt((9 + 16) / 4) = 2.5 and sqrt(4 / 4) = 1
    torch.testing.assert_close(prior_disagreement(prior, mean), torch.tensor([2.5, 1.0]))
    with pytest.raises(ValueError, match="differ"):
        prior_disagreement(prior, mean[:1])
