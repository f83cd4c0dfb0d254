"""Masked reductions shared by the functional API."""

from __future__ import annotations

import torch
from torch import Tensor


def masked_median(x: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Numpy-convention median of ``x`` over the ``True`` entries of ``mask`` along ``dim``.

    An even count averages the two middle values. Rows without a ``True`` entry give NaN.
    """
    mask = mask.to(torch.bool).expand_as(x)
    ordered = torch.where(mask, x, float("inf")).sort(dim=dim).values
    count = mask.sum(dim=dim, keepdim=True)
    last = (count - 1).clamp_min(0)  # index of the largest masked value
    lo = last // 2
    hi = last - lo  # = count // 2 for count >= 1 (lo for an empty row)
    med = 0.5 * (ordered.gather(dim, lo) + ordered.gather(dim, hi))
    med = torch.where(count > 0, med, float("nan"))
    return med.squeeze(dim)


def masked_mean(x: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Mean of ``x`` over ``mask`` along ``dim``; ``0`` for rows with no ``True`` entry.

    Values outside the mask are never read (``-inf`` placeholders are fine); a NaN/Inf
    inside it is kept in the result, not hidden.
    """
    mask = mask.to(torch.bool)
    total = torch.where(mask, x, torch.zeros_like(x)).sum(dim)
    return total / mask.to(x.dtype).sum(dim).clamp_min(1.0)


def masked_std(x: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Population standard deviation over ``mask``; ``0`` for fewer than two entries.

    Like :func:`masked_mean`, values outside the mask are never read.
    """
    mask = mask.to(torch.bool)
    mean = masked_mean(x, mask, dim).unsqueeze(dim)
    dev = torch.where(mask, x - mean, torch.zeros_like(x))
    var = (dev * dev).sum(dim) / mask.to(x.dtype).sum(dim).clamp_min(1.0)
    return var.sqrt()
