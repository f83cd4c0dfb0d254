"""Multivariate dependent DTW and the DTW trajectory-consistency filter (Sec. 3.2)."""

from __future__ import annotations

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite, check_number
from rts_torchrl.functional._dtw_kernel import (
    dtw_pairs,
    fused_consistency_filter,
    small_problem_threads,
)
from rts_torchrl.functional._masked import masked_median

__all__ = ["dtw", "pairwise_dtw", "inconsistency_scores", "dtw_keep_mask"]


def dtw(a: Tensor, b: Tensor) -> Tensor:
    r"""Multivariate dependent dynamic time warping distance.

    The local cost is :math:`\lVert a_i - b_j \rVert_2^2`; the result is the square root
    of the minimal cumulative cost over warping paths (the convention of
    ``dtaidistance.dtw_ndim.distance`` and ``tslearn.metrics.dtw``).

    Args:
        a (Tensor): ``[..., H, D]`` sequences.
        b (Tensor): ``[..., W, D]`` sequences; batch dimensions broadcast with ``a``.

    Returns:
        ``[...]`` distances, in the dtype of the inputs.

    Raises:
        ValueError: for mismatched or empty shapes, or a NaN/Inf value in ``a`` or ``b``.

    Examples:
        >>> import torch
        >>> a = torch.tensor([[0.0], [1.0], [2.0]])
        >>> b = torch.tensor([[0.0], [2.0]])
        >>> dtw(a, b)  # path (0,0),(1,0)|(1,1),(2,1): cost 0 + 1 + 0
        tensor(1.)
    """
    if a.ndim < 2 or b.ndim < 2 or a.shape[-1] != b.shape[-1]:
        raise ValueError(
            "dtw: expected a [..., H, D] and b [..., W, D] with the same D, got "
            f"{tuple(a.shape)} and {tuple(b.shape)}."
        )
    if a.shape[-2] == 0 or b.shape[-2] == 0:
        raise ValueError("dtw: sequences must hold at least one step.")
    check_finite(a, "dtw", "a")
    check_finite(b, "dtw", "b")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = a.to(dtype), b.to(dtype)
    batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = a.expand(*batch, *a.shape[-2:])
    b = b.expand(*batch, *b.shape[-2:])
    out = dtw_pairs(a.reshape(-1, *a.shape[-2:]), b.reshape(-1, *b.shape[-2:]))
    return out.reshape(batch)


def pairwise_dtw(chunks: Tensor, mask: Tensor | None = None) -> Tensor:
    """Symmetric matrix of DTW distances between the ``K`` chunks of each batch element.

    Only the ``K (K - 1) / 2`` pairs above the diagonal are computed; with ``mask``, only
    those of two valid chunks.

    Args:
        chunks (Tensor): ``[..., K, H, D]`` action chunks (normalised actions).
        mask (Tensor, optional): ``[..., K]`` boolean validity of each chunk.

    Returns:
        ``[..., K, K]`` distances with a zero diagonal; entries involving an invalid
        chunk are ``inf``.

    Raises:
        ValueError: for a NaN/Inf value in a valid chunk (invalid chunks are not read).

    Examples:
        >>> import torch
        >>> chunks = torch.tensor([[[0.0], [1.0]], [[0.0], [1.0]], [[3.0], [3.0]]])
        >>> pairwise_dtw(chunks)  # [0, 1] vs [3, 3]: sqrt(9 + 4)
        tensor([[0.0000, 0.0000, 3.6056],
                [0.0000, 0.0000, 3.6056],
                [3.6056, 3.6056, 0.0000]])
    """
    if chunks.ndim < 3:
        raise ValueError(
            f"pairwise_dtw: expected chunks [..., K, H, D], got {tuple(chunks.shape)}."
        )
    *batch, k, h, _ = chunks.shape
    pairs = max(1, chunks[..., 0, 0, 0].numel()) * k * (k - 1) // 2
    with small_problem_threads(pairs, h, h):  # one decision's DTW: no thread split
        return _pairwise_dtw(chunks, mask)


