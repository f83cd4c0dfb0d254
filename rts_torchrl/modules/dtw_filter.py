"""DTW trajectory-consistency filtering of retrieved candidates."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rts_torchrl.functional._checks import check_number
from rts_torchrl.functional.dtw import consistency_filter
from rts_torchrl.keys import CAND_ACTIONS_KEY, CAND_MASK_KEY, DTW_R_KEY
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["DTWConsistencyFilter"]


class DTWConsistencyFilter(KeyedModule):
    r"""Removes candidates whose chunk deviates from the dominant successful pattern.

    :math:`d_{ij} = \mathrm{DTW}(a_i, a_j)` on normalised actions,
    :math:`r_i = \mathrm{median}_{j \ne i} d_{ij}`; a candidate is removed when
    :math:`r_i > \mathrm{median}(r) + \kappa\,\mathrm{MAD}(r)` (nothing is removed with
    fewer than 3 candidates). The gate mask is narrowed in place and ``r`` is written.

    Keyword Args:
        kappa (float, optional): outlier multiplier. Defaults to ``2.0``.
        action_transform (callable, optional): maps ``[..., H, A]`` environment actions to
            the policy's normalised space before DTW. Defaults to identity.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> chunks = torch.zeros(1, 5, 4, 1)
        >>> chunks[0, :, :, 0] = torch.tensor([0.0, 0.1, -0.1, 0.05, 3.0]).unsqueeze(-1)
        >>> td = TensorDict({("rts", "cand_actions"): chunks,
        ...                  ("rts", "cand_mask"): torch.ones(1, 5, dtype=torch.bool)}, [1])
        >>> DTWConsistencyFilter()(td)["rts", "cand_mask"]
        tensor([[ True,  True,  True,  True, False]])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`DTWConsistencyFilter`.

        Attributes:
            cand_actions: candidate chunks ``[B, K, H, A]``.
            cand_mask: candidate mask ``[B, K]`` (read, then narrowed).
            dtw_r: inconsistency scores ``[B, K]``.
        """

        cand_actions: NestedKey = CAND_ACTIONS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY
        dtw_r: NestedKey = DTW_R_KEY

    _in = ("cand_actions", "cand_mask")
    _out = ("cand_mask", "dtw_r")

    def __init__(
        self,
        *,
        kappa: float = 2.0,
        action_transform: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        check_number(kappa, "DTWConsistencyFilter", "kappa", low=0.0)
        self.kappa = float(kappa)
        self.action_transform = action_transform
        super().__init__()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(self.tensor_keys.cand_actions)
        mask = tensordict.get(self.tensor_keys.cand_mask)
        if self.action_transform is not None:
            actions = self.action_transform(actions)
        if mask.any():
            r, keep = consistency_filter(actions, mask, self.kappa)
        else:
            r = actions.new_zeros(mask.shape)
            keep = mask
        tensordict.set(self.tensor_keys.dtw_r, r)
        tensordict.set(self.tensor_keys.cand_mask, keep)
        return tensordict
