"""Retrieval key from the frozen encoder's visual patch tokens."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.keys import KEY_KEY, TOKENS_KEY
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["RetrievalKeyEncoder"]


class RetrievalKeyEncoder(KeyedModule):
    """Patch-token grid -> 2x2 average pool -> flatten -> concatenate views -> L2 norm.

    The frozen policy's visual encoder is reused (no separate retrieval encoder): its
    spatial patch tokens ``[*B, V, h, w, C]`` (``V`` views) are pooled per view with a
    2x2 average (odd edges average the cells that exist), flattened, concatenated across
    views and L2-normalised into the key ``[*B, V * ceil(h/2) * ceil(w/2) * C]``.

    Keyword Args:
        pool (int, optional): pooling window. Defaults to ``2``.

    Size a memory for a policy's tokens with :meth:`key_dim`, without knowing the pooling.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> enc = RetrievalKeyEncoder()
        >>> tokens = torch.arange(16.0).reshape(1, 1, 4, 4, 1)  # one view, 4x4 grid, C=1
        >>> td = enc(TensorDict({("rts", "tokens"): tokens}, batch_size=[1]))
        >>> pooled = torch.tensor([2.5, 4.5, 10.5, 12.5])
        >>> torch.allclose(td["rts", "key"][0], pooled / pooled.norm())
        True
        >>> RetrievalKeyEncoder.key_dim(tokens.shape)
        4
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`RetrievalKeyEncoder`.

        Attributes:
            tokens: patch tokens ``[*B, V, h, w, C]``. Defaults to ``("rts", "tokens")``.
            key: output retrieval key. Defaults to ``("rts", "key")``.
        """

        tokens: NestedKey = TOKENS_KEY
        key: NestedKey = KEY_KEY

    _in = ("tokens",)
    _out = ("key",)

    def __init__(self, *, pool: int = 2) -> None:
        if pool < 1:
            raise ValueError(f"RetrievalKeyEncoder: pool must be >= 1, got {pool}.")
        self.pool = pool
        super().__init__()

    @staticmethod
    def key_dim(token_shape: Sequence[int], *, pool: int = 2) -> int:
        """Size ``D`` of the key of tokens shaped ``(views, h, w, channels)``.

        ``D = views * ceil(h / pool) * ceil(w / pool) * channels``, the size :meth:`encode`
        gives (average pooling with ``ceil_mode``), so a :class:`~rts_torchrl.memory.SuccessMemory`
        can be sized from a policy's token grid alone.

        Args:
            token_shape (sequence of int): ``(V, h, w, C)``; a longer shape (with batch
                dimensions in front, e.g. ``tokens.shape``) uses its last four sizes.

        Keyword Args:
            pool (int, optional): the encoder's pooling window. Defaults to ``2`` (the
                default encoder).

        Raises:
            ValueError: for fewer than four sizes, a size below 1 or ``pool < 1``.

        Examples:
            >>> RetrievalKeyEncoder.key_dim((2, 7, 7, 16))  # 2 views of a 7x7 grid -> 2 x 4 x 4 x 16
            512
            >>> RetrievalKeyEncoder.key_dim((1, 1, 1, 3))   # a one-token "grid"
            3
        """
        shape = tuple(int(s) for s in token_shape)
        if len(shape) < 4 or min(shape[-4:]) < 1:
            raise ValueError(
                "RetrievalKeyEncoder.key_dim: token_shape must end in (views, h, w, channels) "
                f"sizes >= 1, got {tuple(token_shape)!r}."
            )
        if int(pool) < 1:
            raise ValueError(f"RetrievalKeyEncoder.key_dim: pool must be >= 1, got {pool!r}.")
        views, h, w, c = shape[-4:]
        return views * math.ceil(h / pool) * math.ceil(w / pool) * c

    def encode(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[*B, V, h, w, C]`` tokens -> ``[*B, D]`` unit keys."""
        if tokens.ndim < 4:
            raise ValueError(
                "RetrievalKeyEncoder: tokens must be [*B, V, h, w, C], got shape "
                f"{tuple(tokens.shape)}."
            )
        *batch, views, h, w, c = tokens.shape
        grid = tokens.reshape(-1, h, w, c).permute(0, 3, 1, 2)
        if self.pool > 1:
            grid = torch.nn.functional.avg_pool2d(grid, self.pool, ceil_mode=True)
        feats = grid.permute(0, 2, 3, 1).reshape(*batch, -1)
        return torch.nn.functional.normalize(feats, dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens = tensordict.get(self.tensor_keys.tokens)
        tensordict.set(self.tensor_keys.key, self.encode(tokens))
        return tensordict
