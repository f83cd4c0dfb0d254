"""The pairwise progress critic as a progress estimator of the success memory."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rts_torchrl.critic.model import PairwiseProgressCritic
from rts_torchrl.keys import IMAGE_KEY

__all__ = ["CriticProgress"]


class CriticProgress:
    """A :class:`PairwiseProgressCritic` as a :class:`~rts_torchrl.memory.ProgressEstimator`.

    ``deltas(frames)`` receives the frames at the ``M + 1`` evaluation times
    :math:`\\tau_0 .. \\tau_M` and returns the ``M`` interval changes
    :math:`c_m = \\Phi(o_{\\tau_{m-1}}, o_{\\tau_m}, l)`; each frame is encoded once.

    Frame format: a sequence with one entry per evaluation time, each a mapping
    ``{camera: uint8 [3, H, W]}`` (a dict, or a TensorDict such as an env's
    ``td["observation", "image"]``) holding at least the critic's cameras; or, for a
    single-camera critic, a bare ``[3, H, W]`` tensor. Already stacked frames also work: a
    ``[M + 1, 3, H, W]`` tensor or a ``{camera: [M + 1, 3, H, W]}`` mapping. This is what
    :func:`~rts_torchrl.memory.calibrate_episode` and
    :meth:`~rts_torchrl.memory.SuccessMemory.commit` pass on when the progress signal is the
    per-decision list of frames (or a stacked tensor of them).

    Args:
        critic (PairwiseProgressCritic): the trained critic (put in eval mode, no gradients).

    Keyword Args:
        instruction (str, optional): the task instruction; ``None`` uses the first one.
        batch_size (int, optional): frames encoded per forward pass. Defaults to ``256``.
        signal_key (NestedKey, optional): the entry recorded as the signal (the image
            sub-TensorDict). Defaults to :attr:`signal_key`, ``("observation", "image")``.

    Examples:
        >>> import torch
        >>> from rts_torchrl.critic import PairwiseProgressCriticConfig
        >>> from rts_torchrl.memory import calibrate_episode
        >>> critic = PairwiseProgressCritic(PairwiseProgressCriticConfig(image_size=(32, 32),
        ...                                 channels=8, feature_dim=8, hidden_dim=16))
        >>> frames = [torch.zeros(3, 32, 32, dtype=torch.uint8)] * 5  # nothing moves
        >>> cal = calibrate_episode(frames, 4, estimator=CriticProgress(critic), interval=2)
        >>> cal.steps.tolist(), cal.progress.tolist(), cal.accepted
        ([0, 2, 4], [0.0, 0.0, 0.0], False)
        >>> CriticProgress(critic).signal_key, CriticProgress(critic).cameras
        (('observation', 'image'), ('top',))
    """

    #: the tensordict entry a deployment records, per decision, as this estimator's signal
    signal_key = IMAGE_KEY

    def __init__(
        self,
        critic: PairwiseProgressCritic,
        *,
        instruction: str | None = None,
        batch_size: int = 256,
        signal_key=None,
    ) -> None:
        if not isinstance(critic, PairwiseProgressCritic):
            raise TypeError(
                f"CriticProgress: critic must be a PairwiseProgressCritic, got {type(critic).__name__}."
            )
        if batch_size < 1:
            raise ValueError(f"CriticProgress: batch_size must be >= 1, got {batch_size}.")
        self.critic = critic.eval().requires_grad_(False)
        self.instruction = instruction
        if instruction is not None:
            critic.instruction_ids(instruction, 1)  # unknown instructions fail here, not later
        self.batch_size = int(batch_size)
        if signal_key is not None:
            self.signal_key = signal_key

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras the critic looks at (an env must render them)."""
        return tuple(self.critic.config.cameras)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **kwargs) -> CriticProgress:
        """``CriticProgress(PairwiseProgressCritic.load(path), **kwargs)``."""
        return cls(PairwiseProgressCritic.load(path), **kwargs)

    def _stack(self, frames: Any) -> dict[str, Tensor]:
        cams = self.critic.config.cameras
        if isinstance(frames, Tensor):
            if frames.ndim != 4:
                raise ValueError(
                    f"CriticProgress: a stacked frame tensor must be [M + 1, 3, H, W], got {tuple(frames.shape)}."
                )
            return self.critic.views(frames)
        if isinstance(frames, Mapping) or hasattr(frames, "batch_size"):
            return self.critic.views(frames)
        frames = list(frames)
        if not frames:
            raise ValueError("CriticProgress: got no frames; need one per evaluation time.")
        if isinstance(frames[0], Tensor):
            return self.critic.views(torch.stack([torch.as_tensor(f) for f in frames]))
        out = {}
        for cam in cams:
            try:
                out[cam] = torch.stack([torch.as_tensor(f[cam]) for f in frames])
            except (KeyError, TypeError):
                raise KeyError(
                    f"CriticProgress: every frame must be a mapping holding camera {cam!r} (the "
                    f"critic's cameras are {cams}), or a [3, H, W] tensor for a one-camera critic."
                ) from None
        return self.critic.views(out)

    @torch.no_grad()
    def deltas(self, signal: Any) -> Tensor:
        views = self._stack(signal)
        n = next(iter(views.values())).shape[0]
        if n < 1:
            raise ValueError("CriticProgress: got no frames; need one per evaluation time.")
        feats = torch.cat([
            self.critic.encode({c: v[i : i + self.batch_size] for c, v in views.items()})
            for i in range(0, n, self.batch_size)
        ])
        if n == 1:
            return feats.new_zeros(0)
        ids = self.critic.instruction_ids(self.instruction, n - 1)
        return self.critic.score(feats[:-1], feats[1:], ids).clamp(-100.0, 100.0)
