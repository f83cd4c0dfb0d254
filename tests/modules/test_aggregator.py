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


# ------------------------------------------------------------- compiled aggregation
class TestAggregationKernel:
    """Float32 CPU input runs csrc/aggregate.cpp: the softmax, the euclidean sum, the Karcher
    mean of every rotation block and the gripper rule in one call (float rounding differs
    from the torch path's: sums in candidate order, the C library's exp)."""

    @staticmethod
    def torch_path(monkeypatch):
        from rts_torchrl.functional import _dtw_kernel

        monkeypatch.setattr(_dtw_kernel, "fused_elite_aggregate", lambda *args: None)

    @staticmethod
    def problems(seed, count):
        gen = torch.Generator().manual_seed(seed)
        for i in range(count):
            b, k, h = (int(torch.randint(1, hi, (1,), generator=gen)) for hi in (4, 13, 7))
            mode = ("continuous", "discrete")[i % 2]
            layout = ActionLayout(14, rotations=[3, 10], grippers=[6, 13], gripper_mode=mode,
                                  gripper_low=0.0 if i % 3 else None,
                                  gripper_high=1.0 if i % 4 else None)
            if i % 5 == 0:
                layout = ActionLayout(5, gripper_mode=mode)  # all euclidean
            actions = torch.randn(b, k, h, layout.action_dim, generator=gen)
            if mode == "discrete" and layout.grippers:
                commands = torch.randint(0, 3, (b, k, h, 2), generator=gen).float()
                actions[..., layout.grippers] = commands
            sims = 0.8 + 0.2 * torch.rand(b, k, generator=gen)
            mask = torch.rand(b, k, generator=gen) > 0.3
            mask[0, :] = mask[0, :] if i % 7 else False  # some rows keep nothing
            tau = 0.01 + 0.1 * float(torch.rand(1, generator=gen))
            if i % 6 == 1:  # kept candidates whose weight underflows to 0 take no part
                sims, tau = torch.rand(b, k, generator=gen), 1e-3
            yield EliteAggregator(layout, tau=tau), actions, sims, mask

    def test_float32_cpu_uses_the_kernel(self):
        from rts_torchrl.functional._dtw_kernel import fused_elite_aggregate, kernel_available

        agg, actions, sims, mask = next(self.problems(0, 1))
        args = (agg.tau, agg.layout.euclidean, agg.layout.rotations, agg.layout.grippers,
                agg.layout.gripper_mode, agg.contested, None, None)
        assert (fused_elite_aggregate(actions, sims, mask, *args) is not None) == kernel_available()
        assert fused_elite_aggregate(actions.double(), sims.double(), mask, *args) is None
        assert fused_elite_aggregate(actions.requires_grad_(), sims, mask, *args) is None

    def test_agrees_with_the_torch_path(self, monkeypatch):
        from rts_torchrl.functional._dtw_kernel import fused_elite_aggregate
        from rts_torchrl.functional.so3 import so3_exp

        underflow = 0
        for agg, actions, sims, mask in self.problems(1, 200):
            layout = agg.layout
            fused = fused_elite_aggregate(
                actions, sims, mask, agg.tau, layout.euclidean, layout.rotations,
                layout.grippers, layout.gripper_mode, agg.contested, layout.gripper_low,
                layout.gripper_high)
            assert fused is not None, "the compiled kernel did not run (see kernel_info())"
            prior, w = agg.aggregate(actions, sims, mask)
            torch.testing.assert_close(fused, (prior, w), rtol=0, atol=0)
            underflow += int(((w == 0) & mask).any())
            with monkeypatch.context() as m:
                self.torch_path(m)
                ref_prior, ref_w = agg.aggregate(actions, sims, mask)
            assert prior.dtype == w.dtype == torch.float32
            torch.testing.assert_close(w, ref_w, rtol=0, atol=1e-6)
            eu = layout.euclidean
            torch.testing.assert_close(prior[..., eu], ref_prior[..., eu], rtol=0, atol=1e-5)
            for s in layout.rotations:
                torch.testing.assert_close(so3_exp(prior[..., s:s + 3].double()),
                                           so3_exp(ref_prior[..., s:s + 3].double()),
                                           rtol=0, atol=1e-5)
            grippers = prior[..., layout.grippers]
            if layout.gripper_mode == "discrete":  # a vote picks one candidate's command
                assert torch.equal(grippers, ref_prior[..., layout.grippers])
            else:
                torch.testing.assert_close(grippers, ref_prior[..., layout.grippers],
                                           rtol=0, atol=1e-5)
            empty = ~mask.any(-1)
            assert torch.equal(prior[empty], torch.zeros_like(prior[empty]))
            assert torch.equal(w[empty], torch.zeros_like(w[empty]))
        assert underflow > 10  # the vote's "active" (w > 0) differs from the mask there

    def test_the_paper_equations_by_hand(self):
        # two kept candidates and a dropped one: w = softmax((s - max s) / tau) over the kept
        layout = ActionLayout(4, rotations=[1], gripper_mode="continuous")
        agg = EliteAggregator(layout, tau=0.1)
        actions = torch.zeros(1, 3, 1, 4)
        actions[0, :, 0, 0] = torch.tensor([1.0, 3.0, 100.0])
        actions[0, :, 0, 1:4] = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.6], [1.0, 1.0, 1.0]])
        sims = torch.tensor([[0.9, 0.8, 0.99]])
        mask = torch.tensor([[True, True, False]])
        prior, w = agg.aggregate(actions, sims, mask)
        e = math.exp(-0.1 / 0.1)
        want_w = [1 / (1 + e), e / (1 + e), 0.0]
        torch.testing.assert_close(w[0], torch.tensor(want_w), rtol=0, atol=1e-6)
        # euclidean: sum w_i a_i; coaxial rotations about z: the weighted mean angle
        torch.testing.assert_close(prior[0, 0, 0], torch.tensor(want_w[0] + 3 * want_w[1]),
                                   rtol=0, atol=1e-6)
        torch.testing.assert_close(prior[0, 0, 1:4],
                                   torch.tensor([0.0, 0.0, 0.2 * want_w[0] + 0.6 * want_w[1]]),
                                   rtol=0, atol=1e-6)

    def test_discrete_vote_and_contested_fallback(self):
        layout = ActionLayout(1, grippers=[0], gripper_mode="discrete")
        agg = EliteAggregator(layout, tau=1.0, contested=0.7)
        actions = torch.tensor([0.0, 1.0, 1.0, 2.0]).reshape(1, 4, 1, 1)
        mask = torch.tensor([[True, True, True, False]])
        # nearly equal weights: command 1 holds ~2/3 < 0.7 -> the most similar kept candidate
        # (not the dropped one, more similar still)
        sims = torch.tensor([[0.95, 0.9, 0.91, 0.99]])
        assert agg.aggregate(actions, sims, mask)[0].item() == 0.0
        # a confident majority wins the vote
        agg = EliteAggregator(layout, tau=1.0, contested=0.6)
        assert agg.aggregate(actions, sims, mask)[0].item() == 1.0

    def test_declines_what_the_torch_path_must_reject(self):
        from rts_torchrl.functional._dtw_kernel import fused_elite_aggregate

        actions, sims = torch.zeros(1, 2, 1, 3), torch.zeros(1, 2)
        mask = torch.tensor([[True, False]])
        ok = (0.1, [0, 1, 2], [], [], "continuous", 0.7, None, None)
        assert fused_elite_aggregate(actions, sims, mask, *ok) is not None
        assert fused_elite_aggregate(actions, sims, mask.float(), *ok) is None  # not boolean
        for tau in (0.0, float("nan"), float("inf")):
            assert fused_elite_aggregate(actions, sims, mask, tau, *ok[1:]) is None
        assert fused_elite_aggregate(actions, sims, mask, 0.1, [0], [1], [], "continuous", 0.7,
                                     None, None) is None  # rotation block [1, 4) past A = 3
        assert fused_elite_aggregate(actions, sims, mask, 0.1, [0, 1], [], [2], "vote", 0.7,
                                     None, None) is None  # the torch path names the modes
        with pytest.raises(ValueError, match="tau"):
            agg = EliteAggregator(ActionLayout(3))
            agg.tau = 0.0  # edited after the constructor's check: the torch path raises
            agg.aggregate(actions, sims, mask)

    def test_bad_values_raise_the_torch_paths_errors(self):
        agg = EliteAggregator(ActionLayout(2), tau=0.1)
        actions = torch.zeros(1, 2, 1, 2)
        mask = torch.tensor([[True, False]])
        bad = actions.clone()
        bad[0, 1, 0, 0] = float("nan")  # even a dropped candidate: NaN * 0 is NaN
        with pytest.raises(ValueError, match="cand_actions"):
            agg.aggregate(bad, torch.zeros(1, 2), mask)
        with pytest.raises(ValueError, match="sims"):
            agg.aggregate(actions, torch.tensor([[float("nan"), 0.0]]), mask)
        # a NaN similarity outside the kept set is no candidate at all
        prior, w = agg.aggregate(actions, torch.tensor([[0.5, float("nan")]]), mask)
        assert w.tolist() == [[1.0, 0.0]] and torch.equal(prior, torch.zeros(1, 1, 2))
