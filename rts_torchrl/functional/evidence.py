"""Evidence behind a retrieved prior: how many distinct successful episodes support it.

Batched, pure torch: the confidence of :class:`~rts_torchrl.modules.EvidenceGuidance` grows
with the number of distinct source episodes among the kept candidates, never with the
memory's own similarity distribution alone.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["distinct_count", "evidence_strength", "candidate_spread", "agreement_strength",
           "evidence_t0", "flow_mean_action", "prior_disagreement"]


#: at most this many ids are counted with Python sets (CPU), more with tensor ops
_SMALL_COUNT = 256


def distinct_count(ids: Tensor, mask: Tensor) -> Tensor:
    """Number of distinct values of ``ids`` among the entries where ``mask`` holds, per row.

    Args:
        ids (Tensor): ``[*B, K]`` integer ids (e.g. the source episode of each candidate).
        mask (Tensor): ``[*B, K]`` bool, the candidates that count.

    Returns:
        ``[*B]`` int64.

    Examples:
        >>> ids = torch.tensor([[3, 3, 5, 7], [1, 1, 1, 2]])
        >>> mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
        >>> distinct_count(ids, mask)
        tensor([2, 1])
    """
    if ids.shape != mask.shape:
        raise ValueError(f"distinct_count: ids {tuple(ids.shape)} and mask {tuple(mask.shape)} differ.")
    if ids.numel() == 0:
        return torch.zeros(ids.shape[:-1], dtype=torch.int64)
    mask = mask.to(torch.bool)
    if ids.numel() <= _SMALL_COUNT and ids.device.type == "cpu" and ids.ndim >= 1:
        # a decision's candidates (a few rows of K): a set per row, ~6x faster than the ~10
        # small tensor ops below
        k = ids.shape[-1]
        counts = [len({i for i, m in zip(row, kept) if m})
                  for row, kept in zip(ids.reshape(-1, k).tolist(), mask.reshape(-1, k).tolist())]
        return torch.tensor(counts, dtype=torch.int64).reshape(ids.shape[:-1])
    # a kept id counts once, at its first kept position: no kept j < i holds the same id
    same = (ids.unsqueeze(-1) == ids.unsqueeze(-2)) & mask.unsqueeze(-2)  # [*B, i, j]
    k = ids.shape[-1]
    earlier = torch.ones(k, k, dtype=torch.bool, device=ids.device).tril(-1)
    return (mask & ~(same & earlier).any(-1)).sum(-1)


def evidence_strength(n_episodes: Tensor, *, min_episodes: int, full_episodes: int) -> Tensor:
    r"""Guidance strength :math:`\lambda \in [0, 1]` from the number of distinct source
    episodes :math:`n`:

    .. math::
        \lambda = \mathrm{clip}\left(\frac{n - n_{min} + 1}{n_{full} - n_{min} + 1}, 0, 1\right)

    so fewer than ``min_episodes`` episodes give no guidance at all and ``full_episodes`` or
    more give the full strength.

    Examples:
        >>> evidence_strength(torch.tensor([0, 2, 3, 4, 6, 9]), min_episodes=3, full_episodes=6)
        tensor([0.0000, 0.0000, 0.2500, 0.5000, 1.0000, 1.0000])
    """
    if not 1 <= min_episodes <= full_episodes:
        raise ValueError(
            f"evidence_strength: need 1 <= min_episodes <= full_episodes, got {min_episodes} and "
            f"{full_episodes}."
        )
    n = n_episodes.to(torch.float32)
    return ((n - min_episodes + 1) / (full_episodes - min_episodes + 1)).clamp(0.0, 1.0)


def _evidence_strength_of_number(n_episodes: int, min_episodes: int, full_episodes: int) -> float:
    """:func:`evidence_strength` of one count, in double precision (for a bound of one
    decision; the arguments checked by the caller)."""
    return min(max((n_episodes - min_episodes + 1) / (full_episodes - min_episodes + 1), 0.0),
               1.0)


def candidate_spread(actions: Tensor, mask: Tensor) -> Tensor:
    r"""RMS spread of the kept candidates' action windows around their mean:

    .. math::
        d = \sqrt{\frac{1}{|S|} \sum_{i \in S} \frac{1}{HA} \lVert a_i - \bar a \rVert^2},
        \qquad \bar a = \frac{1}{|S|} \sum_{i \in S} a_i

    over the kept set :math:`S`. Candidates that agree on what to do (the same situation)
    have a small spread; neighbours from different situations do not. ``0`` with fewer than
    two kept candidates.

    Args:
        actions (Tensor): ``[*B, K, H, A]`` candidate windows (normalised action space).
        mask (Tensor): ``[*B, K]`` bool, the kept candidates.

    Examples:
        >>> a = torch.stack([torch.zeros(2, 1), torch.full((2, 1), 2.0), torch.full((2, 1), 9.0)])
        >>> candidate_spread(a.unsqueeze(0), torch.tensor([[True, True, False]]))
        tensor([1.])
    """
    if actions.shape[:-2] != mask.shape:
        raise ValueError(
            f"candidate_spread: actions {tuple(actions.shape)} do not match mask {tuple(mask.shape)}."
        )
    w = mask.to(actions.dtype)
    n = w.sum(-1)
    mean = (actions * w[..., None, None]).sum(-3) / n.clamp_min(1)[..., None, None]
    sq = (actions - mean.unsqueeze(-3)).pow(2).mean((-2, -1))  # [*B, K]
    spread = ((sq * w).sum(-1) / n.clamp_min(1)).sqrt()
    return torch.where(n >= 2, spread, torch.zeros_like(spread))


def agreement_strength(spread: Tensor, *, low: float, high: float) -> Tensor:
    r"""Guidance strength from the candidates' spread :math:`d`: 1 up to ``low``, falling
    linearly to 0 at ``high``, :math:`\mathrm{clip}((high - d) / (high - low), 0, 1)`.

    Examples:
        >>> agreement_strength(torch.tensor([0.05, 0.12, 0.17, 0.22, 0.5]), low=0.12, high=0.22)
        tensor([1.0000, 1.0000, 0.5000, 0.0000, 0.0000])
    """
    if not 0 <= low < high:
        raise ValueError(f"agreement_strength: need 0 <= low < high, got {low} and {high}.")
    return ((high - spread) / (high - low)).clamp(0.0, 1.0)


def evidence_t0(t0: Tensor, strength: Tensor) -> Tensor:
    r"""Scales the start time's distance from the base sampler by the evidence:
    :math:`t_0' = 1 - \lambda (1 - t_0)` (``strength`` 0 is the base sampler, 1 keeps ``t0``).

    Examples:
        >>> evidence_t0(torch.tensor([0.3, 0.3, 0.5]), torch.tensor([0.0, 0.5, 1.0]))
        tensor([1.0000, 0.6500, 0.5000])
    """
    return 1.0 - strength * (1.0 - t0)


def flow_mean_action(noise: Tensor, velocity: Tensor) -> Tensor:
    r"""The flow policy's estimate of its own mean action from its first Euler step:
    :math:`\hat a = x_1 - v_\theta(x_1, 1, z)`, :math:`x_1 = \epsilon`.

    With :math:`x_t = (1 - t)\, a + t\, \epsilon` and :math:`v = \epsilon - a`, the velocity
    at :math:`t = 1` regresses :math:`\epsilon - \mathbb{E}[a \mid z]`: the state carries no
    information about the action there, so :math:`\hat a` is the policy's mean action for
    the observation whatever the noise. It costs nothing: the base sampler evaluates this
    velocity as its first step anyway.

    Args:
        noise (Tensor): ``[*B, H, A]`` the sampler's initial noise.
        velocity (Tensor): ``[*B, H, A]`` :math:`v_\theta(\epsilon, 1, z)`.

    Examples:
        >>> flow_mean_action(torch.ones(1, 2, 1), torch.full((1, 2, 1), 0.25))
        tensor([[[0.7500],
                 [0.7500]]])
    """
    if noise.shape != velocity.shape:
        raise ValueError(
            f"flow_mean_action: noise {tuple(noise.shape)} and velocity {tuple(velocity.shape)} differ."
        )
    return noise - velocity


def prior_disagreement(prior: Tensor, mean_action: Tensor) -> Tensor:
    r"""RMS distance between a prior and the frozen policy's mean action, per decision:

    .. math::
        \delta = \sqrt{\frac{1}{HA} \lVert a_{elite} - \hat a \rVert^2}

    in the normalised action space. A prior from the same situation lies about as far from
    the mean action as the policy's own samples do (median 0.13-0.17 for the shipped policy,
    docs/retrieval.md); one from another situation lies farther.

    Args:
        prior (Tensor): ``[*B, H, A]``.
        mean_action (Tensor): ``[*B, H, A]``.

    Examples:
        >>> prior_disagreement(torch.zeros(2, 2, 1), torch.tensor([[[0.0], [0.0]], [[1.0], [-1.0]]]))
        tensor([0., 1.])
    """
    if prior.shape != mean_action.shape:
        raise ValueError(
            f"prior_disagreement: prior {tuple(prior.shape)} and mean_action "
            f"{tuple(mean_action.shape)} differ."
        )
    return (prior - mean_action).pow(2).mean((-2, -1)).sqrt()