def _pairwise_dtw(chunks: Tensor, mask: Tensor | None) -> Tensor:
    *batch, k, h, d = chunks.shape
    if mask is not None:
        mask = mask.to(torch.bool)
        check_finite(chunks, "pairwise_dtw", "chunks", where=mask[..., None, None])
    else:
        check_finite(chunks, "pairwise_dtw", "chunks")
    out = chunks.new_zeros(*batch, k, k)
    if k > 1:
        rows, cols = torch.triu_indices(k, k, offset=1, device=chunks.device)
        if mask is None:
            first = chunks[..., rows, :, :].reshape(-1, h, d)
            second = chunks[..., cols, :, :].reshape(-1, h, d)
            dist = dtw_pairs(first, second).reshape(*batch, rows.numel())
            out[..., rows, cols] = dist
            out[..., cols, rows] = dist
        else:
            # only the pairs of two valid chunks (the others are set to inf below)
            flat, grid = chunks.reshape(-1, k, h, d), out.view(-1, k, k)
            both = (mask[..., rows] & mask[..., cols]).reshape(-1, rows.numel())
            element, pair = both.nonzero(as_tuple=True)
            if element.numel():
                i, j = rows[pair], cols[pair]
                dist = dtw_pairs(flat[element, i], flat[element, j])
                grid[element, i, j] = dist
                grid[element, j, i] = dist
    if mask is not None:
        pair_ok = mask.unsqueeze(-1) & mask.unsqueeze(-2)
        eye = torch.eye(k, dtype=torch.bool, device=chunks.device)
        out = out.masked_fill(~pair_ok & ~eye, float("inf"))
    return out


def inconsistency_scores(dist: Tensor, mask: Tensor) -> Tensor:
    r"""Trajectory inconsistency :math:`r_i = \operatorname{median}_{j \ne i} d_{ij}`.

    The median follows numpy's convention (mean of the two middle values for an even
    count) and runs over valid ``j != i`` only.

    Args:
        dist (Tensor): ``[..., K, K]`` pairwise distances.
        mask (Tensor): ``[..., K]`` boolean validity of each candidate.

    Returns:
        ``[..., K]`` scores; ``0`` where ``i`` is invalid or has no valid peer.

    Raises:
        ValueError: for a NaN/Inf distance between two valid candidates.

    Examples:
        >>> import torch
        >>> d = torch.tensor([[0.0, 1.0, 2.0, 9.0],
        ...                   [1.0, 0.0, 3.0, 9.0],
        ...                   [2.0, 3.0, 0.0, 9.0],
        ...                   [9.0, 9.0, 9.0, 0.0]])
        >>> inconsistency_scores(d, torch.tensor([True, True, True, True]))
        tensor([2., 3., 3., 9.])
        >>> inconsistency_scores(d, torch.tensor([True, True, True, False]))
        tensor([1.5000, 2.0000, 2.5000, 0.0000])
    """
    mask = mask.to(torch.bool)
    peers = _peers(mask, dist.shape[-1])
    check_finite(dist, "inconsistency_scores", "dist", where=peers,
                 where_name="the pair mask (both candidates valid)")
    return _scores(dist, peers)


def _peers(mask: Tensor, k: int) -> Tensor:
    eye = torch.eye(k, dtype=torch.bool, device=mask.device)
    return mask.unsqueeze(-1) & mask.unsqueeze(-2) & ~eye


def _scores(dist: Tensor, peers: Tensor) -> Tensor:
    r = masked_median(dist, peers, dim=-1)
    return torch.where(peers.any(-1), r, torch.zeros_like(r))


