"""so3_exp / so3_log / so3_weighted_mean (App. "Component-Aware Aggregation").

References: rotation matrices about x, y and z written out by hand, torch's matrix
exponential of the skew matrix, the Karcher first-order condition, and scipy's
Rotation (a sanity check only, for a small spread).
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rts_torchrl.functional import so3_exp, so3_log, so3_weighted_mean

F64 = torch.float64


def rot_x(t):
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=F64)


def rot_y(t):
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)


def rot_z(t):
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=F64)


AXES = [(0, rot_x), (1, rot_y), (2, rot_z)]
ANGLES = [0.0, 1e-12, 1e-7, 1e-4, 0.3, -0.7, math.pi / 2, 2.5, math.pi - 1e-4, math.pi - 1e-9]


def skew(w):
    x, y, z = w.tolist()
    return torch.tensor([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=w.dtype)


def random_rotvecs(n, max_angle, seed, dtype=F64):
    gen = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=dtype), dim=-1)
    return axis * torch.rand(n, 1, generator=gen, dtype=dtype) * max_angle


def karcher_residual(mean, rotvecs, weights):
    """sum_i w_i Log(R^T R_i) / sum_i w_i: zero at a critical point of the objective."""
    rel = so3_log(so3_exp(mean).unsqueeze(-3).transpose(-1, -2) @ so3_exp(rotvecs))
    return (weights.unsqueeze(-1) * rel).sum(-2) / weights.sum(-1, keepdim=True)


def assert_same_rotation(w1, w2, atol):
    torch.testing.assert_close(so3_exp(w1), so3_exp(w2), rtol=0, atol=atol)


class TestExpLog:
    @pytest.mark.parametrize("angle", ANGLES + [math.pi, -math.pi / 3])
    @pytest.mark.parametrize(("axis", "hand"), AXES)
    def test_exp_matches_hand_matrices(self, axis, hand, angle):
        w = torch.zeros(3, dtype=F64)
        w[axis] = angle
        torch.testing.assert_close(so3_exp(w), hand(angle), rtol=0, atol=1e-15)

    @pytest.mark.parametrize("angle", ANGLES)
    @pytest.mark.parametrize(("axis", "hand"), AXES)
    def test_log_of_hand_matrices(self, axis, hand, angle):
        expected = torch.zeros(3, dtype=F64)
        expected[axis] = angle
        torch.testing.assert_close(so3_log(hand(angle)), expected, rtol=0, atol=1e-12)

    @pytest.mark.parametrize(("axis", "hand"), AXES)
    def test_log_at_pi(self, axis, hand):
        w = so3_log(hand(math.pi))
        assert w.norm().item() == pytest.approx(math.pi, abs=1e-12)
        assert abs(w[axis].item()) == pytest.approx(math.pi, abs=1e-12)  # +pi or -pi: same rotation
        torch.testing.assert_close(so3_exp(w), hand(math.pi), rtol=0, atol=1e-12)

    def test_exp_matches_matrix_exponential(self):
        w = random_rotvecs(50, 3.0, seed=0) * 2.0  # angles up to 6 rad
        expected = torch.stack([torch.linalg.matrix_exp(skew(v)) for v in w])
        torch.testing.assert_close(so3_exp(w), expected, rtol=0, atol=1e-12)

    def test_compositions_of_hand_rotations(self):
        r = rot_z(0.4) @ rot_y(-1.1) @ rot_x(2.0)
        torch.testing.assert_close(so3_exp(so3_log(r)), r, rtol=0, atol=1e-12)
        w = so3_log(r)
        assert 0 <= w.norm().item() <= math.pi

    @pytest.mark.parametrize(
        ("low", "high"), [(0.0, math.pi - 1e-3), (1e-10, 1e-5), (math.pi - 1e-4, math.pi - 1e-10)]
    )
    def test_round_trip_float64(self, low, high):
        gen = torch.Generator().manual_seed(1)
        axis = torch.nn.functional.normalize(torch.randn(500, 3, generator=gen, dtype=F64), dim=-1)
        angle = low + (high - low) * torch.rand(500, 1, generator=gen, dtype=F64)
        w = axis * angle
        torch.testing.assert_close(so3_log(so3_exp(w)), w, rtol=0, atol=1e-11)

    def test_round_trip_matrices_any_angle(self):
        mats = torch.from_numpy(Rotation.random(300, random_state=2).as_matrix())
        logs = so3_log(mats)
        assert (logs.norm(dim=-1) <= math.pi + 1e-12).all()
        torch.testing.assert_close(so3_exp(logs), mats, rtol=0, atol=1e-12)

    def test_large_rotvec_wraps(self):
        # an angle of 2*pi - 0.5 about z is the rotation by -0.5 about z
        w = torch.tensor([0.0, 0.0, 2 * math.pi - 0.5], dtype=F64)
        torch.testing.assert_close(so3_log(so3_exp(w)), torch.tensor([0, 0, -0.5], dtype=F64))

    def test_orthogonal_with_unit_determinant(self):
        r = so3_exp(random_rotvecs(200, 10.0, seed=3))
        eye = torch.eye(3, dtype=F64).expand_as(r)
        torch.testing.assert_close(r.transpose(-1, -2) @ r, eye, rtol=0, atol=1e-13)
        torch.testing.assert_close(
            torch.linalg.det(r), torch.ones(200, dtype=F64), rtol=0, atol=1e-13
        )

    def test_batch_dims(self):
        w = random_rotvecs(24, 3.0, seed=4).reshape(2, 3, 4, 3)
        r = so3_exp(w)
        assert r.shape == (2, 3, 4, 3, 3)
        torch.testing.assert_close(r.reshape(24, 3, 3), so3_exp(w.reshape(24, 3)))
        assert so3_log(r).shape == (2, 3, 4, 3)
        torch.testing.assert_close(so3_log(r), w, rtol=0, atol=1e-11)

    def test_float32_round_trip(self):
        w = random_rotvecs(300, math.pi - 1e-2, seed=5, dtype=torch.float32)
        r = so3_exp(w)
        assert r.dtype == torch.float32
        torch.testing.assert_close(r.double(), so3_exp(w.double()), rtol=0, atol=1e-6)
        torch.testing.assert_close(so3_log(r), w, rtol=0, atol=1e-4)

    def test_log_rejects_non_3x3(self):
        with pytest.raises(ValueError):
            so3_log(torch.zeros(2, 3, 4))

    def test_dtype_and_device(self, dtype, device):
        w = random_rotvecs(5, 3.0, seed=6).to(device, dtype)
        r = so3_exp(w)
        assert r.dtype == dtype and r.device == device
        out = so3_log(r)
        assert out.dtype == dtype and out.device == device
        torch.testing.assert_close(out.cpu().double(), w.cpu().double(), rtol=0, atol=1e-4)


class TestWeightedMean:
    def test_docstring_value(self):
        z = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.6]], dtype=F64)
        out = so3_weighted_mean(z, torch.tensor([1.0, 1.0], dtype=F64))
        torch.testing.assert_close(out, torch.tensor([0.0, 0.0, 0.4], dtype=F64))

    @pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 2.0, -2.0)])
    def test_common_axis_is_weighted_mean_of_angles(self, axis):
        n = torch.nn.functional.normalize(torch.tensor(axis, dtype=F64), dim=0)
        angles = torch.tensor([0.1, 0.5, -0.3, 1.2, 0.8], dtype=F64)
        weights = torch.tensor([1.0, 2.0, 0.5, 3.0, 0.25], dtype=F64)
        out = so3_weighted_mean(angles[:, None] * n, weights)
        expected = float((weights * angles).sum() / weights.sum())
        torch.testing.assert_close(out, expected * n, rtol=0, atol=1e-9)

    def test_common_axis_near_pi(self):
        # angles straddling +-pi about x: on the circle their mean is pi itself
        angles = torch.tensor([math.pi - 0.2, -(math.pi - 0.2)], dtype=F64)
        out = so3_weighted_mean(
            angles[:, None] * torch.tensor([1.0, 0, 0], dtype=F64), torch.ones(2, dtype=F64)
        )
        assert_same_rotation(out, torch.tensor([math.pi, 0, 0], dtype=F64), atol=1e-9)

    @pytest.mark.parametrize("seed", range(4))
    def test_karcher_first_order_condition(self, seed):
        gen = torch.Generator().manual_seed(seed)
        center = random_rotvecs(6, 2.5, seed=seed + 10)  # 6 batch elements
        spread = 0.4 * torch.randn(6, 9, 3, generator=gen, dtype=F64)
        rotvecs = so3_log(so3_exp(center).unsqueeze(-3) @ so3_exp(spread))  # clustered around each
        weights = torch.rand(6, 9, generator=gen, dtype=F64) + 0.05
        out = so3_weighted_mean(rotvecs, weights)
        assert out.shape == (6, 3)
        residual = karcher_residual(out, rotvecs, weights)
        assert residual.norm(dim=-1).max().item() < 1e-6
        # and it is a minimum: the objective does not drop at nearby rotations
        rel = so3_log(so3_exp(out).unsqueeze(-3).transpose(-1, -2) @ so3_exp(rotvecs))
        best = (weights * rel.pow(2).sum(-1)).sum(-1)
        for probe in 1e-3 * torch.randn(5, 6, 3, generator=gen, dtype=F64):
            moved = so3_exp(out) @ so3_exp(probe)
            rel = so3_log(moved.unsqueeze(-3).transpose(-1, -2) @ so3_exp(rotvecs))
            assert ((weights * rel.pow(2).sum(-1)).sum(-1) >= best - 1e-12).all()

    def test_batched_equals_per_element(self):
        rotvecs = random_rotvecs(40, 0.8, seed=20).reshape(2, 4, 5, 3)
        weights = torch.rand(2, 4, 5, generator=torch.Generator().manual_seed(0), dtype=F64)
        out = so3_weighted_mean(rotvecs, weights)
        assert out.shape == (2, 4, 3)
        for i in range(2):
            for j in range(4):
                # iterations stop on the batch's slowest element: agree to the tolerance
                torch.testing.assert_close(
                    out[i, j], so3_weighted_mean(rotvecs[i, j], weights[i, j]), rtol=0, atol=1e-6
                )

    def test_small_spread_agrees_with_scipy(self):
        center = torch.tensor([0.4, -1.0, 0.7], dtype=F64)
        spread = 0.05 * torch.randn(8, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
        rotvecs = so3_log(so3_exp(center) @ so3_exp(spread))
        weights = torch.rand(8, generator=torch.Generator().manual_seed(4), dtype=F64)
        out = so3_weighted_mean(rotvecs, weights)
        # scipy's mean is the chordal (quaternion) mean: close to the geodesic one here
        ref = Rotation.from_rotvec(rotvecs.numpy()).mean(weights=weights.numpy()).as_rotvec()
        np.testing.assert_allclose(out.numpy(), ref, atol=1e-4)

    def test_all_zero_weights_give_identity(self):
        out = so3_weighted_mean(random_rotvecs(4, 2.0, seed=7), torch.zeros(4, dtype=F64))
        assert torch.equal(out, torch.zeros(3, dtype=F64))

    def test_single_candidate(self):
        w = torch.tensor([[0.3, -2.0, 1.0]], dtype=F64)
        torch.testing.assert_close(so3_weighted_mean(w, torch.tensor([0.2], dtype=F64)), w[0])

    def test_shape_mismatch_raises(self):
        with pytest.raises(ValueError):
            so3_weighted_mean(torch.zeros(4, 3), torch.ones(3))
        with pytest.raises(ValueError):
            so3_weighted_mean(torch.zeros(4, 4), torch.ones(4))

    def test_dtype_and_device(self, dtype, device):
        rotvecs = random_rotvecs(6, 0.5, seed=8)
        weights = torch.rand(6, generator=torch.Generator().manual_seed(1), dtype=F64)
        out = so3_weighted_mean(rotvecs.to(device, dtype), weights.to(device, dtype))
        assert out.dtype == dtype and out.device == device
        torch.testing.assert_close(
            out.cpu().double(), so3_weighted_mean(rotvecs, weights), rtol=0, atol=1e-5
        )


rotvec = st.tuples(*[st.floats(-1.0, 1.0) for _ in range(3)]).filter(
    lambda v: sum(x * x for x in v) > 1e-6
)
angle = st.floats(0.0, 3.0)


def to_rotvec(direction, theta):
    v = torch.tensor(direction, dtype=F64)
    return v / v.norm() * theta


class TestWeightedMeanProperties:
    @settings(max_examples=50, deadline=None)
    @given(rotvec, angle, st.lists(st.floats(0.01, 10.0), min_size=1, max_size=8))
    def test_identical_rotations(self, direction, theta, weights):
        w = to_rotvec(direction, theta)
        out = so3_weighted_mean(w.expand(len(weights), 3), torch.tensor(weights, dtype=F64))
        assert_same_rotation(out, w, atol=1e-9)

    @settings(max_examples=50, deadline=None)
    @given(
        rotvec,
        angle,
        st.lists(
            st.tuples(rotvec, st.floats(0.0, 0.6), st.floats(0.01, 10.0)), min_size=1, max_size=6
        ),
    )
    def test_weight_scaling_invariance(self, direction, theta, cands):
        center = so3_exp(to_rotvec(direction, theta))
        offsets = torch.stack([to_rotvec(d, t) for d, t, _ in cands])
        rotvecs = so3_log(center @ so3_exp(offsets))
        weights = torch.tensor([w for _, _, w in cands], dtype=F64)
        a = so3_weighted_mean(rotvecs, weights)
        b = so3_weighted_mean(rotvecs, 3.7 * weights)
        assert_same_rotation(a, b, atol=1e-6)

    @settings(max_examples=50, deadline=None)
    @given(
        st.lists(
            st.tuples(rotvec, st.floats(0.0, 0.6), st.floats(0.01, 10.0)), min_size=1, max_size=5
        ),
        st.lists(st.tuples(rotvec, angle), min_size=1, max_size=4),
    )
    def test_zero_weight_candidates_ignored(self, kept, ignored):
        center = so3_exp(torch.tensor([0.3, -0.8, 1.1], dtype=F64))
        rotvecs = so3_log(center @ so3_exp(torch.stack([to_rotvec(d, t) for d, t, _ in kept])))
        weights = torch.tensor([w for _, _, w in kept], dtype=F64)
        extra = torch.stack([to_rotvec(d, t) for d, t in ignored])  # anywhere on SO(3)
        ref = so3_weighted_mean(rotvecs, weights)
        # zero-weight rows first and last: neither their place nor their value matters
        both = torch.cat([extra, rotvecs, extra])
        both_w = torch.cat(
            [torch.zeros(len(extra), dtype=F64), weights, torch.zeros(len(extra), dtype=F64)]
        )
        assert_same_rotation(so3_weighted_mean(both, both_w), ref, atol=1e-9)


# ----------------------------------------------------------------- quaternions
class TestQuaternions:
    """The package's one quaternion implementation, checked against rotation matrices."""

    @staticmethod
    def rotvecs(n=64, seed=0, dtype=torch.float64):
        g = torch.Generator().manual_seed(seed)
        axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dtype), dim=-1)
        angle = torch.rand(n, 1, generator=g, dtype=dtype) * math.pi * 0.999
        return axis * angle

    def test_rotate_matches_the_rotation_matrix(self):
        from rts_torchrl.functional.so3 import quat_from_rotvec, quat_rotate

        w = self.rotvecs()
        v = torch.randn(64, 3, dtype=torch.float64)
        expected = (so3_exp(w) @ v.unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(quat_rotate(quat_from_rotvec(w), v), expected)

    def test_product_composes_rotations(self):
        from rts_torchrl.functional.so3 import quat_from_rotvec, quat_mul, quat_to_rotvec

        a, b = self.rotvecs(seed=1), self.rotvecs(seed=2)
        composed = so3_exp(quat_to_rotvec(quat_mul(quat_from_rotvec(a), quat_from_rotvec(b))))
        torch.testing.assert_close(composed, so3_exp(a) @ so3_exp(b))

    def test_conjugate_inverts_and_rotvec_round_trips(self):
        from rts_torchrl.functional.so3 import quat_conj, quat_from_rotvec, quat_mul, quat_to_rotvec

        w = self.rotvecs(seed=3)
        q = quat_from_rotvec(w)
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(64, dtype=torch.float64))
        identity = quat_mul(q, quat_conj(q))
        torch.testing.assert_close(identity, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(64, 4))
        torch.testing.assert_close(quat_to_rotvec(q), w)
        torch.testing.assert_close(quat_to_rotvec(-3.0 * q), w)  # sign and scale do not matter
        tiny = torch.tensor([1e-9, 0.0, 0.0], dtype=torch.float64)
        torch.testing.assert_close(quat_to_rotvec(quat_from_rotvec(tiny)), tiny)

    def test_tables_first_built_under_inference_mode_stay_differentiable(self, monkeypatch):
        # an RtS decision (inference mode) may be the first float32 product of the process
        from rts_torchrl.functional import so3
        from rts_torchrl.functional.so3 import quat_from_rotvec, quat_mul

        monkeypatch.setattr(so3, "_TABLES", {})
        w = self.rotvecs(8, seed=4, dtype=torch.float32)
        with torch.inference_mode():
            inside = quat_mul(quat_from_rotvec(w), quat_from_rotvec(w))
        assert so3._TABLES and not any(t.is_inference() or t.requires_grad
                                       for t in so3._TABLES.values())
        leaf = w.clone().requires_grad_()
        product = quat_mul(quat_from_rotvec(leaf), quat_from_rotvec(leaf))
        product.sum().backward()  # no "inference tensors cannot be saved for backward"
        assert torch.equal(product.detach(), inside) and leaf.grad is not None
        weights = torch.rand(8)
        so3_weighted_mean(leaf.detach().clone().requires_grad_(), weights).sum().backward()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_conjugate_product_is_the_product_of_the_conjugate_bit_for_bit(self, dtype):
        # the Karcher iteration's conj(mean) * q_i with the conjugation folded into the table
        from rts_torchrl.functional.so3 import _quat_conj_mul, quat_conj, quat_from_rotvec, quat_mul

        a = quat_from_rotvec(self.rotvecs(seed=4)).to(dtype)[:8].reshape(8, 1, 4)  # means
        b = quat_from_rotvec(self.rotvecs(seed=5)).to(dtype).reshape(8, 8, 4)  # 8 rotations each
        assert torch.equal(_quat_conj_mul(a, b), quat_mul(quat_conj(a), b))

    def test_slerp_moves_at_constant_speed_along_the_short_arc(self):
        from rts_torchrl.functional.so3 import quat_from_rotvec, quat_slerp, quat_to_rotvec

        axis = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
        q0, q1 = quat_from_rotvec(0.2 * axis), quat_from_rotvec(1.4 * axis)
        u = torch.linspace(0, 1, 7, dtype=torch.float64)
        out = quat_to_rotvec(quat_slerp(q0.expand(7, 4), q1.expand(7, 4), u))
        torch.testing.assert_close(out, (0.2 + 1.2 * u)[:, None] * axis)
        # -q1 is the same rotation: the short way round is taken
        torch.testing.assert_close(quat_to_rotvec(quat_slerp(q0, -q1, 0.5)), 0.8 * axis)
        # nearly equal rotations: linear interpolation, still unit length
        near = quat_slerp(q0, quat_from_rotvec(0.2001 * axis), 0.5)
        torch.testing.assert_close(near.norm(), torch.tensor(1.0, dtype=torch.float64))
        torch.testing.assert_close(quat_to_rotvec(near), 0.20005 * axis)


