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
    chunk_size: int
    action_dim: int
    num_steps: int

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
