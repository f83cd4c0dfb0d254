"""Component-aware aggregation of kept candidates into the elite prior (App. C)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rts_torchrl.functional import _dtw_kernel as _kernels
from rts_torchrl.functional import softmax_weights
from rts_torchrl.functional._checks import check_finite, check_number
from rts_torchrl.functional.aggregation import _vote
from rts_torchrl.functional.so3 import _karcher_mean
from rts_torchrl.keys import (
    CAND_ACTIONS_KEY,
    CAND_MASK_KEY,
    HAS_PRIOR_KEY,
    PRIOR_KEY,
    SIMS_KEY,
    WEIGHTS_KEY,
)
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["ActionLayout", "EliteAggregator"]


@dataclass
class ActionLayout:
    """Which action dimensions are euclidean, axis-angle rotations, or grippers.

    Dimensions not listed as rotation or gripper are euclidean (weighted mean).

    Args:
        action_dim (int): size of one action.

    Keyword Args:
        rotations (list of int): first index of each 3-D axis-angle block.
        grippers (list of int): gripper dimensions.
        gripper_mode (str): ``"continuous"`` (weighted mean, clipped) or ``"discrete"``
            (weighted vote with nearest-neighbour fallback). Defaults to ``"continuous"``.
        gripper_low, gripper_high (float, optional): clip bounds of continuous grippers.

    Examples:
        >>> layout = ActionLayout(14, grippers=[6, 13])                 # ALOHA joint space
        >>> layout.euclidean
        [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
        >>> ActionLayout(14, rotations=[3, 10], grippers=[6, 13]).euclidean  # EE space
        [0, 1, 2, 7, 8, 9]
    """

    action_dim: int
    rotations: list[int] = field(default_factory=list)
    grippers: list[int] = field(default_factory=list)
    gripper_mode: Literal["continuous", "discrete"] = "continuous"
    gripper_low: float | None = None
    gripper_high: float | None = None

    def __post_init__(self) -> None:
        used: list[int] = []
        for start in self.rotations:
            used += [start, start + 1, start + 2]
        used += list(self.grippers)
        bad = [i for i in used if not 0 <= i < self.action_dim]
        if bad:
            raise ValueError(
                f"ActionLayout: indices {bad} are outside an action of size {self.action_dim}."
            )
        if len(set(used)) != len(used):
            raise ValueError(f"ActionLayout: rotation and gripper dimensions overlap: {used}.")
        for name in ("gripper_low", "gripper_high"):
            if getattr(self, name) is not None:
                check_number(getattr(self, name), "ActionLayout", name)
        if self.gripper_mode not in ("continuous", "discrete"):
            raise ValueError(
                "ActionLayout: gripper_mode must be 'continuous' or 'discrete', got "
                f"{self.gripper_mode!r}."
            )

    @property
    def euclidean(self) -> list[int]:
        special = set(self.grippers)
        for start in self.rotations:
            special |= {start, start + 1, start + 2}
        return [i for i in range(self.action_dim) if i not in special]


class EliteAggregator(KeyedModule):
    r"""Builds :math:`a_{elite}` from the kept candidates with similarity soft weights.

    :math:`w = \mathrm{softmax}((s - \max s) / \tau)` over the kept set; euclidean
    dimensions take :math:`\sum_i w_i a_i`, rotation blocks the weighted geodesic mean on
    SO(3), grippers the rule of the :class:`ActionLayout`. Where no candidate is kept the
    prior is zero and ``has_prior`` is ``False``.

    Float32 input on the CPU is aggregated in one call of the compiled kernel
    (:func:`~rts_torchrl.functional._dtw_kernel.fused_elite_aggregate`, ``csrc/aggregate.cpp``):
    the same weights, sums, Karcher iteration and gripper rule in float, agreeing with the
    torch path to float rounding (sums in candidate order, the C library's ``exp``), not bit
    for bit; other dtypes and devices, autograd, or no compiled kernel run the torch path.

    Args:
        layout (ActionLayout): the action layout.

    Keyword Args:
        tau (float, optional): softmax temperature. Defaults to ``0.05``.
        contested (float, optional): minimum winning share of a discrete gripper vote.
            Defaults to ``0.7``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> agg = EliteAggregator(ActionLayout(1), tau=1.0)
        >>> td = TensorDict({
        ...     ("rts", "cand_actions"): torch.tensor([[[[0.0]], [[1.0]]]]),
        ...     ("rts", "sims"): torch.tensor([[0.9, 0.9]]),
        ...     ("rts", "cand_mask"): torch.tensor([[True, True]]),
        ... }, batch_size=[1])
        >>> agg(td)["rts", "prior"]
        tensor([[[0.5000]]])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`EliteAggregator`.

        Attributes:
            cand_actions: candidate chunks ``[B, K, H, A]``.
            sims: similarities ``[B, K]``.
            cand_mask: kept candidates ``[B, K]``.
            weights: aggregation weights ``[B, K]``.
            prior: elite prior ``[B, H, A]``.
            has_prior: ``[B]``.
        """

        cand_actions: NestedKey = CAND_ACTIONS_KEY
        sims: NestedKey = SIMS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY
        weights: NestedKey = WEIGHTS_KEY
        prior: NestedKey = PRIOR_KEY
        has_prior: NestedKey = HAS_PRIOR_KEY

    _in = ("cand_actions", "sims", "cand_mask")
    _out = ("weights", "prior", "has_prior")

    def __init__(self, layout: ActionLayout, *, tau: float = 0.05, contested: float = 0.7) -> None:
        check_number(tau, "EliteAggregator", "tau", low=0.0, low_open=True)
        check_number(contested, "EliteAggregator", "contested", low=0.0, high=1.0)
        self.layout = layout
        self.tau = float(tau)
        self.contested = float(contested)
        super().__init__()

    def aggregate(self, actions: Tensor, sims: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """``[B, K, H, A]`` candidates -> (``[B, H, A]`` prior, ``[B, K]`` weights).

        Raises:
            ValueError: for a wrong action size, a NaN/Inf candidate action (every
                candidate is read: a zero weight times NaN is NaN) or a NaN/Inf similarity
                of a kept candidate.
        """
        layout = self.layout
        if actions.shape[-1] != layout.action_dim:
            raise ValueError(
                f"EliteAggregator: candidates have action size {actions.shape[-1]}, the layout "
                f"declares {layout.action_dim}."
            )
        fused = _kernels.fused_elite_aggregate(
            actions, sims, mask, self.tau, layout.euclidean, layout.rotations, layout.grippers,
            layout.gripper_mode, self.contested, layout.gripper_low, layout.gripper_high)
        if fused is not None:  # float32 on the CPU: one compiled call
            return fused
        check_finite(actions, "EliteAggregator", "cand_actions",
                     hint="Candidates come from the success memory: a damaged one can serve such rows.")
        w = softmax_weights(sims, mask, self.tau)  # [B, K]
        prior = torch.zeros_like(actions[:, 0])
        eu = layout.euclidean
        if eu:
            prior[..., eu] = torch.einsum("bk,bkhd->bhd", w, actions[..., eu])
        w_h = w.unsqueeze(-2).expand(*actions.shape[:1], actions.shape[2], w.shape[-1])  # [B,H,K]
        if layout.rotations:
            # every rotation block in one batched mean: [B, R, H, K, 3]
            rot = torch.stack([actions[..., s : s + 3].transpose(1, 2) for s in layout.rotations], 1)
            w_r = w_h.unsqueeze(1).expand(rot.shape[:-1])
            # actions are checked above and softmax weights are finite and >= 0
            mean = _karcher_mean(rot, w_r, 1e-6, 100)  # [B, R, H, 3]
            for i, start in enumerate(layout.rotations):
                prior[..., start : start + 3] = mean[:, i]
        if layout.grippers:
            s = torch.where(mask, sims, torch.full_like(sims, float("-inf"))).unsqueeze(-2)
            for g in layout.grippers:
                cmd = actions[..., g].transpose(1, 2)  # [B, H, K]
                prior[..., g] = _vote(
                    cmd,
                    w.unsqueeze(-2),
                    s,
                    self.contested,
                    mode=layout.gripper_mode,
                    low=layout.gripper_low,
                    high=layout.gripper_high,
                )
        has = mask.any(-1)
        prior = torch.where(has[:, None, None], prior, torch.zeros_like(prior))
        return prior, w

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(self.tensor_keys.cand_actions)
        sims = tensordict.get(self.tensor_keys.sims)
        mask = tensordict.get(self.tensor_keys.cand_mask)
        prior, w = self.aggregate(actions, sims, mask)
        tensordict.set(self.tensor_keys.weights, w)
        tensordict.set(self.tensor_keys.prior, prior)
        tensordict.set(self.tensor_keys.has_prior, mask.any(-1))
        return tensordict
