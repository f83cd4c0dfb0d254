"""The frozen generative-policy interface RtS steers, and freezing helpers.

A policy exposes, separately: :meth:`encode` (conditioning and visual patch tokens,
computed once per decision), :meth:`velocity` (flow) or :meth:`denoise` (diffusion),
``chunk_size``, ``action_dim``, ``num_steps`` and :meth:`normalize` / :meth:`unnormalize`.
Time follows the paper: ``t = 1`` is noise, ``t = 0`` is data.
"""

from __future__ import annotations

import hashlib
from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

__all__ = ["GenerativePolicy", "freeze", "parameter_hash"]


class GenerativePolicy(nn.Module):
    """Base class of frozen flow / diffusion action-chunk policies.

    Subclasses set ``kind`` (``"flow"`` or ``"diffusion"``), ``chunk_size``,
    ``action_dim`` and ``num_steps`` and implement :meth:`encode` and :meth:`velocity`
    (flow) or :meth:`denoise` plus the ``alphas_cumprod`` schedule (diffusion).

    ``encode(td)`` returns a TensorDict with the batch size of ``td`` holding whatever the
    velocity / denoise step needs, and ``"tokens"``: the visual patch tokens
    ``[B, V, h, w, C]`` the retrieval key is pooled from.
    """

    kind: Literal["flow", "diffusion"] = "flow"
    #: tensordict keys :meth:`encode` reads (declared as the RtS policy's ``in_keys``)
    observation_keys: tuple = ()
    #: cameras the policy reads (``("observation", "image", <camera>)``): what the env renders
    cameras: tuple[str, ...] = ()
    #: ``(H, W)`` of those images; ``None`` when the policy reads no image
    image_size: tuple[int, int] | None = None
    chunk_size: int
    action_dim: int
    num_steps: int

    @property
    def token_shape(self) -> tuple[int, int, int, int]:
        """``(views, h, w, channels)`` of the ``"tokens"`` :meth:`encode` returns (per sample).

        What a retrieval-key encoder needs to size a memory without running the policy
        (``RetrievalKeyEncoder.key_dim(policy.token_shape)``). Subclasses whose token grid is
        fixed by their configuration override it.
        """
        raise NotImplementedError(
            f"{type(self).__name__} does not declare its token shape; encode one observation and "
            "read cond['tokens'].shape[1:], or give the memory's key_dim explicitly."
        )

    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def velocity(self, x: Tensor, t: Tensor, cond: TensorDictBase) -> Tensor:
        """Flow velocity :math:`v_\\theta(x_t, t, z)` with :math:`dx/dt = v`, ``t`` of shape ``[B]``."""
        raise NotImplementedError(f"{type(self).__name__} is not a flow-matching policy.")

    def denoise(self, x: Tensor, n: Tensor, cond: TensorDictBase) -> Tensor:
        """Predicted noise :math:`\\epsilon_\\theta(x_n, n, z)` at integer timesteps ``n [B]``."""
        raise NotImplementedError(f"{type(self).__name__} is not a diffusion policy.")

    @property
    def alphas_cumprod(self) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} is not a diffusion policy.")

    def normalize(self, actions: Tensor) -> Tensor:
        """Environment actions -> the policy's normalised action space."""
        return actions

    def unnormalize(self, x: Tensor) -> Tensor:
        """Normalised actions -> environment actions."""
        return x


def freeze(module: nn.Module) -> nn.Module:
    """Puts ``module`` in eval mode with every parameter's ``requires_grad`` off."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def parameter_hash(module: nn.Module) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of all parameters and buffers.

    Examples:
        >>> import torch
        >>> lin = torch.nn.Linear(2, 2)
        >>> h = parameter_hash(lin)
        >>> with torch.no_grad():
        ...     lin.weight[0, 0] += 1
        >>> h == parameter_hash(lin)
        False
    """
    digest = hashlib.sha256()
    for name, tensor in list(module.named_parameters()) + list(module.named_buffers()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        flat = t.reshape(-1)  # a 0-d tensor cannot be viewed as bytes
        digest.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return digest.hexdigest()


def load_module_checkpoint(cls, path, config_cls, *, name: str | None = None):
    """Builds ``cls(config)`` from a weights-only checkpoint ``{format, config, state_dict,
    extra}`` written by the module's ``save``; malformed files fail with a clear
    ``ValueError`` and nothing is loaded.

    Checks, in order: ``torch.load(weights_only=True)`` succeeds (a pickled object does not),
    the ``format`` tag is ``cls.CHECKPOINT_FORMAT``, ``config`` and ``state_dict`` are present
    dicts, ``config_cls(**config)`` is valid, and the tensor names and shapes match the module
    that configuration builds.
    """
    import torch

    name = name or f"{cls.__name__}.load"
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(
            f"{name}: {path} is not a loadable weights-only checkpoint ({type(err).__name__}: {err})."
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != cls.CHECKPOINT_FORMAT:
        raise ValueError(f"{name}: {path} is not a {cls.CHECKPOINT_FORMAT} checkpoint.")
    for key in ("config", "state_dict"):
        if key not in ckpt:
            raise ValueError(f"{name}: {path} lacks the {key!r} entry.")
    if not isinstance(ckpt["config"], dict) or not isinstance(ckpt["state_dict"], dict):
        raise ValueError(f"{name}: {path} has a malformed 'config' or 'state_dict' entry.")
    try:
        config = config_cls(**ckpt["config"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: bad configuration in {path}: {err}") from None
    module = cls(config)
    expected = module.state_dict()
    state = ckpt["state_dict"]
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        k for k in set(expected) & set(state)
        if not isinstance(state[k], torch.Tensor) or tuple(expected[k].shape) != tuple(state[k].shape)
    )
    if missing or unexpected or wrong:
        raise ValueError(
            f"{name}: {path} does not match its configuration: missing={missing[:5]}, "
            f"unexpected={unexpected[:5]}, wrong shapes={wrong[:5]}."
        )
    module.load_state_dict(state)
    module.extra = ckpt.get("extra", {})
    return module
