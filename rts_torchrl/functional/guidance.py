"""Confidence-adaptive guidance strength and the prior-guided initial state (Sec. 3.3)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite, check_number

__all__ = ["retrieval_confidence", "guidance_t0", "prior_init"]


def retrieval_confidence(
    mean_sim: Tensor,
    sigma_dtw: Tensor,
    *,
    s_ref: float,
    s_scale: float = 5e-4,
    c_max: float = 50.0,
    alpha: float = 1.0,
    beta: float = 0.05,
) -> Tensor:
    r"""Retrieval confidence :math:`c = \alpha\,\mathrm{clip}((\bar s - s_{ref}) / s_{scale},
    \pm c_{max}) - \beta\,\sigma_{DTW}`.

    Arguments as in :func:`guidance_t0`.

    Raises:
        ValueError: for a NaN/Inf ``mean_sim`` or ``sigma_dtw``, a non-finite parameter,
            ``s_scale <= 0`` or ``c_max < 0``.

    Examples:
        >>> import torch
        >>> retrieval_confidence(torch.tensor(0.9997), torch.tensor(2.0), s_ref=0.9992)
        tensor(0.9000)
    """
    _check_confidence_inputs("retrieval_confidence", mean_sim, sigma_dtw, s_ref, s_scale,
                             c_max, alpha, beta)
    return _confidence(mean_sim, sigma_dtw, s_ref, s_scale, c_max, alpha, beta)


def _check_confidence_inputs(owner, mean_sim, sigma_dtw, s_ref, s_scale, c_max, alpha, beta):
    check_finite(mean_sim, owner, "mean_sim")
    check_finite(sigma_dtw, owner, "sigma_dtw")
    check_number(s_ref, owner, "s_ref")
    check_number(s_scale, owner, "s_scale", low=0.0, low_open=True)
    check_number(c_max, owner, "c_max", low=0.0)
    check_number(alpha, owner, "alpha")
    check_number(beta, owner, "beta")


def _confidence(mean_sim, sigma_dtw, s_ref, s_scale, c_max, alpha, beta):
    s_tilde = ((mean_sim - s_ref) / s_scale).clamp(-c_max, c_max)
    return alpha * s_tilde - beta * sigma_dtw


def guidance_t0(
    mean_sim: Tensor,
    sigma_dtw: Tensor,
    *,
    s_ref: float,
    s_scale: float = 5e-4,
    c_max: float = 50.0,
    alpha: float = 1.0,
    beta: float = 0.05,
    gamma: float = 2.0,
    t_min: float = 0.3,
) -> Tensor:
    r"""Sampler start time from retrieval confidence.

    .. math::

        \tilde s = \operatorname{clip}\Big(\frac{\bar s - s_{ref}}{s_{scale}}, -c_{max}, c_{max}\Big),
        \quad c = \alpha \tilde s - \beta \sigma_{DTW},
        \quad t_0 = t_{min} + (1 - t_{min})\, \sigma(-\gamma c)

    Args:
        mean_sim (Tensor): ``[...]`` mean similarity :math:`\bar s` of the kept candidates.
        sigma_dtw (Tensor): ``[...]`` std of their DTW inconsistency scores.

    Keyword Args:
        s_ref (float): reference similarity (the paper sets it to :math:`\gamma_{sim}`).
        s_scale (float, optional): similarity scale. Defaults to ``5e-4``.
        c_max (float, optional): clip range. Defaults to ``50``.
        alpha (float, optional): similarity coefficient. Defaults to ``1``.
        beta (float, optional): DTW-dispersion coefficient. Defaults to ``0.05``.
        gamma (float, optional): mapping sharpness. Defaults to ``2``.
        t_min (float, optional): strongest-guidance start time. Defaults to ``0.3``.

    Returns:
        ``[...]`` start times in ``[t_min, 1]``.

    Raises:
        ValueError: for a NaN/Inf ``mean_sim`` or ``sigma_dtw``, a non-finite parameter,
            ``s_scale <= 0``, ``c_max < 0`` or ``t_min`` outside ``[0, 1]``.

    Examples:
        >>> import torch
        >>> guidance_t0(torch.tensor(0.9992), torch.tensor(0.0), s_ref=0.9992)
        tensor(0.6500)
    """
    _check_confidence_inputs("guidance_t0", mean_sim, sigma_dtw, s_ref, s_scale, c_max,
                             alpha, beta)
    check_number(gamma, "guidance_t0", "gamma")
    check_number(t_min, "guidance_t0", "t_min", low=0.0, high=1.0)
    confidence = _confidence(mean_sim, sigma_dtw, s_ref, s_scale, c_max, alpha, beta)
    return _t0(confidence, gamma, t_min)


def _t0(confidence: Tensor, gamma: float, t_min: float) -> Tensor:
    return t_min + (1.0 - t_min) * torch.sigmoid(-gamma * confidence)


def _t0_of_number(mean_sim: float, s_ref: float, s_scale: float, c_max: float, alpha: float,
                  gamma: float, t_min: float) -> float:
    """:func:`guidance_t0` of one number without DTW spread, in double precision (for a
    bound: a few tensor ops cost ~100x more than this on a one-row decision)."""
    z = gamma * alpha * min(max((mean_sim - s_ref) / s_scale, -c_max), c_max)
    # sigmoid(-z) without overflow
    sig = 1.0 / (1.0 + math.exp(z)) if z <= 0 else math.exp(-z) / (1.0 + math.exp(-z))
    return t_min + (1.0 - t_min) * sig


def prior_init(prior: Tensor, noise: Tensor, t0: Tensor | float) -> Tensor:
    r"""Intermediate flow state :math:`x_{t_0} = (1 - t_0)\, a_{elite} + t_0\, \epsilon`.

    Args:
        prior (Tensor): ``[B, ...]`` elite prior (normalised action space).
        noise (Tensor): ``[B, ...]`` Gaussian noise, same shape as ``prior``.
        t0 (Tensor or float): scalar or ``[B]`` start times, broadcast per batch element.

    Returns:
        ``[B, ...]`` the initial state.

    Raises:
        ValueError: for mismatched shapes, a NaN/Inf value in ``prior``, ``noise`` or
            ``t0``, or a ``t0`` outside ``[0, 1]``.

    Examples:
        >>> import torch
        >>> prior_init(torch.ones(2, 3), torch.zeros(2, 3), torch.tensor([0.25, 1.0]))
        tensor([[0.7500, 0.7500, 0.7500],
                [0.0000, 0.0000, 0.0000]])
    """
    if prior.shape != noise.shape:
        raise ValueError(
            f"prior_init: prior and noise must share a shape, got {tuple(prior.shape)} "
            f"and {tuple(noise.shape)}."
        )
    check_finite(prior, "prior_init", "prior")
    check_finite(noise, "prior_init", "noise")
    t0 = torch.as_tensor(t0, dtype=prior.dtype, device=prior.device)
    check_finite(t0, "prior_init", "t0")
    if bool(((t0 < 0) | (t0 > 1)).any()):
        raise ValueError(
            f"prior_init: t0 must lie in [0, 1], got min {t0.min().item()!r}, max "
            f"{t0.max().item()!r}."
        )
    t0 = t0.reshape(*t0.shape, *([1] * (prior.ndim - t0.ndim)))
    return (1.0 - t0) * prior + t0 * noise
