"""EliteAggregator and ActionLayout: per-component aggregation checked by hand (App. C)."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.functional import so3_weighted_mean
from rts_torchrl.modules import ActionLayout, EliteAggregator

F64 = torch.float64


def numpy_weights(sims, mask, tau):
    out = np.zeros_like(sims)
    if mask.any():
        e = np.exp((sims[mask] - sims[mask].max()) / tau)
        out[mask] = e / e.sum()
    return out


def rodrigues(w):
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def log_map(r):
    theta = math.acos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if theta < 1e-12:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return theta / (2 * math.sin(theta)) * v


def naive_vote(commands, weights, sims, contested=0.7):
    active = [i for i, w in enumerate(weights) if w > 0]
    total = sum(weights[i] for i in active)
    share = {}
    for i in active:
        share[commands[i]] = share.get(commands[i], 0.0) + weights[i] / total
    winner = max(share, key=share.get)
    if share[winner] >= contested:
        return winner
    return commands[max(active, key=lambda i: sims[i])]


def run(agg, actions, sims, mask):
    td = TensorDict(
        {("rts", "cand_actions"): actions, ("rts", "sims"): sims, ("rts", "cand_mask"): mask},
        batch_size=[actions.shape[0]],
    )
    return agg(td)


def test_euclidean_weighted_mean_by_hand():
    actions = torch.tensor([[[[0.0, 2.0]], [[1.0, 4.0]], [[9.0, 9.0]]]], dtype=F64)  # [1,3,1,2]
    sims = torch.tensor([[0.9, 0.8, 0.99]], dtype=F64)
    mask = torch.tensor([[True, True, False]])
    td = run(EliteAggregator(ActionLayout(2), tau=0.1), actions, sims, mask)
    # w = (1, e^-1) / (1 + e^-1); the masked candidate gets nothing despite its similarity
    w0 = 1 / (1 + math.exp(-1))
    w1 = 1 - w0
    torch.testing.assert_close(td["rts", "weights"], torch.tensor([[w0, w1, 0.0]], dtype=F64))
    expected = torch.tensor([[[w1 * 1.0, w0 * 2.0 + w1 * 4.0]]], dtype=F64)
    torch.testing.assert_close(td["rts", "prior"], expected)
    assert td["rts", "has_prior"].tolist() == [True]


def test_euclidean_matches_numpy_batched():
    gen = torch.Generator().manual_seed(0)
    actions = torch.randn(4, 6, 5, 3, generator=gen, dtype=F64)
    sims = torch.rand(4, 6, generator=gen, dtype=F64)
    mask = torch.rand(4, 6, generator=gen) > 0.3
    mask[:, 0] = True
    td = run(EliteAggregator(ActionLayout(3), tau=0.05), actions, sims, mask)
    for b in range(4):
        w = numpy_weights(sims[b].numpy(), mask[b].numpy(), 0.05)
        np.testing.assert_allclose(td["rts", "weights"][b].numpy(), w, rtol=1e-12)
        np.testing.assert_allclose(
            td["rts", "prior"][b].numpy(), np.einsum("k,kha->ha", w, actions[b].numpy()), rtol=1e-10
        )


def spread_rotations(k, h, seed):
    gen = torch.Generator().manual_seed(seed)
    axes = torch.nn.functional.normalize(torch.randn(k, h, 3, generator=gen, dtype=F64), dim=-1)
    angles = 0.3 + 0.9 * torch.rand(k, h, 1, generator=gen, dtype=F64)
    return axes * angles  # [K, H, 3], every angle in [0.3, 1.2] rad


def test_rotation_block_is_karcher_mean_per_step():
    k, h = 5, 3
    rot = spread_rotations(k, h, seed=1)
    euc = torch.randn(k, h, 2, dtype=F64)
    actions = torch.cat([euc[..., :1], rot, euc[..., 1:]], -1).unsqueeze(0)  # [1, K, H, 5]
    sims = torch.tensor([[0.95, 0.9, 0.97, 0.92, 0.5]], dtype=F64)
    mask = torch.tensor([[True, True, True, True, False]])
    agg = EliteAggregator(ActionLayout(5, rotations=[1]), tau=0.05)
    td = run(agg, actions, sims, mask)
    w = td["rts", "weights"][0]
    prior = td["rts", "prior"][0]
    for step in range(h):
        mean = so3_weighted_mean(rot[:, step], w)
        torch.testing.assert_close(prior[step, 1:4], mean)
        # independent check: the weighted Karcher mean M satisfies sum_i w_i Log(M^T R_i) = 0
        m = rodrigues(prior[step, 1:4].numpy())
        grad = sum(float(w[i]) * log_map(m.T @ rodrigues(rot[i, step].numpy())) for i in range(4))
        assert np.linalg.norm(grad) < 1e-5
        # and, for spread rotations, it is not the naive linear mean of the axis-angle vectors
        linear = (w[:, None] * rot[:, step]).sum(0)
        assert (prior[step, 1:4] - linear).norm() > 1e-3
    # the euclidean dims around the block are the weighted mean
    torch.testing.assert_close(prior[:, [0, 4]], torch.einsum("k,kha->ha", w, euc))


def test_coaxial_rotations_average_angles():
    angles = torch.tensor([0.2, 0.6], dtype=F64)
    rot = torch.zeros(1, 2, 1, 3, dtype=F64)
    rot[0, :, 0, 2] = angles
    td = run(EliteAggregator(ActionLayout(3, rotations=[0]), tau=1.0), rot,
             torch.zeros(1, 2, dtype=F64), torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(td["rts", "prior"][0, 0], torch.tensor([0.0, 0.0, 0.4], dtype=F64))


def test_discrete_gripper_vote_and_contested_fallback():
    # K = 5 candidates, H = 2 steps; candidate 4 is masked out though the most similar
    grip = torch.tensor(
        [
            [1.0, 0.0],
            [1.0, 0.0],
            [1.0, 2.0],
            [0.0, 1.0],  # the most similar kept candidate
            [5.0, 5.0],  # masked out, though the most similar of all
        ],
        dtype=F64,
    )
    actions = torch.stack([torch.zeros_like(grip), grip], -1).unsqueeze(0)  # [1, 5, 2, 2]
    sims = torch.tensor([[0.9, 0.9, 0.9, 0.95, 0.99]], dtype=F64)
    mask = torch.tensor([[True, True, True, True, False]])
    agg = EliteAggregator(ActionLayout(2, grippers=[1], gripper_mode="discrete"), tau=1.0)
    td = run(agg, actions, sims, mask)
    w = td["rts", "weights"][0].tolist()
    # w = (e^-0.05, e^-0.05, e^-0.05, 1) / Z, Z = 3 e^-0.05 + 1
    # step 0: share of "1" = 3 e^-0.05 / Z = 0.7405 >= 0.7 -> the vote wins over the nearest
    # neighbour's 0; step 1: shares "0" 0.494, "2" 0.247, "1" 0.260 -> contested, the nearest
    # kept neighbour (candidate 3) decides: 1, not the plurality 0
    z = 3 * math.exp(-0.05) + 1
    assert 3 * math.exp(-0.05) / z == pytest.approx(0.7405, abs=1e-4)
    assert 2 * math.exp(-0.05) / z == pytest.approx(0.4937, abs=1e-4)
    prior = td["rts", "prior"][0, :, 1].tolist()
    assert prior == [1.0, 1.0]
    for step in range(2):
        assert prior[step] == naive_vote(grip[:, step].tolist(), w, sims[0].tolist())


def test_discrete_gripper_contested_uses_nearest():
    grip = torch.tensor([[1.0], [1.0], [0.0]], dtype=F64)  # [K, H=1]
    actions = torch.stack([torch.zeros_like(grip), grip], -1).unsqueeze(0)
    sims = torch.tensor([[0.9, 0.9, 0.95]], dtype=F64)
    agg = EliteAggregator(ActionLayout(2, grippers=[1], gripper_mode="discrete"), tau=1.0)
    td = run(agg, actions, sims, torch.ones(1, 3, dtype=torch.bool))
    # share of "1" = 2 e^-0.05 / (2 e^-0.05 + 1) = 0.655 < 0.7: the nearest (0.95) says 0
    assert td["rts", "prior"][0, 0, 1].item() == 0.0
    agg = EliteAggregator(ActionLayout(2, grippers=[1], gripper_mode="discrete"), tau=1.0,
                          contested=0.6)
    assert run(agg, actions, sims, torch.ones(1, 3, dtype=torch.bool))["rts", "prior"][0, 0, 1] == 1


def test_discrete_gripper_matches_naive_vote_random():
    gen = torch.Generator().manual_seed(3)
    b, k, h = 3, 6, 4
    grip = torch.randint(0, 3, (b, k, h), generator=gen).to(F64)
    actions = torch.stack([torch.randn(b, k, h, generator=gen, dtype=F64), grip], -1)
    sims = torch.rand(b, k, generator=gen, dtype=F64)
    mask = torch.rand(b, k, generator=gen) > 0.3
    mask[:, 0] = True
    agg = EliteAggregator(ActionLayout(2, grippers=[1], gripper_mode="discrete"), tau=0.2)
    td = run(agg, actions, sims, mask)
    for i in range(b):
        w = numpy_weights(sims[i].numpy(), mask[i].numpy(), 0.2).tolist()
        for step in range(h):
            expected = naive_vote(grip[i, :, step].tolist(), w, sims[i].tolist())
            assert td["rts", "prior"][i, step, 1].item() == expected


def test_continuous_gripper_mean_and_clip():
    grip = torch.tensor([[0.2, -0.9, 0.1], [0.9, -0.8, 0.3], [0.8, -0.9, 0.2]], dtype=F64)  # [K,H]
    actions = torch.stack([torch.zeros_like(grip), grip], -1).unsqueeze(0)  # [1, 3, 3, 2]
    sims = torch.tensor([[0.9, 0.9, 0.9]], dtype=F64)
    layout = ActionLayout(2, grippers=[1], gripper_low=-0.5, gripper_high=0.5)
    td = run(EliteAggregator(layout, tau=1.0), actions, sims, torch.ones(1, 3, dtype=torch.bool))
    # equal weights: means 0.6333, -0.8667, 0.2 -> clipped to 0.5, -0.5, 0.2
    torch.testing.assert_close(td["rts", "prior"][0, :, 1], torch.tensor([0.5, -0.5, 0.2], dtype=F64))
    td = run(EliteAggregator(ActionLayout(2, grippers=[1]), tau=1.0), actions, sims,
             torch.ones(1, 3, dtype=torch.bool))
    torch.testing.assert_close(td["rts", "prior"][0, :, 1], grip.mean(0))


def test_no_candidate_gives_no_prior():
    gen = torch.Generator().manual_seed(4)
    actions = torch.randn(2, 3, 2, 7, generator=gen, dtype=F64)
    sims = torch.rand(2, 3, generator=gen, dtype=F64)
    mask = torch.tensor([[False, False, False], [True, False, True]])
    layout = ActionLayout(7, rotations=[3], grippers=[6], gripper_mode="discrete")
    td = run(EliteAggregator(layout), actions, sims, mask)
    assert td["rts", "has_prior"].tolist() == [False, True]
    assert torch.equal(td["rts", "prior"][0], torch.zeros(2, 7, dtype=F64))
    assert torch.equal(td["rts", "weights"][0], torch.zeros(3, dtype=F64))
    assert torch.isfinite(td["rts", "prior"]).all()


def test_layout_euclidean_indices():
    assert ActionLayout(14, grippers=[6, 13]).euclidean == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
    assert ActionLayout(14, rotations=[3, 10], grippers=[6, 13]).euclidean == [0, 1, 2, 7, 8, 9]
    assert ActionLayout(3, rotations=[0]).euclidean == []


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"action_dim": 4, "rotations": [2]}, "outside"),
        ({"action_dim": 4, "grippers": [4]}, "outside"),
        ({"action_dim": 4, "grippers": [-1]}, "outside"),
        ({"action_dim": 7, "rotations": [0], "grippers": [2]}, "overlap"),
        ({"action_dim": 7, "rotations": [0, 2]}, "overlap"),
        ({"action_dim": 7, "grippers": [1, 1]}, "overlap"),
        ({"action_dim": 4, "gripper_mode": "binary"}, "gripper_mode"),
    ],
)
def test_layout_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ActionLayout(**kwargs)


def test_action_size_mismatch_and_tau():
    agg = EliteAggregator(ActionLayout(3))
    with pytest.raises(ValueError, match="action size"):
        agg.aggregate(torch.zeros(1, 2, 1, 4), torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="tau"):
        EliteAggregator(ActionLayout(3), tau=0.0)