# ----------------------------------------------------------------- compiled Karcher mean
class TestKarcherKernel:
    """The float32 CPU path runs csrc/so3.cpp: the torch iteration's steps in one call, with
    the C library's transcendentals (float rounding differs from torch's, not the method)."""

    @staticmethod
    def problems(seed, count=60):
        gen = torch.Generator().manual_seed(seed)
        for _ in range(count):
            n = int(torch.randint(1, 40, (1,), generator=gen))
            k = int(torch.randint(1, 12, (1,), generator=gen))
            spread = float(torch.rand(1, generator=gen))
            center = random_rotvecs(n, 2.5, seed=int(torch.randint(0, 10**6, (1,), generator=gen)))
            rotvecs = so3_log(so3_exp(center).unsqueeze(-3)
                              @ so3_exp(spread * torch.randn(n, k, 3, generator=gen, dtype=F64)))
            weights = torch.rand(n, k, generator=gen, dtype=F64)
            weights = weights * (torch.rand(n, k, generator=gen, dtype=F64) > 0.3)
            yield rotvecs.float(), weights.float()

    def test_float32_cpu_uses_the_kernel_and_float64_the_torch_path(self):
        from rts_torchrl.functional._dtw_kernel import fused_karcher_mean, kernel_available

        rotvecs, weights = next(self.problems(0, 1))
        assert (fused_karcher_mean(rotvecs, weights, 1e-6, 100) is not None) == kernel_available()
        assert fused_karcher_mean(rotvecs.double(), weights.double(), 1e-6, 100) is None

    def test_agrees_with_the_torch_iteration(self):
        from rts_torchrl.functional.so3 import _karcher_mean, _karcher_mean_torch

        for rotvecs, weights in self.problems(1):
            got = _karcher_mean(rotvecs, weights, 1e-6, 100)
            ref = _karcher_mean_torch(rotvecs, weights, 1e-6, 100)
            assert got.dtype == torch.float32 and got.shape == ref.shape
            # as rotations (a mean near pi may come out as either of its two rotation vectors)
            assert_same_rotation(got.double(), ref.double(), atol=1e-6)
            empty = weights.sum(-1) == 0
            assert torch.equal(got[empty], torch.zeros_like(got[empty]))

    def test_first_order_condition_in_float32(self):
        for rotvecs, weights in self.problems(2, count=20):
            weights = weights + 0.05  # every row averages something
            out = so3_weighted_mean(rotvecs, weights)
            residual = karcher_residual(out.double(), rotvecs.double(), weights.double())
            assert residual.norm(dim=-1).max().item() < 2e-5

    def test_heaviest_first_start_and_ties(self):
        # two rotations about z at +-(pi - 0.1) with equal weight: the mean is at pi, reached
        # from the first of the tied heaviest (as torch.argmax picks it)
        z = torch.tensor([[0.0, 0.0, math.pi - 0.1], [0.0, 0.0, -(math.pi - 0.1)]])
        out = so3_weighted_mean(z, torch.ones(2))
        assert_same_rotation(out.double(), torch.tensor([0.0, 0.0, math.pi], dtype=F64), atol=1e-5)
        # a single kept candidate among zero weights is returned as it is
        rotvecs = torch.tensor([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5], [0.0, 2.0, 0.0]])
        out = so3_weighted_mean(rotvecs, torch.tensor([0.0, 2.0, 0.0]))
        torch.testing.assert_close(out, rotvecs[1], rtol=0, atol=1e-6)

    @staticmethod
    def torch_steps(monkeypatch, rotvecs, weights, tol, max_iter):
        """The torch iteration's result and step count (its log map runs once per step and
        once at the end)."""
        from rts_torchrl.functional import so3

        calls = []
        log = so3._quat_log
        monkeypatch.setattr(so3, "_quat_log", lambda q: calls.append(1) or log(q))
        out = so3._karcher_mean_torch(rotvecs, weights, tol, max_iter)
        monkeypatch.setattr(so3, "_quat_log", log)
        return out, len(calls) - 1

    @pytest.mark.parametrize("max_iter", [1, 2, 3, 100])
    def test_same_start_steps_and_stopping_rule(self, monkeypatch, max_iter):
        from rts_torchrl.functional._dtw_kernel import _karcher_call, _load_kernel

        lib = _load_kernel()
        if lib is None:
            pytest.skip("no compiled library on this machine (kernel_info() says why)")
        # tied heaviest weights: the iteration starts at the first (after 1-2 steps the
        # last-of-ties start is 0.03 rad away)
        tied = (torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]]),
                torch.tensor([[1.0, 1.0, 0.5]]))
        for rotvecs, weights in [tied, *self.problems(3, count=20)]:
            ref, ref_steps = self.torch_steps(monkeypatch, rotvecs, weights, 1e-6, max_iter)
            got, steps = _karcher_call(lib, rotvecs, weights, 1e-6, max_iter)
            # an update within float rounding of tol may take one step more or less
            assert abs(steps - ref_steps) <= (1 if ref_steps < max_iter else 0)
            assert_same_rotation(got.double(), ref.double(), atol=1e-6)

    def test_a_nan_update_runs_to_max_iter_as_torch_does(self, monkeypatch):
        from rts_torchrl.functional._dtw_kernel import _karcher_call, _load_kernel

        lib = _load_kernel()
        if lib is None:
            pytest.skip("no compiled library on this machine (kernel_info() says why)")
        rotvecs = torch.tensor([[[0.1, 0.0, 0.0], [0.2, 0.0, 0.0]], [[1e20, 0.0, 0.0], [0.0, 0.0, 0.0]]])
        weights = torch.ones(2, 2)
        ref, ref_steps = self.torch_steps(monkeypatch, rotvecs, weights, 1e-6, 7)
        got, steps = _karcher_call(lib, rotvecs, weights, 1e-6, 7)
        assert steps == ref_steps == 7
        torch.testing.assert_close(got[0], ref[0], rtol=0, atol=1e-6)

    def test_batch_views_weight_dtypes_and_default_dtype(self):
        from rts_torchrl.functional.so3 import _karcher_mean, _karcher_mean_torch

        rotvecs, weights = next(self.problems(4, 1))
        big = rotvecs.unsqueeze(0).expand(3, *rotvecs.shape).transpose(0, 1)  # [n, 3, K, 3] view
        w = weights.double().unsqueeze(1).expand(-1, 3, -1)  # float64 weights, expanded
        ref = _karcher_mean_torch(rotvecs, weights, 1e-6, 100)
        got = _karcher_mean(big, w, 1e-6, 100)
        assert got.shape == (rotvecs.shape[0], 3, 3) and got.dtype == torch.float32
        for j in range(3):
            assert_same_rotation(got[:, j].double(), ref.double(), atol=1e-6)
        default = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            again = _karcher_mean(rotvecs, weights, 1e-6, 100)
        finally:
            torch.set_default_dtype(default)
        assert again.dtype == torch.float32
        assert_same_rotation(again.double(), ref.double(), atol=1e-6)

    def test_autograd_and_bad_shapes_take_the_torch_path(self):
        from rts_torchrl.functional._dtw_kernel import fused_karcher_mean

        rotvecs = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.6]], requires_grad=True)
        out = so3_weighted_mean(rotvecs, torch.tensor([1.0, 1.0]))
        out.sum().backward()  # differentiable, as on the torch path
        torch.testing.assert_close(rotvecs.grad[:, 2], torch.tensor([0.5, 0.5]))
        assert fused_karcher_mean(rotvecs, torch.ones(2), 1e-6, 100) is None
        assert fused_karcher_mean(torch.zeros(8, 4, 3), torch.ones(4), 1e-6, 100) is None
        assert fused_karcher_mean(torch.zeros(8, 4, 2), torch.ones(8, 4), 1e-6, 100) is None
        assert fused_karcher_mean(torch.zeros(3), torch.ones(()), 1e-6, 100) is None
