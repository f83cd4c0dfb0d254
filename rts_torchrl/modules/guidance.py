"""Confidence-adaptive guidance strength (the sampler start time t0)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.functional._checks import check_finite, check_number
from rts_torchrl.functional._masked import masked_mean, masked_std
from rts_torchrl.functional.guidance import _confidence, _t0, _t0_of_number
from rts_torchrl.keys import (
    CAND_MASK_KEY,
    CONFIDENCE_KEY,
    DTW_R_KEY,
    HAS_PRIOR_KEY,
    SIMS_KEY,
    T0_KEY,
)
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["AdaptiveGuidance"]


class AdaptiveGuidance(KeyedModule):
    r"""Maps retrieval confidence to the sampler start time :math:`t_0`.

    :math:`\bar s` is the mean similarity and :math:`\sigma_{DTW}` the (population) std of
    the inconsistency scores of the kept candidates; :math:`c = \alpha \tilde s - \beta
    \sigma_{DTW}`, :math:`t_0 = t_{min} + (1 - t_{min}) \sigma(-\gamma c)`. With
    ``fixed_t0`` every decision with a prior uses that value instead. Without a prior
    :math:`t_0 = 1` (the base sampler).

    Keyword Args:
        s_ref (float): reference similarity (usually :math:`\gamma_{sim}`).
        s_scale, c_max, alpha, beta, gamma, t_min (float): see
            :func:`~rts_torchrl.functional.guidance_t0`.
        fixed_t0 (float, optional): constant start time (the fixed-:math:`t_0` ablation).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = AdaptiveGuidance(s_ref=0.9)
        >>> td = TensorDict({("rts", "sims"): torch.tensor([[0.9, 0.9]]),
        ...                  ("rts", "cand_mask"): torch.tensor([[True, True]]),
        ...                  ("rts", "dtw_r"): torch.zeros(1, 2),
        ...                  ("rts", "has_prior"): torch.tensor([True])}, [1])
        >>> g(td)["rts", "t0"]
        tensor([0.6500])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`AdaptiveGuidance`.

        Attributes:
            sims, cand_mask, dtw_r, has_prior: read.
            confidence, t0: written, ``[B]``.
        """

        sims: NestedKey = SIMS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY
        dtw_r: NestedKey = DTW_R_KEY
        has_prior: NestedKey = HAS_PRIOR_KEY
        confidence: NestedKey = CONFIDENCE_KEY
        t0: NestedKey = T0_KEY

    _in = ("sims", "cand_mask", "has_prior")
    _out = ("confidence", "t0")

    def __init__(
        self,
        *,
        s_ref: float,
        s_scale: float = 5e-4,
        c_max: float = 50.0,
        alpha: float = 1.0,
        beta: float = 0.05,
        gamma: float = 2.0,
        t_min: float = 0.3,
        fixed_t0: float | None = None,
    ) -> None:
        owner = "AdaptiveGuidance"
        if fixed_t0 is not None:
            check_number(fixed_t0, owner, "fixed_t0", low=0.0, high=1.0)
        for name, value in (("s_ref", s_ref), ("alpha", alpha), ("beta", beta), ("gamma", gamma)):
            check_number(value, owner, name)
        check_number(s_scale, owner, "s_scale", low=0.0, low_open=True)
        check_number(c_max, owner, "c_max", low=0.0)
        check_number(t_min, owner, "t_min", low=0.0, high=1.0)
        self.params = dict(s_ref=float(s_ref), s_scale=float(s_scale), c_max=float(c_max),
                           alpha=float(alpha), beta=float(beta), gamma=float(gamma),
                           t_min=float(t_min))
        self.fixed_t0 = fixed_t0
        super().__init__()

    def t0_floor(self, tensordict: TensorDictBase) -> torch.Tensor:
        r"""``[B]`` a lower bound of the ``t0`` :meth:`forward` will write for the candidates
        in ``tensordict`` (``sims``, ``cand_mask``), whichever of them a later filter keeps
        (the DTW filter only drops candidates) and whatever their DTW spread.

        ``fixed_t0`` where it is set; otherwise the schedule at the highest kept similarity
        (raised by a float slack that covers the rounding of a mean) and no spread: with
        :math:`\alpha, \beta, \gamma \ge 0`, :math:`t_0` falls with the mean similarity and
        rises with :math:`\sigma_{DTW}` (``t_min`` when a coefficient is negative). A margin
        of ``1e-6`` below the bound covers the rounding of the sigmoid.
        :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` uses it to drop, before the
        DTW filter, decisions whose start time cannot save an Euler step under its
        :class:`~rts_torchrl.modules.PolicyAgreementGate`. A subclass that computes ``t0``
        differently gets zeros (no bound) unless it overrides this method.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> td = TensorDict({("rts", "sims"): torch.tensor([[0.9, 0.95]]),
            ...                  ("rts", "cand_mask"): torch.tensor([[True, False]])}, [1])
            >>> AdaptiveGuidance(s_ref=0.9, fixed_t0=0.95).t0_floor(td)
            tensor([0.9500])
            >>> g = AdaptiveGuidance(s_ref=0.9)
            >>> bool(g.t0_floor(td) <= g(td.set(("rts", "has_prior"), torch.tensor([True])))["rts", "t0"])
            True
        """
        if type(self).forward is not AdaptiveGuidance.forward:
            return tensordict.get(self.tensor_keys.sims).new_zeros(tensordict.shape[:1])
        return self._schedule_floor(tensordict)

    #: how far below its value a one-row floor computed in double precision is placed, on
    #: top of the 1e-6 margin: covers rounding the value to the similarities' float type
    ROUNDING_MARGIN = 1e-7

    def _schedule_floor(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:meth:`t0_floor` of this class's schedule, for subclasses that build on it."""
        sims = tensordict.get(self.tensor_keys.sims)
        mask = tensordict.get(self.tensor_keys.cand_mask)
        if sims.ndim == 2 and sims.shape[0] == 1 and sims.device.type == "cpu":
            floor = self._one_row_floor(sims.tolist()[0], mask.tolist()[0],
                                        torch.finfo(sims.dtype).eps)
            if floor is not None:
                return sims.new_tensor([floor])
        kept = mask.any(-1)  # rows without a kept candidate get no prior: t0 = 1
        p = self.params
        if self.fixed_t0 is not None:
            floor = torch.full_like(sims[..., 0], self.fixed_t0)
        elif min(p["alpha"], p["beta"], p["gamma"]) < 0:
            floor = torch.full_like(sims[..., 0], p["t_min"])
        else:
            top = torch.where(mask, sims, torch.full_like(sims, float("-inf"))).amax(-1)
            top = torch.where(kept, top, torch.zeros_like(top))  # no -inf into the slack
            # a mean of at most K kept values exceeds their maximum by a few ulps at most
            slack = 4 * (sims.shape[-1] + 1) * torch.finfo(sims.dtype).eps * (1 + top.abs())
            confidence = _confidence(top + slack, torch.zeros_like(top), p["s_ref"], p["s_scale"],
                                     p["c_max"], p["alpha"], 0.0)
            floor = (_t0(confidence, p["gamma"], p["t_min"]) - 1e-6).clamp_min(p["t_min"])
        return torch.where(kept, floor, torch.ones_like(floor))

    def _one_row_floor(self, sims: list[float], kept: list[bool], eps: float) -> float | None:
        """The schedule's floor of one decision in Python numbers (one RtS decision's
        candidates: the ~10 tensor ops of the batched path cost ~50 us, this ~2 us), or
        ``None`` for a non-finite kept similarity (the batched path then runs). The same
        values where they are constants (``fixed_t0``, ``t_min``, 1 without a kept candidate);
        on the schedule, the same bound computed in double precision,
        :attr:`ROUNDING_MARGIN` lower."""
        kept_sims = [s for s, keep in zip(sims, kept) if keep]
        if not kept_sims:
            return 1.0
        if not all(map(math.isfinite, kept_sims)):
            return None  # a NaN anywhere (max would skip one after the first value)
        top = max(kept_sims)
        p = self.params
        if self.fixed_t0 is not None:
            return float(self.fixed_t0)
        if min(p["alpha"], p["beta"], p["gamma"]) < 0:
            return p["t_min"]
        slack = 4 * (len(sims) + 1) * eps * (1 + abs(top))
        t0 = _t0_of_number(top + slack, p["s_ref"], p["s_scale"], p["c_max"], p["alpha"],
                           p["gamma"], p["t_min"])
        return max(t0 - 1e-6 - self.ROUNDING_MARGIN, p["t_min"])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sims = tensordict.get(self.tensor_keys.sims)
        mask = tensordict.get(self.tensor_keys.cand_mask)
        has = tensordict.get(self.tensor_keys.has_prior)
        r = tensordict.get(self.tensor_keys.dtw_r, None)
        if r is None:
            r = torch.zeros_like(sims)
        else:
            check_finite(r, "AdaptiveGuidance", f"dtw_r at {self.tensor_keys.dtw_r}",
                         where=mask, where_name="cand_mask")
        check_finite(sims, "AdaptiveGuidance", f"sims at {self.tensor_keys.sims}", where=mask,
                     where_name="cand_mask")
        mean_sim = masked_mean(sims, mask)
        sigma = masked_std(r, mask)
        # the parameters were checked on construction and the inputs just above: the
        # functional guidance_t0 / retrieval_confidence would check them again
        p = self.params
        confidence = _confidence(mean_sim, sigma, p["s_ref"], p["s_scale"], p["c_max"],
                                 p["alpha"], p["beta"])
        if self.fixed_t0 is not None:
            t0 = torch.full_like(mean_sim, self.fixed_t0)
        else:
            t0 = _t0(confidence, p["gamma"], p["t_min"])
        t0 = torch.where(has, t0, torch.ones_like(t0))
        tensordict.set(self.tensor_keys.confidence, torch.where(has, confidence, torch.zeros_like(confidence)))
        tensordict.set(self.tensor_keys.t0, t0)
        return tensordict
