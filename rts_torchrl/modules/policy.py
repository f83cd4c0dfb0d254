"""RetrieveThenSteerPolicy: the frozen policy steered by its own success memory."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.keys import (
    ACTION_CHUNK_KEY,
    CAND_MASK_KEY,
    CONFIDENCE_KEY,
    HAS_PRIOR_KEY,
    NOISE_KEY,
    PRIOR_KEY,
    T0_KEY,
    TOKENS_KEY,
)
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules._keys import KeyedModule
from rts_torchrl.modules.aggregator import ActionLayout, EliteAggregator
from rts_torchrl.modules.dtw_filter import DTWConsistencyFilter
from rts_torchrl.modules.guidance import AdaptiveGuidance
from rts_torchrl.modules.key_encoder import RetrievalKeyEncoder
from rts_torchrl.modules.retriever import SuccessRetriever
from rts_torchrl.modules.samplers import Sampler, make_sampler
from rts_torchrl.policies.base import GenerativePolicy, freeze

__all__ = ["RetrieveThenSteerPolicy"]


class RetrieveThenSteerPolicy(KeyedModule):
    """Retrieve-then-Steer around a frozen generative policy.

    Per decision: ``policy.encode`` (once) -> :class:`RetrievalKeyEncoder` ->
    :class:`SuccessRetriever` -> :class:`DTWConsistencyFilter` (optional) ->
    :class:`EliteAggregator` -> :class:`AdaptiveGuidance` -> sampler, which writes the chunk
    at ``("vla_action", "chunk")`` ``[*B, H, A]`` (environment action space). All
    intermediate results land under ``"rts"``. The policy is frozen on construction and its
    parameters are never touched. With an empty memory, or when nothing passes the gates,
    the chunk is exactly the base sampler's for the same noise.

    Wrap it in :class:`~torchrl.modules.MultiStepActorWrapper` to execute chunks.

    Args:
        policy (GenerativePolicy): the frozen policy.
        memory (SuccessMemory): the success memory.

    Keyword Args:
        layout (ActionLayout, optional): action layout. Defaults to all-euclidean.
        sampler (str or Sampler, optional): sampler or its registry name. Defaults to the
            prior-guided sampler of the policy's kind.
        k (int, optional): retrieval size ``K``. Defaults to ``10``.
        gamma_sim (float, optional): similarity gate. Defaults to ``-1`` (open).
        tau (float, optional): aggregation temperature. Defaults to ``0.05``.
        use_dtw (bool, optional): run the DTW consistency filter. Defaults to ``True``.
        kappa (float, optional): DTW outlier multiplier. Defaults to ``2.0``.
        guidance (AdaptiveGuidance, optional): confidence schedule. Defaults to
            ``AdaptiveGuidance(s_ref=gamma_sim)``; with the open default gate
            (``gamma_sim=-1``) every retrieval then saturates the confidence (t0 = t_min), so
            set ``gamma_sim`` / ``s_ref`` / ``s_scale`` from
            :func:`~rts_torchrl.memory.calibrate_similarity` for real use.
        task (str or int, optional): retrieve only this task's entries.
        generator (torch.Generator, optional): source of the initial noise when the input
            carries none at ``("rts", "noise")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import FlowMatchingPolicy
        >>> from rts_torchrl.memory import SuccessMemory
        >>> from rts_torchrl.policies import FlowMatchingPolicyAdapter
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = FlowMatchingPolicy(torch.nn.Linear(3 + 4 + 1, 4), action_dim=4)
        >>> frozen = FlowMatchingPolicyAdapter(actor, chunk_size=2, action_dim=2)
        >>> memory = SuccessMemory(key_dim=3, horizon=2, action_dim=2)
        >>> rts = RetrieveThenSteerPolicy(frozen, memory)
        >>> td = TensorDict(observation=torch.randn(3), batch_size=[])
        >>> td = rts(td)
        >>> td["vla_action", "chunk"].shape, td["rts", "t0"]
        (torch.Size([2, 2]), tensor(1.))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`RetrieveThenSteerPolicy`.

        Attributes:
            action_chunk: output chunk. Defaults to ``("vla_action", "chunk")``.
            noise: optional initial noise (normalised space). Defaults to ``("rts", "noise")``.
            tokens, prior, has_prior, t0, confidence, cand_mask: RtS entries.
        """

        action_chunk: NestedKey = ACTION_CHUNK_KEY
        noise: NestedKey = NOISE_KEY
        tokens: NestedKey = TOKENS_KEY
        prior: NestedKey = PRIOR_KEY
        has_prior: NestedKey = HAS_PRIOR_KEY
        t0: NestedKey = T0_KEY
        confidence: NestedKey = CONFIDENCE_KEY
        cand_mask: NestedKey = CAND_MASK_KEY

    _in = ()
    _out = ("action_chunk", "has_prior", "t0")

    def __init__(
        self,
        policy: GenerativePolicy,
        memory: SuccessMemory,
        *,
        layout: ActionLayout | None = None,
        sampler: str | Sampler | None = None,
        k: int = 10,
        gamma_sim: float = -1.0,
        tau: float = 0.05,
        use_dtw: bool = True,
        kappa: float = 2.0,
        guidance: AdaptiveGuidance | None = None,
        task: str | int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if not isinstance(policy, GenerativePolicy):
            raise TypeError(
                "RetrieveThenSteerPolicy: policy must implement GenerativePolicy (encode / "
                f"velocity or denoise / normalize), got {type(policy).__name__}. Wrap TorchRL "
                "actors with FlowMatchingPolicyAdapter or DiffusionActorAdapter."
            )
        if memory.horizon != policy.chunk_size or memory.action_dim != policy.action_dim:
            raise ValueError(
                f"RetrieveThenSteerPolicy: the memory stores [H={memory.horizon}, "
                f"A={memory.action_dim}] chunks but the policy samples [H={policy.chunk_size}, "
                f"A={policy.action_dim}]."
            )
        super().__init__()
        self.policy = freeze(policy)
        self.memory = memory
        if sampler is None:
            sampler = "prior_guided_flow" if policy.kind == "flow" else "prior_guided_ddim"
        if isinstance(sampler, str):
            sampler = make_sampler(sampler, kind=policy.kind)
        sampler._check(policy)
        self.sampler = sampler
        self.key_encoder = RetrievalKeyEncoder()
        self.retriever = SuccessRetriever(memory, k=k, gamma_sim=gamma_sim, task=task)
        self.consistency_filter = (
            DTWConsistencyFilter(kappa=kappa, action_transform=policy.normalize) if use_dtw else None
        )
        self.aggregator = EliteAggregator(layout or ActionLayout(policy.action_dim), tau=tau)
        self.guidance = guidance if guidance is not None else AdaptiveGuidance(s_ref=gamma_sim)
        self.generator = generator
        self._observation_keys = list(getattr(policy, "observation_keys", ()))
        self._refresh_keys()

    def _refresh_keys(self) -> None:
        super()._refresh_keys()
        # what this module reads: the frozen policy's observation keys
        self.in_keys = list(getattr(self, "_observation_keys", []))

    @torch.no_grad()
    def retrieval_key(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The retrieval key ``[*B, D]`` of an observation, without sampling anything.

        For :class:`~rts_torchrl.envs.SuccessMemoryWriter` under
        :class:`~torchrl.modules.MultiStepActorWrapper`, which does not pass the key on.
        """
        td = tensordict.copy()
        unbatched = td.batch_dims == 0
        if unbatched:
            td = td.unsqueeze(0)
        td.set(self.tensor_keys.tokens, self.policy.encode(td).get("tokens"))
        key = self.key_encoder(td).get(self.key_encoder.tensor_keys.key)
        return key.squeeze(0) if unbatched else key

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if td.batch_dims != 1:
            raise ValueError(
                f"{type(self).__name__}: expected an unbatched or 1-D batched tensordict, got "
                f"batch_size={tuple(tensordict.batch_size)}. Flatten the batch first."
            )
        policy = self.policy
        cond = policy.encode(td)
        td.set(self.tensor_keys.tokens, cond.get("tokens"))
        self.key_encoder(td)
        batch = td.shape[0]
        shape = (batch, policy.chunk_size, policy.action_dim)
        if self.sampler.uses_prior and len(self.memory) > 0:
            self.retriever(td)
            if self.consistency_filter is not None:
                self.consistency_filter(td)
            self.aggregator(td)
            self.guidance(td)
            prior = policy.normalize(td.get(self.tensor_keys.prior))
            has_prior = td.get(self.tensor_keys.has_prior)
            t0 = td.get(self.tensor_keys.t0)
        else:
            key = td.get(self.key_encoder.tensor_keys.key)
            prior = key.new_zeros(shape)
            has_prior = torch.zeros(batch, dtype=torch.bool, device=key.device)
            t0 = key.new_ones(batch)
            td.set(self.tensor_keys.prior, prior)
            td.set(self.tensor_keys.has_prior, has_prior)
            td.set(self.tensor_keys.t0, t0)
        noise = td.get(self.tensor_keys.noise, None)
        if noise is None:
            key = td.get(self.key_encoder.tensor_keys.key)
            noise = torch.randn(shape, generator=self.generator, dtype=key.dtype)
        elif tuple(noise.shape) != shape:
            raise ValueError(
                f"{type(self).__name__}: noise at {self.tensor_keys.noise} must have shape "
                f"{shape}, got {tuple(noise.shape)}."
            )
        x = self.sampler(policy, cond, noise, prior=prior, t0=t0, has_prior=has_prior)
        td.set(self.tensor_keys.action_chunk, policy.unnormalize(x))
        if unbatched:
            tensordict.update(td.squeeze(0))
        return tensordict
