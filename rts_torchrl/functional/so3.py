"""Rotation maps, unit quaternions and the weighted geodesic (Karcher) mean on SO(3) (App. C).

The package's one quaternion implementation: quaternions are ``(w, x, y, z)`` (scalar
first, MuJoCo's convention), every function is batched over leading dimensions and works in
the dtype it is given (the scripted demonstrators run in float64).
"""

from __future__ import annotations

import torch
from torch import Tensor

from rts_torchrl.functional import _dtw_kernel as _kernels
from rts_torchrl.functional._checks import check_finite, check_number
from rts_torchrl.functional._modes import kept_state

__all__ = [
    "so3_exp",
    "so3_log",
    "so3_weighted_mean",
    "quat_from_rotvec",
    "quat_to_rotvec",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_slerp",
]


def _hat(w: Tensor) -> Tensor:
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def so3_exp(rotvec: Tensor) -> Tensor:
    r"""Exponential map from axis-angle vectors to rotation matrices (Rodrigues).

    .. math::

        \operatorname{Exp}(\omega) = I + \frac{\sin\theta}{\theta}[\omega]_\times
        + \frac{1 - \cos\theta}{\theta^2}[\omega]_\times^2, \qquad \theta = \lVert\omega\rVert

    Args:
        rotvec (Tensor): ``[..., 3]`` axis-angle vectors (radians).

    Returns:
        ``[..., 3, 3]`` rotation matrices.

    Examples:
        >>> import math, torch
        >>> so3_exp(torch.tensor([0.0, 0.0, math.pi / 2])).round(decimals=4)
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]])
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True).unsqueeze(-1)
    theta = theta2.sqrt()
    small = theta2 < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    k = _hat(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def _matrix_to_quaternion(matrix: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` to unit quaternions ``(w, x, y, z)`` with ``w >= 0``."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate solutions; take the numerically best-conditioned one per element.
    q_abs = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        -1,
    ).clamp_min(0.0).sqrt()
    cands = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], q_abs[..., 1] ** 2, m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], q_abs[..., 2] ** 2, m[..., 2, 1] + m[..., 1, 2]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2], q_abs[..., 3] ** 2], -1),
        ],
        -2,
    )
    cands = cands / (2.0 * q_abs.clamp_min(0.1)).unsqueeze(-1)
    best = q_abs.argmax(-1)
    q = cands.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = torch.nn.functional.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_from_rotvec(rotvec: Tensor) -> Tensor:
    r"""Axis-angle vectors ``[..., 3]`` to unit quaternions ``(w, x, y, z)`` ``[..., 4]``.

    .. math::

        q(\omega) = \big(\cos\tfrac{\theta}{2},\ \sin\tfrac{\theta}{2}\,\omega / \theta\big),
        \qquad \theta = \lVert\omega\rVert

    Examples:
        >>> import math, torch
        >>> quat_from_rotvec(torch.tensor([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])).round(decimals=4)
        tensor([[0.7071, 0.0000, 0.0000, 0.7071],
                [1.0000, 0.0000, 0.0000, 0.0000]])
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)
    theta = theta2.sqrt()
    small = theta2 < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    half_sinc = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(0.5 * safe) / safe)
    return torch.cat([torch.cos(0.5 * theta), half_sinc * rotvec], -1)


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate ``(w, -x, -y, -z)``: the inverse of a unit quaternion.

    Examples:
        >>> import torch
        >>> quat_conj(torch.tensor([0.5, 0.5, -0.5, 0.5]))
        tensor([ 0.5000, -0.5000,  0.5000, -0.5000])
    """
    return torch.cat([q[..., :1], -q[..., 1:]], -1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of quaternions ``(w, x, y, z)`` (rotation ``b`` first, then ``a``).

    Broadcasts over the leading dimensions of ``a`` and ``b``.

    Examples:
        >>> import math, torch
        >>> qz = quat_from_rotvec(torch.tensor([0.0, 0.0, math.pi / 2]))
        >>> quat_to_rotvec(quat_mul(qz, qz)).round(decimals=4)  # two quarter turns about z
        tensor([0.0000, 0.0000, 3.1416])
    """
    # One small matmul instead of 28 elementwise ops: (a * b)_k = sum_ij T[i, j, k] a_i b_j.
    table = _mul_table(torch.promote_types(a.dtype, b.dtype), a.device)
    return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2) @ table


