"""Progress calibration: the interval-accumulation and peak rules of the paper (Sec. 3.1)."""

from __future__ import annotations

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite

__all__ = ["accumulate_progress", "progress_peak", "vlac_pair_labels"]


def accumulate_progress(deltas: Tensor) -> Tensor:
    r"""Accumulates signed interval progress changes into a progress trajectory.

    .. math::

        v_0 = 0, \qquad v_m = v_{m-1} + (100 - v_{m-1}) \frac{c_m}{100}

    which has the closed form :math:`100 - v_m = 100 \prod_{k \le m} (1 - c_k / 100)`,
    so the recursion is evaluated with one cumulative product.

    Args:
        deltas (Tensor): ``[..., M]`` signed changes :math:`c_m` on the ``[-100, 100]`` scale.

    Returns:
        ``[..., M + 1]`` progress values :math:`v_0 .. v_M`, with :math:`v_0 = 0` prepended.

    Raises:
        ValueError: if a change is outside ``[-100, 100]`` or not finite.

    Examples:
        >>> import torch
        >>> accumulate_progress(torch.tensor([50.0, 50.0, -20.0]))
        tensor([ 0., 50., 75., 70.])
    """
    if not torch.is_floating_point(deltas):
        deltas = deltas.to(torch.get_default_dtype())
    if deltas.numel() and (
        not torch.isfinite(deltas).all() or deltas.abs().max() > 100.0
    ):
        raise ValueError(
            "accumulate_progress: progress changes must be finite and within [-100, 100], "
            f"got min={deltas.min().item()!r}, max={deltas.max().item()!r}."
        )
    remaining = torch.cumprod(1.0 - deltas / 100.0, dim=-1)
    v = 100.0 * (1.0 - remaining)
    return torch.cat([v.new_zeros(*v.shape[:-1], 1), v], dim=-1)


def progress_peak(v: Tensor) -> tuple[Tensor, Tensor]:
    """Completion score and progress-peak index of a progress trajectory.

    :math:`P = \\max_m v_m / 100` and :math:`\\tau^\\star = \\arg\\max_m v_m` (the earliest
    index attaining the maximum).

    Args:
        v (Tensor): ``[..., M + 1]`` progress values on the ``0..100`` scale.

    Returns:
        ``(P, index)``: ``[...]`` completion scores on the ``0..1`` scale and ``[...]``
        (``int64``) earliest argmax positions.

    Raises:
        ValueError: for an empty last dimension or a NaN/Inf value.

    Examples:
        >>> import torch
        >>> P, idx = progress_peak(torch.tensor([0.0, 60.0, 96.0, 96.0, 80.0]))
        >>> round(P.item(), 4), idx.item()
        (0.96, 2)
    """
    if v.shape[-1] == 0:
        raise ValueError("progress_peak: v must hold at least one value (v_0 = 0).")
    check_finite(v, "progress_peak", "v")
    peak, index = v.max(dim=-1)
    # torch.max does not promise the first maximiser on every backend: pick it explicitly.
    positions = torch.arange(v.shape[-1], device=v.device).expand_as(v)
    at_peak = v == peak.unsqueeze(-1)
    index = torch.where(at_peak, positions, v.shape[-1]).min(dim=-1).values
    return peak / 100.0, index


def vlac_pair_labels(first: Tensor, second: Tensor, length: Tensor | int) -> Tensor:
    r"""VLAC progress labels of frame pairs of a successful demonstration (paper, App. A).

    For a demonstration whose frames are indexed ``0 .. T`` (frame ``T`` completes the task),
    a forward pair :math:`(o_i, o_j)`, :math:`i < j`, is labelled with the fraction of the
    remaining work done between the two frames, on the ``[-100, 100]`` scale of the
    accumulation rule; the reversed pair :math:`(o_j, o_i)` gets the negative, a static pair
    :math:`(o_i, o_i)` zero:

    .. math::

        c(o_a, o_b) = 100 \, \frac{b - a}{T - \min(a, b)}

    So :math:`c(o_i, o_j) = 100 \, \Delta t / (T - i)` with :math:`\Delta t = j - i`, and
    :math:`c(o_j, o_i) = -c(o_i, o_j)`. Along a demonstration, forward labels accumulated
    with :func:`accumulate_progress` give exactly the time fraction: :math:`v = 100\, t / T`.

    Args:
        first (Tensor): integer index :math:`a` of the first frame of each pair ``[...]``.
        second (Tensor): integer index :math:`b` of the second frame ``[...]``.
        length (Tensor or int): index :math:`T \ge 1` of the completing frame (broadcast).

    Returns:
        ``[...]`` labels in ``[-100, 100]`` (default floating dtype).

    Raises:
        ValueError: if ``length < 1`` or an index is outside ``[0, T]``.

    Examples:
        >>> import torch
        >>> vlac_pair_labels(torch.tensor([0, 50, 90, 10, 40]), torch.tensor([10, 60, 100, 0, 40]), 100)
        tensor([ 10.,  20., 100., -10.,   0.])
    """
    a = torch.as_tensor(first)
    b = torch.as_tensor(second)
    t = torch.as_tensor(length, device=a.device)
    dtype = torch.get_default_dtype()
    if t.numel() and int(t.min()) < 1:
        raise ValueError(f"vlac_pair_labels: length T must be >= 1, got min {int(t.min())}.")
    lo = torch.minimum(a, b)
    hi = torch.maximum(a, b)
    if lo.numel() and (int(lo.min()) < 0 or bool((hi > t).any())):
        raise ValueError(
            "vlac_pair_labels: frame indices must lie in [0, T]; got first in "
            f"[{int(a.min())}, {int(a.max())}], second in [{int(b.min())}, {int(b.max())}], "
            f"T in [{int(t.min())}, {int(t.max())}]."
        )
    remaining = (t - lo).to(dtype)
    # a == b == T (a static pair at completion): no remaining work, label 0
    return torch.where(remaining > 0, 100.0 * (b - a).to(dtype) / remaining.clamp_min(1.0),
                       torch.zeros((), dtype=dtype))
