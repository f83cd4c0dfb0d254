"""Retrieval key from the frozen encoder's visual patch tokens."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.functional._modes import kept_state
from rts_torchrl.functional.retrieval import project_keys, projection_matrix
from rts_torchrl.keys import KEY_KEY, TOKENS_KEY
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["RetrievalKeyEncoder"]


class RetrievalKeyEncoder(KeyedModule):
    """Patch-token grid -> 2x2 average pool -> flatten -> concatenate views -> L2 norm.

    The frozen policy's visual encoder is reused (no separate retrieval encoder): its
    spatial patch tokens ``[*B, V, h, w, C]`` (``V`` views) are pooled per view with a
    2x2 average (odd edges average the cells that exist), flattened, concatenated across
    views and L2-normalised into the key ``[*B, V * ceil(h/2) * ceil(w/2) * C]``.

    With ``dim``, that key is then mapped to a compact key of ``dim`` values by a fixed
    random projection with orthonormal rows (:func:`~rts_torchrl.functional.projection_matrix`,
    drawn from ``seed``) and renormalised: cosine similarities are kept up to
    about ``1/sqrt(dim)`` and a memory entry's key takes ``dim`` floats instead of ``D``
    (docs/retrieval.md measures recall and the deployment effect). The matrix depends only
    on ``(D, dim, seed)``: a memory written with it can be reopened and queried by any
    process that uses the same three numbers.

    Keyword Args:
        pool (int, optional): pooling window. Defaults to ``2``.
        dim (int, optional): size of the compact key; ``None`` keeps the pooled key.
            Defaults to ``None``.
        seed (int, optional): seed of the projection. Defaults to ``0``.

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
        >>> compact = RetrievalKeyEncoder(dim=2)
        >>> compact(TensorDict({("rts", "tokens"): tokens}, batch_size=[1]))["rts", "key"].shape
        torch.Size([1, 2])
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

    def __init__(self, *, pool: int = 2, dim: int | None = None, seed: int = 0) -> None:
        if pool < 1:
            raise ValueError(f"RetrievalKeyEncoder: pool must be >= 1, got {pool}.")
        if dim is not None and int(dim) < 1:
            raise ValueError(f"RetrievalKeyEncoder: dim must be >= 1 (or None), got {dim}.")
        self.pool = pool
        self.dim = None if dim is None else int(dim)
        self.seed = int(seed)
        super().__init__()
        self._projection: torch.Tensor | None = None

    def _project(self, keys: torch.Tensor) -> torch.Tensor:
        if self.dim is None:
            return keys
        full = keys.shape[-1]
        if self.dim > full:
            raise ValueError(
                f"RetrievalKeyEncoder: dim={self.dim} is larger than the pooled key "
                f"({full} values); use dim <= {full} or dim=None."
            )
        if self._projection is None or self._projection.shape[-1] != full:
            # kept across decisions, which run under inference mode
            with kept_state():
                self._projection = projection_matrix(full, self.dim, self.seed)
        return project_keys(keys, self._projection)

    @staticmethod
    def key_dim(token_shape: Sequence[int], *, pool: int = 2, dim: int | None = None) -> int:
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
            dim (int, optional): the encoder's compact key size; when given it is the
                answer. Defaults to ``None``.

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
        full = views * math.ceil(h / pool) * math.ceil(w / pool) * c
        if dim is None:
            return full
        if not 1 <= int(dim) <= full:
            raise ValueError(
                f"RetrievalKeyEncoder.key_dim: dim must be in [1, {full}] for these tokens, "
                f"got {dim!r}."
            )
        return int(dim)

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
        return self._project(torch.nn.functional.normalize(feats, dim=-1))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens = tensordict.get(self.tensor_keys.tokens)
        tensordict.set(self.tensor_keys.key, self.encode(tokens))
        return tensordict