def _quat_conj_mul(a: Tensor, b: Tensor) -> Tensor:
    """``quat_mul(quat_conj(a), b)`` bit for bit, the conjugation folded into the table (the
    signs flip products exactly, and the matmul sums the same terms in the same order)."""
    table = _mul_table(torch.promote_types(a.dtype, b.dtype), a.device, conj_left=True)
    return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2) @ table


def _hamilton_table() -> Tensor:
    table = torch.zeros(4, 4, 4, dtype=torch.float64)
    for k, terms in enumerate((
        ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),  # w1 w2 - x1 x2 - y1 y2 - z1 z2
        ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),  # w1 x2 + x1 w2 + y1 z2 - z1 y2
        ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),  # w1 y2 - x1 z2 + y1 w2 + z1 x2
        ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)),  # w1 z2 + x1 y2 - y1 x2 + z1 w2
    )):
        for i, j, sign in terms:
            table[i, j, k] = sign
    return table.reshape(16, 4)


_QUAT_MUL_TABLE = _hamilton_table()
# the table with the left factor conjugated: rows (i, j) of i = x, y, z negated
_QUAT_CONJ_MUL_TABLE = _QUAT_MUL_TABLE * torch.tensor([1.0, -1.0, -1.0, -1.0],
                                                      dtype=torch.float64).repeat_interleave(4)[:, None]
_TABLES: dict = {}


def _mul_table(dtype: torch.dtype, device: torch.device, conj_left: bool = False) -> Tensor:
    """The Hamilton table in ``dtype`` on ``device``, converted once (not at every product)."""
    key = (dtype, device, conj_left)
    table = _TABLES.get(key)
    if table is None:
        # kept for the process: an ordinary tensor even when first asked for under inference
        # mode (an RtS decision), or differentiable products would fail for good after it
        with kept_state():
            table = (_QUAT_CONJ_MUL_TABLE if conj_left else _QUAT_MUL_TABLE).to(dtype=dtype,
                                                                                 device=device)
        _TABLES[key] = table
    return table


def _quat_log(q: Tensor) -> Tensor:
    """Unit quaternions to axis-angle vectors with angle in ``[0, pi]`` (``q`` ~ ``-q``)."""
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    sin_half = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    small = sin_half < 1e-7
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12), angle / sin_half.clamp_min(1e-12))
    return v * scale


def quat_to_rotvec(q: Tensor) -> Tensor:
    r"""Quaternions ``[..., 4]`` (normalised first) to axis-angle vectors with angle in ``[0, \pi]``.

    ``q`` and ``-q`` give the same rotation vector.

    Examples:
        >>> import torch
        >>> w = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
        >>> torch.allclose(quat_to_rotvec(quat_from_rotvec(w)), w)
        True
        >>> torch.allclose(quat_to_rotvec(-2.0 * quat_from_rotvec(w)), w)
        True
    """
    return _quat_log(torch.nn.functional.normalize(q, dim=-1))


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    r"""Rotates vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``: :math:`q\,(0, v)\,q^*`.

    Examples:
        >>> import math, torch
        >>> qz = quat_from_rotvec(torch.tensor([0.0, 0.0, math.pi / 2]))
        >>> quat_rotate(qz, torch.tensor([1.0, 0.0, 0.0])).round(decimals=4)
        tensor([0., 1., 0.])
    """
    v = torch.as_tensor(v, dtype=q.dtype, device=q.device)
    pure = torch.cat([torch.zeros_like(v[..., :1]), v], -1)
    return quat_mul(quat_mul(q, pure), quat_conj(q))[..., 1:]


