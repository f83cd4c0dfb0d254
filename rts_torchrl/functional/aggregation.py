"""Similarity-weighted aggregation of retrieved chunks (Sec. 3.2 and App. C)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite, check_number

__all__ = ["softmax_weights", "gripper_vote"]


def softmax_weights(sims: Tensor, mask: Tensor, tau: float) -> Tensor:
    r"""Temperature softmax of similarities over the kept candidates.

    .. math::

        w_i = \frac{\exp((s_i - \max_{j \in \mathcal{I}} s_j) / \tau)}
                   {\sum_{j \in \mathcal{I}} \exp((s_j - \max_{m \in \mathcal{I}} s_m) / \tau)}

    Args:
        sims (Tensor): ``[..., K]`` similarities.
        mask (Tensor): ``[..., K]`` boolean membership of :math:`\mathcal{I}`.
        tau (float): temperature, ``> 0``.

    Returns:
        ``[..., K]`` weights summing to 1 over the mask (all zeros for an empty mask).

    Raises:
        ValueError: for a ``tau`` that is not a finite number ``> 0``, or a NaN/Inf
            similarity inside the mask (outside it, ``-inf`` marks a missing candidate).

    Examples:
        >>> import torch
        >>> w = softmax_weights(torch.tensor([0.9, 0.8, 0.1]), torch.tensor([True, True, False]), 0.1)
        >>> w
        tensor([0.7311, 0.2689, 0.0000])
    """
    check_number(tau, "softmax_weights", "tau", low=0.0, low_open=True)
    mask = mask.to(torch.bool)
    check_finite(sims, "softmax_weights", "sims", where=mask)
    neg_inf = torch.finfo(sims.dtype).min
    masked = torch.where(mask, sims, torch.full_like(sims, neg_inf))
    top = masked.max(-1, keepdim=True).values
    logits = torch.where(mask, (sims - top) / tau, torch.full_like(sims, neg_inf))
    e = torch.where(mask, logits.exp(), torch.zeros_like(sims))
    return e / e.sum(-1, keepdim=True).clamp_min(torch.finfo(sims.dtype).tiny)


def gripper_vote(
    commands: Tensor,
    weights: Tensor,
    sims: Tensor,
    contested: float = 0.7,
    *,
    mode: Literal["discrete", "continuous"] = "discrete",
    low: float | Tensor | None = None,
    high: float | Tensor | None = None,
) -> Tensor:
    r"""Aggregates gripper commands of the candidates.

    ``discrete``: weighted vote :math:`P(c) = \sum_i w_i \mathbb{I}[g_i = c]`,
    :math:`g = \arg\max_c P(c)`; when the winning share is below ``contested`` the command
    of the most similar candidate is used instead. ``continuous``: weighted mean
    :math:`\sum_i w_i g_i`, clipped to ``[low, high]``.

    Candidates with zero weight take no part (they are outside the kept set).

    Args:
        commands (Tensor): ``[..., K]`` gripper commands of the candidates.
        weights (Tensor): ``[..., K]`` aggregation weights (broadcast to ``commands``).
        sims (Tensor): ``[..., K]`` similarities (broadcast to ``commands``).
        contested (float, optional): minimum winning share of a vote. Defaults to ``0.7``.

    Keyword Args:
        mode (str, optional): ``"discrete"`` or ``"continuous"``. Defaults to ``"discrete"``.
        low, high (float or Tensor, optional): clip bounds of the continuous mean.

    Returns:
        ``[...]`` aggregated commands.

    Raises:
        ValueError: for a NaN/Inf command or weight, a negative weight, a NaN similarity
            of a weighted candidate, or a bad ``mode`` / ``contested`` / bound.

    Examples:
        >>> import torch
        >>> g = torch.tensor([1.0, 1.0, 0.0])
        >>> gripper_vote(g, torch.tensor([0.4, 0.4, 0.2]), torch.tensor([0.7, 0.8, 0.9]))
        tensor(1.)
        >>> # a 0.6 / 0.4 split is contested: the most similar candidate (0.9) decides
        >>> gripper_vote(g, torch.tensor([0.3, 0.3, 0.4]), torch.tensor([0.7, 0.8, 0.9]))
        tensor(0.)
    """
    check_finite(commands, "gripper_vote", "commands")
    check_finite(weights, "gripper_vote", "weights")
    if bool((weights < 0).any()):
        raise ValueError(
            f"gripper_vote: weights must be >= 0, got min {weights.min().item()!r}."
        )
    for bound, value in (("low", low), ("high", high)):
        if value is not None:
            check_finite(torch.as_tensor(value, dtype=commands.dtype), "gripper_vote", bound)
    if mode == "discrete":
        active = weights.to(commands.dtype).expand_as(commands) > 0
        if bool(torch.isnan(torch.where(active, sims.expand_as(commands), 0.0)).any()):
            raise ValueError("gripper_vote: sims must not be NaN where weights > 0.")
    return _vote(commands, weights, sims, contested, mode=mode, low=low, high=high)


def _vote(commands, weights, sims, contested, *, mode, low, high):
    """:func:`gripper_vote` without the value checks (inputs checked by the caller)."""
    weights = weights.to(commands.dtype).expand_as(commands)
    if mode == "continuous":
        total = weights.sum(-1).clamp_min(torch.finfo(commands.dtype).tiny)
        mean = (weights * commands).sum(-1) / total
        if low is not None or high is not None:
            mean = mean.clamp(
                min=None if low is None else torch.as_tensor(low, dtype=mean.dtype),
                max=None if high is None else torch.as_tensor(high, dtype=mean.dtype),
            )
        return mean
    if mode != "discrete":
        raise ValueError(f"gripper_vote: mode must be 'discrete' or 'continuous', got {mode!r}.")
    if not 0.0 <= contested <= 1.0:
        raise ValueError(f"gripper_vote: contested must be in [0, 1], got {contested!r}.")
    sims = sims.expand_as(commands)
    active = weights > 0
    same = commands.unsqueeze(-1) == commands.unsqueeze(-2)  # [..., K, K]
    share = (same & active.unsqueeze(-2)).to(weights.dtype) @ weights.unsqueeze(-1)
    share = share.squeeze(-1) / weights.sum(-1, keepdim=True).clamp_min(
        torch.finfo(weights.dtype).tiny
    )
    share = torch.where(active, share, torch.full_like(share, -1.0))
    best_share, winner = share.max(-1)
    nearest = torch.where(active, sims, torch.full_like(sims, float("-inf"))).argmax(-1)
    pick = torch.where(best_share >= contested, winner, nearest)
    return commands.gather(-1, pick.unsqueeze(-1)).squeeze(-1)
