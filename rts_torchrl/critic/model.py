"""A VLAC-style pairwise progress critic.

:class:`PairwiseProgressCritic` looks at two frames of an episode and the instruction and
predicts the signed progress change :math:`c \\in [-100, 100]` between them (paper, Sec. 3.1
and App. A; VLAC, Zhai et al. 2025). It is trained on successful demonstrations with the
labels of :func:`~rts_torchrl.functional.vlac_pair_labels` (see
:mod:`rts_torchrl.critic.training`). :class:`~rts_torchrl.critic.CriticProgress` plugs it
into the success memory: it implements :class:`~rts_torchrl.memory.ProgressEstimator`, so
``SuccessMemory(..., estimator=CriticProgress(critic), interval=Delta)`` calibrates every
committed episode with the critic instead of the environment's stage signal.

Architecture: per camera, a small strided conv encoder whose final feature map is flattened
(the position of the cube and grippers matters) and projected to ``feature_dim``; a head MLP
on ``[f_a, f_b, f_b - f_a, instruction embedding]`` gives a score ``g(a, b)``, and

.. math::

    c(o_a, o_b) = 100 \\tanh\\big(g(o_a, o_b) - g(o_b, o_a)\\big)

so the critic is antisymmetric by construction, like the labels: a reversed pair gets
exactly the negative change and a static pair (identical frames) exactly ``0``.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from rts_torchrl.policies.base import load_module_checkpoint

__all__ = ["PairwiseProgressCriticConfig", "PairwiseProgressCritic"]


@dataclass
class PairwiseProgressCriticConfig:
    """Configuration of :class:`PairwiseProgressCritic`; ``__post_init__`` names any bad field.

    Args:
        cameras (tuple of str): cameras the critic looks at, in order. Defaults to ``("top",)``.
        image_size (tuple of int): ``(H, W)`` of the input frames (the env's resolution).
            Defaults to ``(96, 128)``.
        downsample (tuple of int): per-camera average-pooling factor applied inside the
            critic before its encoder (one per camera; ``()`` means ``1`` for all).
        channels (int): width of the conv encoders. Defaults to ``32``.
        feature_dim (int): per-camera feature size. Defaults to ``64``.
        hidden_dim (int): head MLP width. Defaults to ``256``.
        instructions (tuple of str): known instructions (one embedding each); empty means a
            single, instruction-agnostic embedding.

    Examples:
        >>> PairwiseProgressCriticConfig(cameras=("top", "right_wrist"), downsample=(1, 2)).grids
        ((6, 8), (3, 4))
        >>> PairwiseProgressCriticConfig(image_size=(90, 128))
        Traceback (most recent call last):
        ...
        ValueError: PairwiseProgressCriticConfig.image_size / downsample: camera 'top' sees (90, 128) / 1, which must be multiples of 16 (four stride-2 convs).
    """

    cameras: tuple[str, ...] = ("top",)
    image_size: tuple[int, int] = (96, 128)
    downsample: tuple[int, ...] = ()
    channels: int = 32
    feature_dim: int = 64
    hidden_dim: int = 256
    instructions: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(int(x) for x in self.image_size)
        self.downsample = tuple(int(x) for x in self.downsample) or (1,) * len(self.cameras)
        self.instructions = tuple(self.instructions)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(
                f"PairwiseProgressCriticConfig.cameras must name distinct cameras, got {self.cameras!r}."
            )
        if len(self.downsample) != len(self.cameras) or min(self.downsample) < 1:
            raise ValueError(
                f"PairwiseProgressCriticConfig.downsample must hold one factor >= 1 per camera "
                f"({len(self.cameras)}), got {self.downsample!r}."
            )
        if len(self.image_size) != 2:
            raise ValueError(f"PairwiseProgressCriticConfig.image_size must be (H, W), got {self.image_size!r}.")
        for name in ("channels", "feature_dim", "hidden_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PairwiseProgressCriticConfig.{name} must be >= 1, got {getattr(self, name)!r}.")
        h, w = self.image_size
        for cam, d in zip(self.cameras, self.downsample):
            if h % (16 * d) or w % (16 * d):
                raise ValueError(
                    f"PairwiseProgressCriticConfig.image_size / downsample: camera {cam!r} sees "
                    f"{self.image_size} / {d}, which must be multiples of 16 (four stride-2 convs)."
                )

    @property
    def grids(self) -> tuple[tuple[int, int], ...]:
        """Final feature-map size of each camera's encoder."""
        h, w = self.image_size
        return tuple((h // (16 * d), w // (16 * d)) for d in self.downsample)


class _FrameEncoder(nn.Module):
    def __init__(self, channels: int, grid: tuple[int, int], feature_dim: int, downsample: int) -> None:
        super().__init__()
        c = channels
        self.downsample = downsample
        self.conv = nn.Sequential(
            nn.Conv2d(3, c // 2, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(c // 2, c, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GELU(),
        )
        self.proj = nn.Linear(c * grid[0] * grid[1], feature_dim)
        self.norm = nn.LayerNorm(feature_dim)

    def forward(self, image: Tensor) -> Tensor:  # [N, 3, H, W] in [0, 1] -> [N, F]
        if self.downsample > 1:
            image = F.avg_pool2d(image, self.downsample)
        return self.norm(self.proj(self.conv(image - 0.5).flatten(1)))


def _as_float_image(image: Tensor) -> Tensor:
    image = torch.as_tensor(image)
    return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()


class PairwiseProgressCritic(nn.Module):
    """Pairwise progress critic :math:`c = \\Phi(o_a, o_b, l) \\in [-100, 100]`.

    Frames are ``{camera: [N, 3, H, W]}`` mappings (uint8 ``0..255`` or float ``0..1``); a bare
    tensor is accepted when the critic has a single camera.

    Args:
        config (PairwiseProgressCriticConfig): architecture, cameras and instructions.

    Examples:
        >>> import torch
        >>> critic = PairwiseProgressCritic(PairwiseProgressCriticConfig(image_size=(32, 32),
        ...                                 channels=8, feature_dim=8, hidden_dim=16))
        >>> a, b = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32)
        >>> c = critic(a, b)
        >>> c.shape, bool((c + critic(b, a)).abs().max() < 1e-4), critic(a, a).abs().max().item()
        (torch.Size([2]), True, 0.0)
    """

    def __init__(self, config: PairwiseProgressCriticConfig) -> None:
        super().__init__()
        self.config = config
        self.encoders = nn.ModuleDict({
            cam: _FrameEncoder(config.channels, grid, config.feature_dim, d)
            for cam, grid, d in zip(config.cameras, config.grids, config.downsample)
        })
        feat = config.feature_dim * len(config.cameras)
        emb = 16
        self.instruction_emb = nn.Embedding(max(1, len(config.instructions)), emb)
        self.head = nn.Sequential(
            nn.Linear(3 * feat + emb, config.hidden_dim), nn.GELU(),
            nn.Linear(config.hidden_dim, config.hidden_dim), nn.GELU(),
            nn.Linear(config.hidden_dim, 1),
        )
        self.extra: dict[str, Any] = {}

    # ---------------------------------------------------------------- inputs
    def views(self, frames: Tensor | Mapping[str, Tensor]) -> dict[str, Tensor]:
        """``{camera: float [N, 3, H, W]}`` in ``[0, 1]`` for the critic's cameras (checked)."""
        cams = self.config.cameras
        if isinstance(frames, Tensor):
            if len(cams) != 1:
                raise TypeError(
                    f"{type(self).__name__}: this critic looks at cameras {cams}; pass frames as a "
                    "mapping {camera: tensor}, not a bare tensor."
                )
            frames = {cams[0]: frames}
        missing = [c for c in cams if c not in frames.keys()]
        if missing:
            raise KeyError(
                f"{type(self).__name__}: cameras {missing} missing from the frames; the critic "
                f"was trained on {cams}, got {sorted(frames.keys())}."
            )
        views = {}
        for cam in cams:
            img = _as_float_image(frames[cam])
            if img.ndim == 3:
                img = img.unsqueeze(0)
            if img.ndim != 4 or tuple(img.shape[1:]) != (3, *self.config.image_size):
                raise ValueError(
                    f"{type(self).__name__}: camera {cam!r} frames must be [N, 3, "
                    f"{self.config.image_size[0]}, {self.config.image_size[1]}], got {tuple(img.shape)}."
                )
            views[cam] = img
        return views

    def instruction_ids(self, instruction: str | Sequence[str] | Tensor | None, batch: int) -> Tensor:
        """Embedding index of each instruction (``None`` -> index ``0``)."""
        if instruction is None or not self.config.instructions:
            return torch.zeros(batch, dtype=torch.long)
        if isinstance(instruction, Tensor):
            return instruction.long().expand(batch) if instruction.ndim == 0 else instruction.long()
        if isinstance(instruction, str):
            instruction = [instruction] * batch
        ids = []
        for text in instruction:
            if text not in self.config.instructions:
                raise ValueError(
                    f"{type(self).__name__}: unknown instruction {text!r}; known: "
                    f"{list(self.config.instructions)}."
                )
            ids.append(self.config.instructions.index(text))
        return torch.tensor(ids, dtype=torch.long)

    # --------------------------------------------------------------- forward
    def encode(self, frames: Tensor | Mapping[str, Tensor]) -> Tensor:
        """Per-frame features ``[N, V * feature_dim]`` (computed once per frame)."""
        views = self.views(frames)
        return torch.cat([self.encoders[c](views[c]) for c in self.config.cameras], -1)

    def score(self, first: Tensor, second: Tensor, instruction_ids: Tensor) -> Tensor:
        """Signed change ``[N]`` in ``[-100, 100]`` from features of the two frames."""
        emb = self.instruction_emb(instruction_ids.to(first.device))

        def g(a: Tensor, b: Tensor) -> Tensor:
            return self.head(torch.cat([a, b, b - a, emb], -1)).squeeze(-1)

        return 100.0 * torch.tanh(g(first, second) - g(second, first))

    def forward(
        self,
        first: Tensor | Mapping[str, Tensor],
        second: Tensor | Mapping[str, Tensor],
        instruction: str | Sequence[str] | Tensor | None = None,
    ) -> Tensor:
        fa, fb = self.encode(first), self.encode(second)
        if fa.shape != fb.shape:
            raise ValueError(
                f"{type(self).__name__}: first and second hold different numbers of frames "
                f"({fa.shape[0]} vs {fb.shape[0]})."
            )
        return self.score(fa, fb, self.instruction_ids(instruction, fa.shape[0]))

    # ------------------------------------------------------------ checkpoints
    CHECKPOINT_FORMAT = "rts_torchrl.PairwiseProgressCritic/1"

    def checkpoint(self, extra: dict | None = None) -> dict:
        """A plain dict (tensors, numbers, strings) that ``torch.load(weights_only=True)`` reads."""
        cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.config).items()}
        return {"format": self.CHECKPOINT_FORMAT, "config": cfg,
                "state_dict": self.state_dict(), "extra": extra or {}}

    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Writes the checkpoint atomically (temporary file, then rename)."""
        from rts_torchrl._io import atomic_write_bytes

        buffer = io.BytesIO()
        torch.save(self.checkpoint(extra), buffer)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> PairwiseProgressCritic:
        """Loads a checkpoint with ``torch.load(weights_only=True)``; malformed files fail clearly.

        Raises:
            ValueError: not a critic checkpoint (or not weights-only loadable, e.g. a pickled
                object), missing entries, a bad configuration, or tensors whose names or shapes
                do not match the stored configuration. Nothing is loaded in that case.
        """
        return load_module_checkpoint(cls, path, PairwiseProgressCriticConfig)
