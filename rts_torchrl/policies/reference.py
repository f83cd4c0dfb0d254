"""A small visuomotor flow / diffusion action-chunk policy (the reference frozen "VLA").

Architecture (pi0-shaped, scaled to a CPU): a convolutional encoder per camera (shared
weights) whose final feature map is exposed as patch tokens; a state token and an
instruction token; a transformer "action expert" whose ``H`` chunk tokens attend to those
context tokens and predict the flow velocity (or the diffusion noise).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from rts_torchrl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY
from rts_torchrl.policies.base import GenerativePolicy, load_module_checkpoint

__all__ = ["ReferenceVLAConfig", "ReferenceVLA"]


@dataclass
class ReferenceVLAConfig:
    """Configuration of :class:`ReferenceVLA`; ``__post_init__`` names any bad field.

    Examples:
        >>> ReferenceVLAConfig(cameras=("top",), chunk_size=8).token_grid
        (6, 8)
        >>> ReferenceVLAConfig(kind="gan")
        Traceback (most recent call last):
        ...
        ValueError: ReferenceVLAConfig.kind must be 'flow' or 'diffusion', got 'gan'.
    """

    cameras: tuple[str, ...] = ("top",)
    image_size: tuple[int, int] = (96, 128)
    state_dim: int = 14
    action_dim: int = 14
    chunk_size: int = 50
    kind: Literal["flow", "diffusion"] = "flow"
    num_steps: int = 10
    num_train_timesteps: int = 100
    #: diffusion noise schedule: ``"linear"`` betas 1e-4..0.02 (the first checkpoints') or
    #: ``"squaredcos_cap_v2"`` (the cosine schedule Diffusion Policy uses; with 100 timesteps
    #: the linear one keeps 37 % of the signal at the last timestep, so sampling from pure
    #: noise starts off the training distribution)
    beta_schedule: Literal["linear", "squaredcos_cap_v2"] = "linear"
    channels: int = 32
    d_model: int = 128
    num_layers: int = 2
    num_heads: int = 4
    instructions: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.kind not in ("flow", "diffusion"):
            raise ValueError(f"ReferenceVLAConfig.kind must be 'flow' or 'diffusion', got {self.kind!r}.")
        if self.beta_schedule not in ("linear", "squaredcos_cap_v2"):
            raise ValueError("ReferenceVLAConfig.beta_schedule must be 'linear' or "
                             f"'squaredcos_cap_v2', got {self.beta_schedule!r}.")
        if not self.cameras:
            raise ValueError("ReferenceVLAConfig.cameras must name at least one camera.")
        for name in ("state_dim", "action_dim", "chunk_size", "num_steps", "num_train_timesteps",
                     "channels", "d_model", "num_layers", "num_heads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ReferenceVLAConfig.{name} must be >= 1, got {getattr(self, name)!r}.")
        h, w = self.image_size
        if h % 16 or w % 16:
            raise ValueError(
                f"ReferenceVLAConfig.image_size must be multiples of 16 (four stride-2 convs), got {self.image_size}."
            )
        if self.d_model % self.num_heads:
            raise ValueError(
                f"ReferenceVLAConfig.d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})."
            )
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(self.image_size)
        self.instructions = tuple(self.instructions)

    @property
    def token_grid(self) -> tuple[int, int]:
        return self.image_size[0] // 16, self.image_size[1] // 16


def _time_embedding(t: Tensor, dim: int) -> Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half)
    angles = 1000.0 * t.unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], -1)


def _betas(schedule: str, steps: int) -> Tensor:
    r"""The diffusion betas of ``schedule`` (diffusers' ``linear`` with 1e-4..0.02, or
    ``squaredcos_cap_v2``: :math:`\bar\alpha(s) = \cos^2(\frac{s + 0.008}{1.008}\frac{\pi}{2})`,
    :math:`\beta_i = \min(1 - \bar\alpha(\frac{i + 1}{T}) / \bar\alpha(\frac{i}{T}), 0.999)`)."""
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, steps)
    s = torch.arange(steps + 1, dtype=torch.float64) / steps
    abar = torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return (1 - abar[1:] / abar[:-1]).clamp(max=0.999).float()


class _PatchEncoder(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, channels, 3, stride=2, padding=1),
        )

    def forward(self, image: Tensor) -> Tensor:  # [N, 3, H, W] -> [N, h, w, C]
        return self.net(image).permute(0, 2, 3, 1)


class ReferenceVLA(GenerativePolicy):
    """The reference frozen policy: patch-token encoder + transformer action expert.

    Args:
        config (ReferenceVLAConfig): architecture and action/state sizes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = ReferenceVLAConfig(cameras=("top",), image_size=(32, 32), state_dim=3,
        ...                          action_dim=2, chunk_size=4, d_model=32, num_heads=2)
        >>> policy = ReferenceVLA(cfg)
        >>> td = TensorDict({("observation", "image", "top"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(2, 3)}, batch_size=[2])
        >>> cond = policy.encode(td)
        >>> cond["tokens"].shape, policy.velocity(torch.zeros(2, 4, 2), torch.ones(2), cond).shape
        (torch.Size([2, 1, 2, 2, 32]), torch.Size([2, 4, 2]))
        >>> policy.token_shape
        (1, 2, 2, 32)
    """

    def __init__(self, config: ReferenceVLAConfig) -> None:
        super().__init__()
        self.config = config
        self.kind = config.kind
        self.chunk_size, self.action_dim = config.chunk_size, config.action_dim
        self.num_steps = config.num_steps
        self.cameras, self.image_size = config.cameras, config.image_size
        self.observation_keys = tuple((*IMAGE_KEY, c) for c in config.cameras) + (STATE_KEY,)
        d = config.d_model
        gh, gw = config.token_grid
        self.encoder = _PatchEncoder(config.channels)
        self.patch_proj = nn.Linear(config.channels, d)
        self.patch_pos = nn.Parameter(torch.randn(len(config.cameras), gh * gw, d) * 0.02)
        self.state_proj = nn.Linear(config.state_dim, d)
        self.instruction_emb = nn.Embedding(max(1, len(config.instructions)), d)
        self.action_in = nn.Linear(config.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(config.chunk_size, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        layer = nn.TransformerDecoderLayer(d, config.num_heads, 4 * d, dropout=0.0,
                                           batch_first=True, norm_first=True)
        self.expert = nn.TransformerDecoder(layer, config.num_layers)
        self.action_out = nn.Linear(d, config.action_dim)
        for name, size in (("action", config.action_dim), ("state", config.state_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))
        self.register_buffer("_alphas_cumprod", torch.cumprod(
            1.0 - _betas(config.beta_schedule, config.num_train_timesteps), 0))

    @property
    def token_shape(self) -> tuple[int, int, int, int]:
        """``(views, h, w, channels)`` of :meth:`encode`'s ``"tokens"``: one view per camera,
        the encoder's ``image_size / 16`` grid, ``config.channels`` channels."""
        gh, gw = self.config.token_grid
        return len(self.config.cameras), gh, gw, self.config.channels

    # ------------------------------------------------------------ statistics
    def set_normalization(self, *, action_mean, action_std, state_mean, state_std) -> None:
        """Stores dataset statistics (kept in the checkpoint with the weights)."""
        for name, value in (("action_mean", action_mean), ("action_std", action_std),
                            ("state_mean", state_mean), ("state_std", state_std)):
            value = torch.as_tensor(value, dtype=torch.float32)
            buf = getattr(self, name)
            if value.shape != buf.shape:
                raise ValueError(f"ReferenceVLA.set_normalization: {name} must have shape {tuple(buf.shape)}, got {tuple(value.shape)}.")
            if name.endswith("std"):
                value = value.clamp_min(1e-3)
            buf.copy_(value)

    def normalize(self, actions: Tensor) -> Tensor:
        return (actions - self.action_mean) / self.action_std

    def unnormalize(self, x: Tensor) -> Tensor:
        return x * self.action_std + self.action_mean

    @property
    def alphas_cumprod(self) -> Tensor:
        return self._alphas_cumprod

    # --------------------------------------------------------------- encoder
    def _images(self, tensordict: TensorDictBase) -> Tensor:
        images = tensordict.get(IMAGE_KEY)
        views = []
        for cam in self.config.cameras:
            if cam not in images.keys():
                raise KeyError(
                    f"ReferenceVLA: camera {cam!r} missing from {IMAGE_KEY}; the policy was built "
                    f"for cameras {self.config.cameras}, got {sorted(images.keys())}."
                )
            img = images.get(cam)
            img = img.float() / 255.0 if img.dtype == torch.uint8 else img.float()
            views.append(img)
        return torch.stack(views, 1)  # [B, V, 3, H, W]

    def instruction_ids(self, tensordict: TensorDictBase) -> Tensor:
        batch = tensordict.shape[0]
        if not self.config.instructions or INSTRUCTION_KEY not in tensordict.keys():
            return torch.zeros(batch, dtype=torch.long)
        text = tensordict.get(INSTRUCTION_KEY)
        if not isinstance(text, (str, list)):
            text = text.tolist() if hasattr(text, "tolist") else getattr(text, "data", text)
        if isinstance(text, str):
            text = [text] * batch
        ids = []
        for t in text:
            if t not in self.config.instructions:
                raise ValueError(
                    f"ReferenceVLA: unknown instruction {t!r}; known: {list(self.config.instructions)}."
                )
            ids.append(self.config.instructions.index(t))
        return torch.tensor(ids, dtype=torch.long)

    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = self._images(tensordict)
        b, v = images.shape[:2]
        tokens = self.encoder(images.flatten(0, 1))  # [B*V, h, w, C]
        gh, gw, c = tokens.shape[1:]
        tokens = tokens.reshape(b, v, gh, gw, c)
        ctx = self.patch_proj(tokens.reshape(b, v, gh * gw, c)) + self.patch_pos
        state = tensordict.get(STATE_KEY).float()
        state_tok = self.state_proj((state - self.state_mean) / self.state_std).unsqueeze(1)
        instr_tok = self.instruction_emb(self.instruction_ids(tensordict)).unsqueeze(1)
        context = torch.cat([ctx.reshape(b, v * gh * gw, -1), state_tok, instr_tok], 1)
        return TensorDict({"tokens": tokens, "context": context}, batch_size=[b])

    # ---------------------------------------------------------- action expert
    def _expert(self, x: Tensor, time: Tensor, cond: TensorDictBase) -> Tensor:
        h = self.action_in(x) + self.action_pos
        h = h + self.time_mlp(_time_embedding(time.to(h.dtype), h.shape[-1])).unsqueeze(1)
        return self.action_out(self.expert(h, cond.get("context")))

    def velocity(self, x: Tensor, t: Tensor, cond: TensorDictBase) -> Tensor:
        if self.kind != "flow":
            return super().velocity(x, t, cond)
        return self._expert(x, t, cond)

    def denoise(self, x: Tensor, n: Tensor, cond: TensorDictBase) -> Tensor:
        if self.kind != "diffusion":
            return super().denoise(x, n, cond)
        return self._expert(x, n.to(x.dtype) / self.config.num_train_timesteps, cond)

    # -------------------------------------------------------------- training
    def loss(
        self,
        tensordict: TensorDictBase,
        actions: Tensor,
        pad_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Flow-matching (or epsilon-prediction) loss on environment-space chunks ``[B, H, A]``.

        Flow: :math:`x_t = (1 - t) x_0 + t \\epsilon`, target velocity :math:`\\epsilon - x_0`
        (``t = 1`` noise). Padded chunk steps (``pad_mask`` ``[B, H]`` True) are left out.
        """
        cond = self.encode(tensordict)
        x0 = self.normalize(actions)
        noise = torch.randn(x0.shape, generator=generator)
        if self.kind == "flow":
            t = torch.rand(x0.shape[0], generator=generator)
            xt = (1 - t)[:, None, None] * x0 + t[:, None, None] * noise
            err = (self.velocity(xt, t, cond) - (noise - x0)).pow(2)
        else:
            n = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), generator=generator)
            ab = self.alphas_cumprod[n][:, None, None]
            xn = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
            err = (self.denoise(xn, n, cond) - noise).pow(2)
        if pad_mask is None:
            return err.mean()
        keep = (~pad_mask).unsqueeze(-1).to(err.dtype)
        return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp_min(1.0)

    # ------------------------------------------------------------ checkpoints
    CHECKPOINT_FORMAT = "rts_torchrl.ReferenceVLA/1"

    def checkpoint(self, extra: dict | None = None) -> dict:
        """A plain dict (tensors, numbers, strings) that ``torch.load(weights_only=True)`` reads."""
        cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.config).items()}
        return {"format": self.CHECKPOINT_FORMAT, "config": cfg,
                "state_dict": self.state_dict(), "extra": extra or {}}

    def save(self, path, extra: dict | None = None) -> None:
        """Writes the checkpoint atomically (temporary file, then rename)."""
        from rts_torchrl._io import atomic_write_bytes

        buffer = io.BytesIO()
        torch.save(self.checkpoint(extra), buffer)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path) -> ReferenceVLA:
        """Loads a checkpoint with ``torch.load(weights_only=True)``; malformed files fail clearly.

        Raises:
            ValueError: not a ReferenceVLA checkpoint, missing entries, or tensors whose shapes
                do not match the stored configuration. Nothing is loaded in that case.
        """
        return load_module_checkpoint(cls, path, ReferenceVLAConfig)