def quat_slerp(q0: Tensor, q1: Tensor, u: Tensor | float) -> Tensor:
    r"""Spherical linear interpolation from ``q0`` (``u = 0``) to ``q1`` (``u = 1``), the short way.

    .. math::

        \operatorname{slerp}(q_0, q_1, u) = \frac{\sin((1 - u)\Omega)\, q_0 + \sin(u\Omega)\, q_1}
        {\sin\Omega}, \qquad \cos\Omega = q_0 \cdot q_1

    with ``q1`` negated first when :math:`q_0 \cdot q_1 < 0`; nearly equal quaternions
    (:math:`q_0 \cdot q_1 > 0.9995`) are interpolated linearly and renormalised.

    Args:
        q0, q1 (Tensor): unit quaternions ``[..., 4]``.
        u (Tensor or float): interpolation parameter ``[...]`` in ``[0, 1]``.

    Examples:
        >>> import math, torch
        >>> q0 = quat_from_rotvec(torch.zeros(3, dtype=torch.float64))
        >>> q1 = quat_from_rotvec(torch.tensor([0.0, 0.0, 1.2], dtype=torch.float64))
        >>> u = torch.tensor([0.25, 0.5], dtype=torch.float64)
        >>> quat_to_rotvec(quat_slerp(q0, q1, u)).round(decimals=4)
        tensor([[0.0000, 0.0000, 0.3000],
                [0.0000, 0.0000, 0.6000]], dtype=torch.float64)
    """
    u = torch.as_tensor(u, dtype=q0.dtype, device=q0.device).unsqueeze(-1)
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs()
    near = dot > 0.9995
    lerp = q0 + u * (q1 - q0)
    lerp = lerp / lerp.norm(dim=-1, keepdim=True)
    theta = torch.arccos(torch.where(near, torch.zeros_like(dot), dot))
    sin = torch.where(near, torch.ones_like(theta), torch.sin(theta))
    arc = (torch.sin((1 - u) * theta) * q0 + torch.sin(u * theta) * q1) / sin
    return torch.where(near, lerp, arc)


# private names used inside this module (kept short in the Karcher iteration)
_quat_exp = quat_from_rotvec
_quat_conj = quat_conj
_quat_mul = quat_mul


def so3_log(matrix: Tensor) -> Tensor:
    r"""Logarithm map from rotation matrices to axis-angle vectors, with angle in ``[0, \pi]``.

    Computed through the unit quaternion, which stays accurate near both ``0`` and ``\pi``.

    Args:
        matrix (Tensor): ``[..., 3, 3]`` rotation matrices.

    Returns:
        ``[..., 3]`` axis-angle vectors.

    Examples:
        >>> import torch
        >>> w = torch.tensor([0.3, -0.2, 0.5])
        >>> torch.allclose(so3_log(so3_exp(w)), w, atol=1e-6)
        True
    """
    if matrix.shape[-2:] != (3, 3):
        raise ValueError(f"so3_log: expected [..., 3, 3] matrices, got {tuple(matrix.shape)}.")
    return _quat_log(_matrix_to_quaternion(matrix))