def dtw_keep_mask(r: Tensor, mask: Tensor, kappa: float = 2.0) -> Tensor:
    r"""Candidates kept by the median/MAD outlier rule on inconsistency scores.

    .. math::

        \text{keep}_i = r_i \le \operatorname{median}(r) + \kappa \operatorname{MAD}(r),
        \qquad \operatorname{MAD}(r) = \operatorname{median}(|r - \operatorname{median}(r)|)

    (unscaled MAD, medians over valid candidates). With fewer than 3 valid candidates
    every valid candidate is kept.

    Args:
        r (Tensor): ``[..., K]`` inconsistency scores.
        mask (Tensor): ``[..., K]`` boolean validity.
        kappa (float, optional): outlier multiplier. Defaults to ``2.0``.

    Returns:
        ``[..., K]`` boolean keep mask (a subset of ``mask``).

    Raises:
        ValueError: for a negative or non-finite ``kappa`` or a NaN/Inf score of a valid
            candidate.

    Examples:
        >>> import torch
        >>> r = torch.tensor([1.0, 1.1, 0.9, 1.0, 5.0])
        >>> dtw_keep_mask(r, torch.ones(5, dtype=torch.bool))
        tensor([ True,  True,  True,  True, False])
    """
    check_number(kappa, "dtw_keep_mask", "kappa", low=0.0)
    mask = mask.to(torch.bool)
    check_finite(r, "dtw_keep_mask", "r", where=mask)
    return _keep(r, mask, kappa)


def consistency_filter(chunks: Tensor, mask: Tensor, kappa: float) -> tuple[Tensor, Tensor]:
    """:func:`pairwise_dtw` -> :func:`inconsistency_scores` -> :func:`dtw_keep_mask` with
    one input check: finite valid chunks give finite distances and scores, so the two
    later steps skip theirs (the :class:`~rts_torchrl.modules.DTWConsistencyFilter` path).
    ``kappa`` is not checked here.

    With the compiled kernel (float32 on the CPU) the whole filter is one kernel call with
    the same arithmetic (:func:`~rts_torchrl.functional._dtw_kernel.fused_consistency_filter`,
    bit for bit the torch path below).

    Returns:
        ``(r, keep)``, both ``[..., K]``.
    """
    mask = mask.to(torch.bool)
    if chunks.ndim >= 3 and mask.shape == chunks.shape[:-2]:
        fused = fused_consistency_filter(chunks, mask, kappa)
        if fused is not None:
            return fused
    return _consistency_filter_torch(chunks, mask, kappa)


def _consistency_filter_torch(chunks: Tensor, mask: Tensor, kappa: float) -> tuple[Tensor, Tensor]:
    """:func:`consistency_filter` with torch ops around the pairwise kernel."""
    dist = pairwise_dtw(chunks, mask)
    # The two steps with the masks folded in (bit for bit the same medians, in fewer ops):
    # ``dist`` is already inf at every pair with an invalid chunk, so an inf diagonal leaves
    # exactly each valid row's valid peers finite; every valid row has n - 1 of them.
    dist.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
    n = mask.sum(-1, keepdim=True)  # [..., 1]
    peers = (n - 1).clamp_min(0)
    r = _middle(dist.sort(-1).values, peers.unsqueeze(-1).expand(*dist.shape[:-1], 1))
    r = torch.where(mask & (peers > 0), r.squeeze(-1), 0.0)
    if bool((n < 3).all()):
        return r, mask  # fewer than 3 valid candidates everywhere: nothing is removed
    inf = float("inf")
    med = _middle(torch.where(mask, r, inf).sort(-1).values, n)  # [..., 1]
    mad = _middle(torch.where(mask, (r - med).abs(), inf).sort(-1).values, n)
    keep = mask & (r <= med + kappa * mad)
    # rows with fewer than 3 (or no) valid candidates keep them all (med / mad inf there)
    return r, torch.where(n < 3, mask, keep)


def _middle(ordered: Tensor, count: Tensor) -> Tensor:
    """Numpy-convention median of the first ``count`` values of rows sorted ascending
    (:func:`~rts_torchrl.functional._masked.masked_median`'s arithmetic), keepdim."""
    last = (count - 1).clamp_min(0)
    lo = last // 2
    return 0.5 * (ordered.gather(-1, lo) + ordered.gather(-1, last - lo))


def _keep(r: Tensor, mask: Tensor, kappa: float) -> Tensor:
    med = masked_median(r, mask, dim=-1)
    mad = masked_median((r - med.unsqueeze(-1)).abs(), mask, dim=-1)
    keep = mask & (r <= (med + kappa * mad).unsqueeze(-1))
    few = mask.sum(-1, keepdim=True) < 3
    return torch.where(few, mask, keep)
