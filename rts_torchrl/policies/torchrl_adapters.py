"""Adapters that expose TorchRL's own generative actors through :class:`GenerativePolicy`."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.modules import DiffusionActor, FlowMatchingPolicy

from rts_torchrl.policies.base import GenerativePolicy, freeze

__all__ = ["FlowMatchingPolicyAdapter", "DiffusionActorAdapter"]


def _check_flat(name: str, flat_dim: int, chunk_size: int, action_dim: int) -> None:
    if flat_dim != chunk_size * action_dim:
        raise ValueError(
            f"{name}: the wrapped actor outputs {flat_dim} values, which is not chunk_size * "
            f"action_dim = {chunk_size} * {action_dim}. Build the actor with "
            f"action_dim={chunk_size * action_dim} or pass matching chunk_size/action_dim."
        )


class FlowMatchingPolicyAdapter(GenerativePolicy):
    """Steers a TorchRL :class:`~torchrl.modules.FlowMatchingPolicy`.

    The actor's flat action of size ``chunk_size * action_dim`` is the flattened chunk.
    TorchRL integrates from noise at ``time = 0`` to data at ``time = 1``
    (``a <- a + v / N``); RtS uses ``t = 1 - time``, so the velocity here is
    :math:`v(x, t) = -v_{torchrl}(x, 1 - t)`. Actions are used as they are (the actor's
    action space is its normalised space) and clipped to the actor's bounds on the way out.
    The observation itself is exposed as a one-token "patch grid", so the retrieval key is
    the normalised observation.

    Args:
        actor (FlowMatchingPolicy): the frozen actor (frozen in place).
        chunk_size (int): ``H``.
        action_dim (int): ``A``.

    Keyword Args:
        token_fn (callable, optional): maps the ``[B, O]`` observation to the ``[B, F]``
            features used as the retrieval token. Defaults to the observation itself.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import FlowMatchingPolicy
        >>> actor = FlowMatchingPolicy(torch.nn.Linear(3 + 4 + 1, 4), action_dim=4)
        >>> policy = FlowMatchingPolicyAdapter(actor, chunk_size=2, action_dim=2)
        >>> cond = policy.encode(TensorDict(observation=torch.zeros(5, 3), batch_size=[5]))
        >>> cond["tokens"].shape
        torch.Size([5, 1, 1, 1, 3])
    """

    kind = "flow"

    def __init__(
        self,
        actor: FlowMatchingPolicy,
        chunk_size: int,
        action_dim: int,
        *,
        token_fn: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        super().__init__()
        self.token_fn = token_fn
        model = actor.module
        _check_flat(type(self).__name__, model.action_dim, chunk_size, action_dim)
        self.actor = freeze(actor)
        self.model = model
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        self.num_steps = int(model.num_steps)
        self.observation_key = actor.in_keys[0]
        self.observation_keys = (self.observation_key,)

    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        feats = obs if self.token_fn is None else self.token_fn(obs)
        return TensorDict(
            {"observation": obs, "tokens": feats[:, None, None, None, :]},
            batch_size=obs.shape[:1],
        )

    def velocity(self, x: Tensor, t: Tensor, cond: TensorDictBase) -> Tensor:
        flat = x.reshape(x.shape[0], -1)
        time = (1.0 - t).to(flat).unsqueeze(-1)
        v = self.model.velocity(cond.get("observation"), flat, time)
        return -v.reshape(x.shape)

    def unnormalize(self, x: Tensor) -> Tensor:
        flat = x.reshape(*x.shape[:-2], -1)
        flat = flat.clamp(self.model.low.to(flat), self.model.high.to(flat))
        return flat.reshape(x.shape)


class DiffusionActorAdapter(GenerativePolicy):
    """Steers a TorchRL :class:`~torchrl.modules.DiffusionActor` (DDPM, epsilon prediction).

    The score network reads ``cat([x_flat, observation, n])``; the actor's linear-beta
    schedule is exposed as ``alphas_cumprod``. As for the flow adapter, the flat action is
    the flattened chunk and the observation is the retrieval token.

    Args:
        actor (DiffusionActor): the frozen actor (frozen in place).
        chunk_size (int): ``H``.
        action_dim (int): ``A``.

    Examples:
        >>> import torch
        >>> from torchrl.modules import DiffusionActor
        >>> actor = DiffusionActor(action_dim=6, obs_dim=3, num_steps=10)
        >>> policy = DiffusionActorAdapter(actor, chunk_size=3, action_dim=2)
        >>> policy.alphas_cumprod.shape, policy.num_steps
        (torch.Size([10]), 10)
    """

    kind = "diffusion"

    def __init__(self, actor: DiffusionActor, chunk_size: int, action_dim: int) -> None:
        super().__init__()
        module = actor.module
        _check_flat(type(self).__name__, module.action_dim, chunk_size, action_dim)
        self.actor = freeze(actor)
        self.ddpm = module
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        self.num_steps = int(module.num_steps)
        self.observation_key = actor.in_keys[0]
        self.observation_keys = (self.observation_key,)

    @property
    def alphas_cumprod(self) -> Tensor:
        return self.ddpm.alphas_cumprod

    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        return TensorDict(
            {"observation": obs, "tokens": obs[:, None, None, None, :]},
            batch_size=obs.shape[:1],
        )

    def denoise(self, x: Tensor, n: Tensor, cond: TensorDictBase) -> Tensor:
        flat = x.reshape(x.shape[0], -1)
        obs = cond.get("observation").to(flat)
        step = torch.as_tensor(n, dtype=flat.dtype, device=flat.device).expand(flat.shape[0])
        eps = self.ddpm.score_network(torch.cat([flat, obs, step.unsqueeze(-1)], dim=-1))
        return eps.reshape(x.shape)