def so3_weighted_mean(
    rotvecs: Tensor,
    weights: Tensor,
    *,
    tol: float = 1e-6,
    max_iter: int = 100,
) -> Tensor:
    r"""Weighted geodesic (Karcher) mean of rotations given as axis-angle vectors.

    Minimises :math:`\sum_i w_i \lVert \operatorname{Log}(R_i^\top R) \rVert_2^2` by the
    fixed-point iteration :math:`R \leftarrow R \operatorname{Exp}(\sum_i w_i
    \operatorname{Log}(R^\top R_i) / \sum_i w_i)`, started at the heaviest rotation and
    stopped when every update is below ``tol`` radians (computed on unit quaternions).

    Args:
        rotvecs (Tensor): ``[..., K, 3]`` axis-angle vectors.
        weights (Tensor): ``[..., K]`` non-negative weights; zero-weight rows are ignored.

    Keyword Args:
        tol (float, optional): convergence threshold on the update angle. Defaults to ``1e-6``.
        max_iter (int, optional): iteration cap. Defaults to ``100``.

    Returns:
        ``[..., 3]`` the mean as an axis-angle vector (identity where all weights are 0).

    Raises:
        ValueError: for mismatched shapes, a NaN/Inf rotation vector (even of a zero
            weight: it would poison the weighted sum), a NaN/Inf or negative weight, or a
            bad ``tol`` / ``max_iter``.

    Examples:
        >>> import torch
        >>> z = torch.tensor([[0.0, 0.0, 0.2], [0.0, 0.0, 0.6]])
        >>> so3_weighted_mean(z, torch.tensor([1.0, 1.0]))
        tensor([0.0000, 0.0000, 0.4000])
    """
    if rotvecs.shape[-1] != 3 or rotvecs.shape[:-1] != weights.shape:
        raise ValueError(
            "so3_weighted_mean: expected rotvecs [..., K, 3] and weights [..., K], got "
            f"{tuple(rotvecs.shape)} and {tuple(weights.shape)}."
        )
    check_finite(rotvecs, "so3_weighted_mean", "rotvecs")
    check_finite(weights, "so3_weighted_mean", "weights")
    check_number(tol, "so3_weighted_mean", "tol", low=0.0, low_open=True)
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"so3_weighted_mean: max_iter must be an int >= 1, got {max_iter!r}.")
    if bool((weights < 0).any()):
        raise ValueError(
            f"so3_weighted_mean: weights must be >= 0, got min {weights.min().item()!r}."
        )
    return _karcher_mean(rotvecs, weights, tol, max_iter)


def _karcher_mean(rotvecs: Tensor, weights: Tensor, tol: float, max_iter: int) -> Tensor:
    """:func:`so3_weighted_mean` without the value checks (inputs checked by the caller):
    float32 CPU input without autograd in one call of the compiled kernel (``csrc/so3.cpp``:
    the same iteration without its ~45 small torch ops per step; float rounding differs,
    below 1e-6 rad), else :func:`_karcher_mean_torch`."""
    out = _kernels.fused_karcher_mean(rotvecs, weights, tol, max_iter)
    return _karcher_mean_torch(rotvecs, weights, tol, max_iter) if out is None else out


def _karcher_mean_torch(rotvecs: Tensor, weights: Tensor, tol: float, max_iter: int) -> Tensor:
    """The Karcher iteration in torch ops (any dtype and device)."""
    weights = weights.to(rotvecs.dtype)
    total = weights.sum(-1, keepdim=True)
    norm_w = weights / total.clamp_min(torch.finfo(rotvecs.dtype).tiny)
    # The iteration runs on unit quaternions: the same geodesic steps as with matrices
    # (Log(R^T R_i) = 2 log(q^* q_i)), at a fraction of the cost of matrix <-> quaternion
    # conversions.
    quats = _quat_exp(rotvecs)  # [..., K, 4]
    start = weights.argmax(-1)
    mean = quats.gather(-2, start[..., None, None].expand(*start.shape, 1, 4)).squeeze(-2)
    for _ in range(max_iter):
        rel = _quat_log(_quat_conj_mul(mean.unsqueeze(-2), quats))  # [..., K, 3]
        step = (norm_w.unsqueeze(-1) * rel).sum(-2)
        mean = torch.nn.functional.normalize(_quat_mul(mean, _quat_exp(step)), dim=-1)
        if step.norm(dim=-1).max() < tol:
            break
    out = _quat_log(mean)
    return torch.where(total > 0, out, torch.zeros_like(out))
