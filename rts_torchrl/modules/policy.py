"""RetrieveThenSteerPolicy: the frozen policy steered by its own success memory."""

from __future__ import annotations

import contextlib
import dataclasses
import struct
from concurrent.futures import Future, wait
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from rts_torchrl.functional import _dtw_kernel as _kernels
from rts_torchrl.functional._checks import check_finite
from rts_torchrl.functional.evidence import flow_mean_action
from rts_torchrl.keys import (
    ACTION_CHUNK_KEY,
    AGREEMENT_KEY,
    CAND_ACTIONS_KEY,
    CAND_INDEX_KEY,
    CAND_MASK_KEY,
    CONFIDENCE_KEY,
    DTW_R_KEY,
    EVIDENCE_KEY,
    HAS_PRIOR_KEY,
    KEY_KEY,
    MEAN_ACTION_KEY,
    NOISE_KEY,
    PRIOR_KEY,
    SIMS_KEY,
    SOURCE_EPISODES_KEY,
    STEER_KEY,
    T0_KEY,
    TOKENS_KEY,
    WEIGHTS_KEY,
    rename_keys,
)
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules._background import spare_core, submit
from rts_torchrl.modules._keys import KeyedModule
from rts_torchrl.modules.aggregator import ActionLayout, EliteAggregator
from rts_torchrl.modules.dtw_filter import DTWConsistencyFilter
from rts_torchrl.modules.evidence import (
    EvidenceGuidance,
    PolicyAgreementFilter,
    PolicyAgreementGate,
)
from rts_torchrl.modules.guidance import AdaptiveGuidance
from rts_torchrl.modules.key_encoder import RetrievalKeyEncoder
from rts_torchrl.modules.retriever import SuccessRetriever
from rts_torchrl.modules.samplers import (
    DDIMSampler,
    FlowEulerSampler,
    PriorGuidedFlowSampler,
    Sampler,
    make_sampler,
)
from rts_torchrl.policies.base import GenerativePolicy, freeze

__all__ = ["RetrieveThenSteerPolicy"]

#: ``(class, name, method)`` of the shipped stages' methods whose work the one call
#: (:meth:`RetrieveThenSteerPolicy._one_call`) does, as imported: a method patched on its class
#: afterwards (``EliteAggregator.forward = counting``, e.g. to instrument it) makes the
#: decisions run the stages' forwards again
_ONE_CALL_METHODS = tuple(
    (cls, name, getattr(cls, name)) for cls, names in (
        (DTWConsistencyFilter, ("forward",)),
        (AdaptiveGuidance, ("forward", "t0_floor", "_schedule_floor", "_one_row_floor")),
        (EvidenceGuidance, ("forward", "t0_floor", "_schedule_floor", "_one_row_floor",
                            "_floor_of_one", "can_steer",
                            "source_episode_count", "_source_episodes", "_candidate_episodes")),
        (EliteAggregator, ("forward", "aggregate")),
        (PolicyAgreementGate, ("saves_a_step", "saves_a_step_of")),
    ) for name in names)


class RetrieveThenSteerPolicy(KeyedModule):
    """Retrieve-then-Steer around a frozen generative policy.

    Per decision: ``policy.encode`` (once) -> :class:`RetrievalKeyEncoder` ->
    :class:`SuccessRetriever` -> :class:`DTWConsistencyFilter` (optional) ->
    :class:`EliteAggregator` and :class:`AdaptiveGuidance` -> sampler, which writes the chunk
    at ``("vla_action", "chunk")`` ``[*B, H, A]`` (environment action space). All
    intermediate results land under ``"rts"``. The policy is frozen on construction and its
    parameters are never touched. With an empty memory, or when nothing passes the gates,
    the chunk is exactly the base sampler's for the same noise.

    A stage runs only where its result can still reach the chunk, and the chunks are those of
    the full pipeline (see :meth:`_steer`): decisions that cannot get a prior whatever the DTW
    filter keeps (steering switch off, too few source episodes, or a start time that saves no
    Euler step under the agreement gate) skip DTW, guidance and aggregation; the guidance,
    which reads only the candidates, runs before the aggregation, and the aggregation only
    where a prior is kept; with the steering switch off everywhere no retrieval runs.

    Every decision writes the same entries, :attr:`out_keys`: the chunk, ``tokens``, ``key``,
    the candidates (``sims``, ``cand_index``, ``cand_actions``, ``cand_mask``), ``dtw_r``
    (with ``use_dtw``), ``weights``, ``prior``, ``has_prior``, ``confidence`` and ``t0``;
    where no retrieval runs (empty memory, a sampler that uses no prior, or the steering switch
    off) they hold what an empty memory gives (no candidate, ``has_prior = False``,
    ``t0 = 1``), and where a stage is skipped its entries hold their no-prior values (no
    kept candidate, zero ``dtw_r`` / ``weights`` / ``prior`` / ``confidence``). Keys are
    renamed with :meth:`set_keys`, which forwards each rename to every stage that reads or
    writes the entry.

    Bad numbers stop at the door: a NaN/Inf in a floating observation entry the frozen
    policy reads (:attr:`in_keys`: state, float images, ...) or in the given noise raises a
    ``ValueError`` naming the entry, a non-finite retrieval key (the frozen encoder's
    tokens) a ``ValueError``, and a non-finite sampled chunk a ``RuntimeError``; the
    observation and noise are checked before anything is written, the chunk before it is
    written.

    A decision runs under :func:`torch.inference_mode` (the frozen policy's evaluations and
    the pipeline's small ops skip autograd's bookkeeping: ~7% off a decision of the shipped
    policy) on a shallow copy of the input; the written entries go back as ordinary tensors,
    so callers may update them in place, and a decision that raises writes nothing. State a
    stage keeps across decisions is built outside inference mode (the memory's float16 copy,
    the key projection); set :attr:`inference_mode` to ``False`` for a stage of your own
    that keeps tensors and updates them in place later.

    A one-decision batch on the CPU whose stages after retrieval are the shipped classes (no
    subclass, no hook, no method patched on them) runs them in one compiled call,
    :meth:`_one_call` (~150 tensor ops and ~60 tensordict reads and writes fewer, ~1-2 ms of
    a decision): the same candidates, masks, weights, priors and decisions; ``t0``,
    ``confidence`` and ``evidence`` agree with the stages' torch path to float rounding (sums
    in candidate order), not bit for bit. Set :attr:`one_call_steering` to ``False`` for the stages'
    forwards.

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
        agreement_gate (PolicyAgreementGate, optional): keeps only priors close to the frozen
            policy's own mean action (flow samplers only). The mean action comes from the
            velocity at ``t = 1`` on the decision's noise, which the sampler then reuses as
            the base path's first step, so the gate costs no extra evaluation. Defaults to
            ``None`` (the paper's pipeline).
        agreement_filter (PolicyAgreementFilter, optional): drops the candidates far from
            the policy's mean action before DTW and aggregation (flow samplers only, the
            same free mean action). Defaults to ``None``.
        task (str or int, optional): retrieve only this task's entries.
        generator (torch.Generator, optional): source of the initial noise when the input
            carries none at ``("rts", "noise")``.
        key_encoder (RetrievalKeyEncoder, optional): how observations become retrieval keys
            (e.g. ``RetrievalKeyEncoder(dim=256)`` for compact keys); its key size must be the
            memory's ``key_dim``. Defaults to ``RetrievalKeyEncoder()``.
        background_search (bool, optional): with an ``agreement_gate`` or ``agreement_filter``
            (whose first network evaluation comes before retrieval), run the memory search on
            a background thread during that evaluation; without an ``agreement_filter``
            (which reads the evaluation's mean action before DTW) the whole prior goes there
            with it: retrieval, DTW filter, guidance and aggregation, on a copy of the
            decision's tensordict whose entries come back before the gate runs. ``None``
            (default) does so where it pays: the process's cores hold twice torch's
            intra-op threads (e.g. ``torch.set_num_threads(1)`` on two cores; the work runs
            on as many threads as the caller) and the search is large (an approximate index
            in use, or at least :attr:`BACKGROUND_SEARCH_MIN_VALUES` key values to scan: the
            stages' small torch ops take the interpreter lock in turn with the evaluation's,
            so with a small memory nothing is gained); ``False`` never. A retriever with its
            own ``forward`` or with hooks always runs on the calling thread. The candidates,
            and so the chunks, are the same either way. In the background, a stage of your own
            writes the pipeline's entries and entries new to the input; one it overwrites in
            the input stays the input's for the gate and the caller.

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

    A rename reaches the stage that writes the entry:

        >>> _ = rts.set_keys(t0=("steer", "t0"))
        >>> rts.guidance.tensor_keys.t0, rts(td)["steer", "t0"]
        (('steer', 't0'), tensor(1.))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`RetrieveThenSteerPolicy` and of all its stages.

        A rename made with :meth:`RetrieveThenSteerPolicy.set_keys` reaches every stage that
        reads or writes that entry.

        Attributes:
            action_chunk: output chunk ``[*B, H, A]`` (environment action space). Defaults to
                ``("vla_action", "chunk")``.
            noise: optional input, the sampler's initial noise ``[*B, H, A]`` (normalised
                space). Defaults to ``("rts", "noise")``.
            tokens: patch tokens of the frozen encoder. Defaults to ``("rts", "tokens")``.
            key: retrieval key. Defaults to ``("rts", "key")``.
            sims, cand_index, cand_actions, cand_mask: the retrieved candidates (gate, then
                DTW mask). Default to ``("rts", <name>)``.
            dtw_r: DTW inconsistency scores (written with ``use_dtw`` only). Defaults to
                ``("rts", "dtw_r")``.
            weights, prior, has_prior: aggregation. Default to ``("rts", <name>)``.
            confidence, t0: guidance. Default to ``("rts", <name>)``.
            mean_action, agreement: the frozen policy's mean action (written with an
                ``agreement_gate`` or an ``agreement_filter``) and the prior's distance from it
                (with an ``agreement_gate``). Default to ``("rts", <name>)``.
            evidence, source_episodes: written by an
                :class:`~rts_torchrl.modules.EvidenceGuidance` only. Default to
                ``("rts", <name>)``.
            steer: optional per-decision switch ``bool [*B]`` (read), written by the env's
                :class:`~rts_torchrl.envs.SteeringGuard`: ``False`` drops the prior whatever
                the guidance says. Defaults to ``("rts", "steer")``.
            observation, image, state, instruction: the frozen policy's observation keys,
                where its adapter declares them in its own ``tensor_keys`` (``set_keys``
                forwards the rename to it); ``None`` where it does not (the keys it reads are
                then fixed by the adapter, e.g. a ``FlowMatchingPolicy``'s ``in_keys``; see
                :attr:`in_keys`).
        """

        action_chunk: NestedKey = ACTION_CHUNK_KEY
        noise: NestedKey = NOISE_KEY
        tokens: NestedKey = TOKENS_KEY
        key: NestedKey = KEY_KEY
        sims: NestedKey = SIMS_KEY
        cand_index: NestedKey = CAND_INDEX_KEY
        cand_actions: NestedKey = CAND_ACTIONS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY
        dtw_r: NestedKey = DTW_R_KEY
        weights: NestedKey = WEIGHTS_KEY
        prior: NestedKey = PRIOR_KEY
        has_prior: NestedKey = HAS_PRIOR_KEY
        confidence: NestedKey = CONFIDENCE_KEY
        t0: NestedKey = T0_KEY
        mean_action: NestedKey = MEAN_ACTION_KEY
        agreement: NestedKey = AGREEMENT_KEY
        evidence: NestedKey = EVIDENCE_KEY
        source_episodes: NestedKey = SOURCE_EPISODES_KEY
        steer: NestedKey = STEER_KEY
        observation: NestedKey | None = None
        image: NestedKey | None = None
        state: NestedKey | None = None
        instruction: NestedKey | None = None

    #: fields of ``_AcceptedKeys`` that belong to the frozen policy (forwarded to its adapter)
    OBSERVATION_FIELDS = ("observation", "image", "state", "instruction")
    #: smallest exact scan (memory entries x key size) that ``background_search=None`` moves
    #: to the background thread: a thread hand-off costs ~0.2 ms, a cache-cold scan of 1M
    #: float32 values ~0.5 ms (4 MB)
    BACKGROUND_SEARCH_MIN_VALUES = 1 << 20
    #: run each decision under :func:`torch.inference_mode` (its entries still leave as
    #: ordinary tensors); ``False`` runs it under :func:`torch.no_grad` only, for a stage of
    #: your own that keeps tensors it creates during a decision and later updates them in
    #: place outside inference mode (or build those under
    #: ``torch.inference_mode(False), torch.no_grad()``: ``inference_mode(False)`` alone
    #: turns gradient tracking back on)
    inference_mode = True
    #: run the stages after retrieval of a one-decision batch (DTW filter, guidance, the
    #: agreement gate's step rule, aggregation) in one compiled call where each is the
    #: shipped class, unhooked, with the policy's keys (:meth:`_one_call`); ``False``
    #: runs the stages' forwards (the reference the call is tested against)
    one_call_steering = True
    #: while the memory search runs on the background thread (``background_search``) after
    #: the agreement stages' first evaluation, take the base sampler's Euler steps from the
    #: noise (flow policies with :class:`~rts_torchrl.modules.PriorGuidedFlowSampler`): a
    #: decision that ends without a prior (or at ``t0 = 1``) finishes those steps instead of
    #: starting over, bit for bit, so a search it does not use costs it little; one that
    #: steers drops them and loses the step under way when the search ended. So they are
    #: taken where the last decision that searched in the background did not steer
    #: (steering comes in stretches: the memory covers a situation or it does not), and only
    #: while the memory searches its approximate index: that search (faiss) and the DTW kernel
    #: release the GIL, whereas an exact memory's background job is the whole prior, mostly
    #: Python, and the steps' small torch calls contend with it for the GIL (measured slower
    #: than waiting at 5,000 entries). Bit for bit with waiting for a velocity without side
    #: effects (the shipped adapters): a steered decision still evaluates the dropped steps,
    #: so a velocity that draws from the global RNG, counts calls or can raise on one of those
    #: states sees them (an error there is raised, after the search is waited for).
    #: ``False`` always waits for the search
    base_steps_during_search = True
    _in = ()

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
        agreement_gate: PolicyAgreementGate | None = None,
        agreement_filter: PolicyAgreementFilter | None = None,
        task: str | int | None = None,
        generator: torch.Generator | None = None,
        key_encoder: RetrievalKeyEncoder | None = None,
        background_search: bool | None = None,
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
        self.key_encoder = key_encoder if key_encoder is not None else RetrievalKeyEncoder()
        try:
            token_shape = policy.token_shape
        except NotImplementedError:  # adapters that only know it after one encode
            token_shape = None
        if token_shape is not None:
            key_dim = RetrievalKeyEncoder.key_dim(token_shape, pool=self.key_encoder.pool,
                                                  dim=self.key_encoder.dim)
            if key_dim != memory.key_dim:
                raise ValueError(
                    f"RetrieveThenSteerPolicy: the key encoder gives keys of {key_dim} values "
                    f"but the memory stores keys of {memory.key_dim}. Size the memory with "
                    f"RetrievalKeyEncoder.key_dim(policy.token_shape, dim=...) "
                    f"(memory.key_dim in a deployment config).")
        self.retriever = SuccessRetriever(memory, k=k, gamma_sim=gamma_sim, task=task)
        self.consistency_filter = (
            DTWConsistencyFilter(kappa=kappa, action_transform=policy.normalize) if use_dtw else None
        )
        self.aggregator = EliteAggregator(layout or ActionLayout(policy.action_dim), tau=tau)
        self.guidance = guidance if guidance is not None else AdaptiveGuidance(s_ref=gamma_sim)
        for name, stage in (("agreement_gate", agreement_gate),
                            ("agreement_filter", agreement_filter)):
            if stage is not None and not isinstance(sampler, (FlowEulerSampler, DDIMSampler)):
                raise ValueError(
                    f"RetrieveThenSteerPolicy: {name} reads the policy's mean action from the "
                    f"base chain's first evaluation (a flow sampler's first velocity, DDIM's "
                    f"first denoised estimate); the {type(sampler).__name__} sampler has none. "
                    f"Use prior_guided_flow or prior_guided_ddim, or drop the {name}."
                )
        self.agreement_gate = agreement_gate
        self.agreement_filter = agreement_filter
        if background_search is not None and not isinstance(background_search, bool):
            raise ValueError(f"RetrieveThenSteerPolicy: background_search must be None, True or "
                             f"False, got {background_search!r}.")
        self.background_search = background_search
        self._steered_last = False  # the last background-search decision steered
        self.generator = generator
        self._pull_observation_keys()
        self._forward_stage_keys()
        self._refresh_keys()

    # ------------------------------------------------------------------ keys
    def stages(self) -> list[KeyedModule]:
        """The keyed stages in the paper's order (the DTW filter only with ``use_dtw``); a
        decision runs the guidance before the aggregation (see :meth:`_steer`)."""
        return [s for s in (self.key_encoder, self.retriever,
                            getattr(self, "agreement_filter", None), self.consistency_filter,
                            self.aggregator, self.guidance,
                            getattr(self, "agreement_gate", None)) if s is not None]

    def _policy_key_fields(self) -> set[str]:
        """Observation fields the frozen policy's adapter declares in its ``tensor_keys``."""
        keys = getattr(getattr(self, "policy", None), "tensor_keys", None)
        if keys is None or not dataclasses.is_dataclass(keys):
            return set()
        return {f.name for f in dataclasses.fields(keys)} & set(self.OBSERVATION_FIELDS)

    def _pull_observation_keys(self) -> None:
        declared = self._policy_key_fields()
        for name in self.OBSERVATION_FIELDS:
            value = getattr(self.policy.tensor_keys, name) if name in declared else None
            setattr(self._tensor_keys, name, value)

    def _forward_stage_keys(self) -> None:
        """Gives every stage the policy's key for each field it has (TorchRL's
        ``LossModule._forward_value_estimator_keys`` pattern)."""
        for stage in self.stages():
            names = {f.name for f in dataclasses.fields(stage.tensor_keys)}
            stage.set_keys(**{n: getattr(self.tensor_keys, n) for n in names
                              if hasattr(self.tensor_keys, n)})

    def _written_fields(self) -> tuple[str, ...]:
        names = ["action_chunk", "tokens", "key", "sims", "cand_index", "cand_actions",
                 "cand_mask"]
        if getattr(self, "consistency_filter", None) is not None:
            names.append("dtw_r")
        names = (*names, "weights", "prior", "has_prior", "confidence", "t0")
        if isinstance(getattr(self, "guidance", None), EvidenceGuidance):
            names = (*names, "evidence", "source_episodes")
        if getattr(self, "agreement_gate", None) is not None:
            names = (*names, "mean_action", "agreement")
        elif getattr(self, "agreement_filter", None) is not None:
            names = (*names, "mean_action")
        return names

    def _refresh_keys(self) -> None:
        # what this module reads: the frozen policy's observation keys (``noise`` is optional)
        policy = getattr(self, "policy", None)
        self.in_keys = list(getattr(policy, "observation_keys", ()))
        self.out_keys = [getattr(self.tensor_keys, n) for n in self._written_fields()]
        # the input's top level and the sub-tensordicts the entries go to (e.g. "rts"): where
        # the write-back looks for entries a stage of your own adds
        prefixes, listed = {()}, set()
        for key in self.out_keys:
            key = unravel_key(key)
            key = key if isinstance(key, tuple) else (key,)
            listed.add(key)
            prefixes.update(key[:i] for i in range(1, len(key)))
        self._write_prefixes = sorted(prefixes, key=len)
        self._skipped_by_scan = listed | prefixes  # out_keys and the scanned sub-tensordicts

    def set_keys(self, **kwargs) -> RetrieveThenSteerPolicy:
        """Renames tensordict keys here and in every stage (and in the frozen policy's
        adapter for its observation keys), e.g. ``set_keys(t0=("my", "t0"))``.

        ``None`` restores a field's default. After replacing a stage (e.g.
        ``rts.guidance = AdaptiveGuidance(...)``), call ``set_keys()`` to give it the
        policy's keys.

        Raises:
            ValueError: for a name that is not a key of this module, or an observation key
                the frozen policy's adapter does not declare.
        """
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        unknown = [n for n in kwargs if n not in fields]
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.set_keys: {unknown[0]!r} is not one of its keys; "
                f"valid keys are {sorted(fields)}."
            )
        obs = {n: v for n, v in kwargs.items() if n in self.OBSERVATION_FIELDS}
        undeclared = sorted(set(obs) - self._policy_key_fields())
        if undeclared:
            raise ValueError(
                f"{type(self).__name__}.set_keys: the frozen {type(self.policy).__name__} does "
                f"not declare a renameable {undeclared[0]!r} key (it reads "
                f"{list(self.policy.observation_keys)}). Build the policy with the keys you "
                "need (e.g. FlowMatchingPolicy(..., in_keys=[...])) or give its adapter an "
                "_AcceptedKeys / set_keys."
            )
        if obs:
            self.policy.set_keys(**obs)
        rename_keys(self, {n: v for n, v in kwargs.items() if n not in obs})
        self._pull_observation_keys()
        self._forward_stage_keys()
        self._refresh_keys()
        return self

    def _fill_without_retrieval(self, td: TensorDictBase, shape: tuple[int, int, int]) -> None:
        """Writes what the stages write for a decision without a prior (no retrieval run):
        the same entries with the values an empty memory gives."""
        keys = self.tensor_keys
        key = td.get(keys.key)
        batch, k, device = shape[0], self.retriever.k, key.device
        td.set(keys.sims, key.new_full((batch, k), float("-inf")))
        td.set(keys.cand_index, torch.zeros(batch, k, dtype=torch.long, device=device))
        td.set(keys.cand_actions, key.new_zeros(batch, k, *shape[1:]))
        td.set(keys.cand_mask, torch.zeros(batch, k, dtype=torch.bool, device=device))
        self._fill_without_prior(td, shape)

    def _fill_without_prior(self, td: TensorDictBase, shape: tuple[int, int, int]) -> None:
        """Writes what the stages after retrieval write when no candidate is left."""
        keys = self.tensor_keys
        key = td.get(keys.key)
        batch, k, device = shape[0], self.retriever.k, key.device
        if self.consistency_filter is not None:
            td.set(keys.dtw_r, key.new_zeros(batch, k))
        td.set(keys.weights, key.new_zeros(batch, k))
        td.set(keys.prior, key.new_zeros(shape))
        td.set(keys.has_prior, torch.zeros(batch, dtype=torch.bool, device=device))
        td.set(keys.confidence, key.new_zeros(batch))
        td.set(keys.t0, key.new_ones(batch))
        if isinstance(self.guidance, EvidenceGuidance):
            td.set(keys.evidence, key.new_zeros(batch))
            td.set(keys.source_episodes, torch.zeros(batch, dtype=torch.long, device=device))

    def _hopeless(self, td: TensorDictBase, steer: torch.Tensor | None) -> torch.Tensor:
        """``[B]`` bool: rows that get no prior whatever the DTW filter keeps: the steering
        switch is off, no candidate is kept, (with :class:`EvidenceGuidance`) the candidates
        come from fewer than ``min_episodes`` distinct source episodes (a filter that only
        drops candidates cannot raise the count), or (with an agreement gate) the guidance's
        :meth:`~AdaptiveGuidance.t0_floor` already saves no Euler step (the gate never starts
        earlier than the guidance)."""
        mask = td.get(self.tensor_keys.cand_mask)
        if mask.shape[0] == 1 and mask.device.type == "cpu":
            return torch.tensor([self._one_hopeless(td, mask, steer)], device=mask.device)
        hopeless = ~mask.any(-1)
        if steer is not None:
            hopeless = hopeless | ~steer
        if isinstance(self.guidance, EvidenceGuidance):
            hopeless = hopeless | ~self.guidance.can_steer(td)
        gate = self._step_rule()
        if gate is not None and not bool(hopeless.all()):
            hopeless = hopeless | ~gate.saves_a_step(self.guidance.t0_floor(td))
        return hopeless

    def _one_hopeless(self, td: TensorDictBase, mask: torch.Tensor,
                      steer: torch.Tensor | None) -> bool:
        """:meth:`_hopeless` of a one-decision batch in Python numbers (~30 tensor ops
        fewer: ~0.15 ms of a decision), in the same order, each test only where the ones
        before leave the decision open."""
        if not any(mask.tolist()[0]) or (steer is not None and not bool(steer[0])):
            return True
        guidance = self.guidance
        if isinstance(guidance, EvidenceGuidance) and not guidance.can_steer(td).tolist()[0]:
            return True
        gate = self._step_rule()
        if gate is None:
            return False
        floor = guidance.t0_floor(td)
        return not gate.saves_a_step_of(floor.tolist()[0], floor.dtype)

    def _step_rule(self) -> PolicyAgreementGate | None:
        """The agreement gate where its step rule holds before its own scaling of ``t0``
        (``num_steps >= 2``: a start time that saves no step is above 0.5, where the gate's
        start time is never earlier in float arithmetic either), else ``None``."""
        gate = self._modules.get("agreement_gate")  # None or a module (attribute lookup ~2 us)
        if gate is None or gate.num_steps is None or gate.num_steps < 2:
            return None
        return gate

    def _steer(self, td: TensorDictBase, shape: tuple[int, int, int],
               steer: torch.Tensor | None, found: Future | None = None) -> None:
        """Retrieval, candidate filters, guidance and aggregation, each run only where a prior
        can still come out of it (the chunks are those of the full pipeline):

        * rows that are :meth:`_hopeless` after retrieval and the agreement filter lose their
          candidates before the DTW filter; where no row is left, the DTW filter, the guidance
          and the aggregation do not run and the entries take their no-prior values (with
          :class:`EvidenceGuidance`, ``source_episodes`` logs the count before DTW);
        * the guidance reads only the candidates (similarities, DTW scores, source episodes),
          not the prior, so it runs before the aggregation; rows it leaves without a prior,
          or (with an agreement gate) whose ``t0`` saves no Euler step, get no prior, and the
          aggregation runs only where a row keeps one (their ``weights`` and ``prior`` are
          zero, as without candidates).

        ``found``: the retriever's search, already started on the background thread.
        """
        self._retrieve(td, found)
        self._steer_retrieved(td, shape, steer)

    def _retrieve(self, td: TensorDictBase, found: Future | None = None) -> None:
        """Retrieval (``found``: its search, started on the background thread) and the
        agreement filter: the first half of :meth:`_steer`."""
        if found is None:
            self.retriever(td)
        else:
            self.retriever.write(td, found.result())
        if self.agreement_filter is not None:
            self.agreement_filter(td)

    def _steer_retrieved(self, td: TensorDictBase, shape: tuple[int, int, int],
                         steer: torch.Tensor | None) -> None:
        """:meth:`_steer` after retrieval."""
        if self.one_call_steering:
            call = self._one_call(td, shape, steer)
            if call is True or (call is not False and self._write_one_call(td, call)):
                return
        keys = self.tensor_keys
        mask = td.get(keys.cand_mask)
        skipped = None  # (rows dropped before DTW, their source-episode count), for the log
        if bool(mask.any()):
            hopeless = self._hopeless(td, steer)
            if bool(hopeless.any()):
                if isinstance(self.guidance, EvidenceGuidance):
                    skipped = (hopeless, self.guidance.source_episode_count(td))
                mask = mask & ~hopeless.unsqueeze(-1)
                td.set(keys.cand_mask, mask)
        if not bool(mask.any()):
            self._fill_without_prior(td, shape)
        else:
            if self.consistency_filter is not None:
                self.consistency_filter(td)
                mask = td.get(keys.cand_mask)
            td.set(keys.has_prior, mask.any(-1))  # what the aggregation writes
            self.guidance(td)
            has, t0 = td.get(keys.has_prior), td.get(keys.t0)
            rule = self._step_rule()
            if has.shape == (1,) and has.device.type == "cpu":
                # one decision: its step rule in Python numbers (the same float32 arithmetic)
                kept = has.tolist()[0] and (rule is None
                                            or rule.saves_a_step_of(t0.tolist()[0], t0.dtype))
                has, some, every = torch.tensor([kept], device=has.device), kept, kept
            else:
                if rule is not None:
                    has = has & rule.saves_a_step(t0)
                some, every = bool(has.any()), bool(has.all())
            if some:
                self.aggregator(td)
                if not every:
                    keep = has.unsqueeze(-1)
                    weights, prior = td.get(keys.weights), td.get(keys.prior)
                    td.set(keys.weights, torch.where(keep, weights, torch.zeros_like(weights)))
                    td.set(keys.prior, torch.where(keep.unsqueeze(-1), prior,
                                                   torch.zeros_like(prior)))
            else:
                key = td.get(keys.key)
                td.set(keys.weights, key.new_zeros(shape[0], self.retriever.k))
                td.set(keys.prior, key.new_zeros(shape))
            td.set(keys.has_prior, has)
            # the guidance's t0 where a prior is kept (whatever the aggregation wrote), else 1
            td.set(keys.t0, t0 if every else torch.where(has, t0, torch.ones_like(t0)))
        if skipped is not None:
            rows, n = skipped
            td.set(keys.source_episodes, torch.where(rows, n, td.get(keys.source_episodes)))

    def _one_call_stages(self) -> tuple | None:
        """``(DTW filter or None, guidance, aggregator, step rule or None)`` where the stages
        after retrieval are the shipped classes :meth:`_one_call` reproduces (no subclass, no
        hook, no method replaced on the instance or patched on the class, the policy's keys),
        else ``None``. Read from ``_modules`` (an ``nn.Module`` attribute lookup costs
        ~2 us)."""
        for cls, name, method in _ONE_CALL_METHODS:
            if getattr(cls, name) is not method:
                return None  # patched on the shipped class: its stages run
        modules = self._modules
        dtw, guidance, agg = (modules.get("consistency_filter"), modules.get("guidance"),
                              modules.get("aggregator"))
        if (type(guidance) not in (AdaptiveGuidance, EvidenceGuidance)
                or type(agg) is not EliteAggregator
                or (dtw is not None and type(dtw) is not DTWConsistencyFilter)):
            return None
        if type(guidance) is EvidenceGuidance and guidance.memory is not self.memory:
            return None
        rule = self._step_rule()
        if rule is not None and (rule.step_count is not None
                                 or type(rule).saves_a_step is not PolicyAgreementGate.saves_a_step
                                 or type(rule).saves_a_step_of
                                 is not PolicyAgreementGate.saves_a_step_of):
            return None
        hooks = torch.nn.modules.module
        if hooks._global_forward_hooks or hooks._global_forward_pre_hooks:
            return None
        keys = vars(self._tensor_keys).items()
        for stage in (guidance, agg, dtw, rule):
            if stage is None:
                continue
            if stage._forward_hooks or stage._forward_pre_hooks or any(
                    callable(value) for name, value in vars(stage).items()
                    if name != "action_transform"):
                return None  # a hook, or a method replaced on the instance (forward, ...)
            if stage is rule:
                continue
            if not vars(stage._tensor_keys).items() <= keys:
                return None  # a key renamed on the stage alone
        return dtw, guidance, agg, rule

    def _one_call(self, td: TensorDictBase, shape: tuple[int, int, int],
                  steer: torch.Tensor | None) -> bool | _OneCall:
        """:meth:`_steer` after retrieval for a one-decision batch on the CPU, in Python
        numbers and one compiled call (``csrc/steer.cpp``,
        :func:`~rts_torchrl.functional._dtw_kernel.steer_one_call`) instead of ~150 tensor
        ops and ~60 tensordict reads and writes (~1-2 ms of a decision). The same entries with
        the same values, the decisions that skip the filter and the guidance taken by the same
        Python-number tests (:meth:`_one_hopeless`); ``t0`` (and so ``confidence``,
        ``evidence``) agrees with the stages' torch path to float rounding, not bit for bit:
        its sums run in candidate order (see :attr:`one_call_steering`).

        Returns ``True`` where it has written the decision's entries (no candidate left, or a
        decision that cannot get a prior), the prepared kernel call (:class:`_OneCall`, run
        by :meth:`_write_one_call`), or ``False`` before writing anything where it
        does not apply: a batch of more than one decision, another device or dtype, a stage
        that is not the shipped class (:meth:`_one_call_stages`), a layout the aggregation
        kernel does not take, or no compiled kernel."""
        stages = self._one_call_stages()
        if stages is None:
            return False
        f, guidance, agg, rule = stages
        keys = self._tensor_keys
        mask, actions = td.get(keys.cand_mask), td.get(keys.cand_actions)
        sims = td.get(keys.sims)
        layout = agg.layout
        if (mask.shape[0] != 1 or actions.device.type != "cpu" or sims.device.type != "cpu"
                or mask.device.type != "cpu" or actions.dtype != torch.float32
                or sims.dtype != torch.float32 or mask.dtype != torch.bool
                or actions.ndim != 4 or actions.shape[-1] != layout.action_dim
                or actions.shape[-2] == 0 or actions.shape[1] == 0
                or sims.shape != actions.shape[:2] or mask.shape != actions.shape[:2]):
            return False  # candidates of a retriever of your own: the stages say what is wrong
        if f is None and td.get(keys.dtw_r, None) is not None:
            return False  # the guidance reads an input's dtw_r where no DTW filter runs
        kept = mask.tolist()[0]
        if not any(kept):
            self._fill_without_prior(td, shape)
            return True
        evidence = type(guidance) is EvidenceGuidance
        episodes = counted = None
        n_before = 0
        if evidence:
            rows = td.get(keys.cand_index)
            if rows.shape != mask.shape or rows.dtype != torch.int64:
                return False
            rows = rows[0]
            counted = rows >= 0
            episodes = self.memory.column("episode", rows.clamp_min(0)).to(torch.int64).contiguous()
            n_before = len({e for e, c, m in zip(episodes.tolist(), counted.tolist(), kept)
                            if c and m})
        # _one_hopeless in the same order: the steering switch, the source episodes, the floor
        hopeless = steer is not None and not bool(steer[0])
        if not hopeless and evidence and n_before < guidance.min_episodes:
            hopeless = True
        if not hopeless and rule is not None:
            floor = guidance._one_row_floor(sims.tolist()[0], kept, torch.finfo(sims.dtype).eps)
            if floor is None:
                return False  # a NaN/Inf kept similarity: the stages raise
            floor = _float32(floor)  # t0_floor's one-element float32 tensors
            if evidence:
                floor = _float32(guidance._floor_of_one(n_before, floor, True))
            hopeless = not rule.saves_a_step_of(floor, torch.float32)
        if hopeless:
            td.set(keys.cand_mask, torch.zeros_like(mask))
            self._fill_without_prior(td, shape)
            if evidence:
                td.set(keys.source_episodes, torch.tensor([n_before]))
            return True
        window = actions[0].contiguous()
        dtw_actions = spread_actions = None
        if f is not None and f.action_transform is not None:
            dtw_actions = f.action_transform(window)
        if evidence and guidance.action_transform is not None:
            spread_actions = (dtw_actions if f is not None and dtw_actions is not None
                              and guidance.action_transform == f.action_transform
                              else guidance.action_transform(window))
        for extra in (dtw_actions, spread_actions):
            if extra is not None and (extra.dtype != torch.float32 or extra.shape != window.shape
                                      or extra.device.type != "cpu"):
                return False
        p = guidance.params
        call = _kernels.steer_one_call(
            window,
            None if dtw_actions is None else dtw_actions.contiguous(),
            None if spread_actions is None else spread_actions.contiguous(),
            sims[0].contiguous(), mask[0].contiguous(), episodes,
            None if counted is None else counted.contiguous(),
            schedule=(p["s_ref"], p["s_scale"], p["c_max"], p["alpha"], p["beta"], p["gamma"],
                      p["t_min"]),
            fixed_t0=guidance.fixed_t0, kappa=None if f is None else f.kappa,
            evidence=((guidance.min_episodes, guidance.full_episodes, guidance.spread_low,
                       guidance.spread_high) if evidence else None),
            num_steps=None if rule is None else rule.num_steps, tau=agg.tau,
            euclidean=layout.euclidean, rotations=layout.rotations, grippers=layout.grippers,
            gripper_mode=layout.gripper_mode, contested=agg.contested, low=layout.gripper_low,
            high=layout.gripper_high)
        if call is None:  # no compiled kernel, or a layout it does not take
            return False
        return _OneCall(call, f is not None, evidence)

    def _write_one_call(self, td: TensorDictBase, call: _OneCall) -> bool:
        """Runs :meth:`_one_call`'s kernel call and writes its entries; ``False`` (nothing
        written) where the kernel declined a NaN/Inf window or kept similarity: the stages'
        own checks then raise."""
        out = call.kernel.run()
        if out is None:
            return False
        keys = self.tensor_keys
        keep, r, weights, prior, confidence, t0, strength, has, n = out
        td.set(keys.cand_mask, keep.unsqueeze(0))
        if call.dtw:
            td.set(keys.dtw_r, r.unsqueeze(0))
        td.set(keys.weights, weights.unsqueeze(0))
        td.set(keys.prior, prior.unsqueeze(0))
        td.set(keys.has_prior, has)
        td.set(keys.confidence, confidence)
        td.set(keys.t0, t0)
        if call.evidence:
            td.set(keys.evidence, strength)
            td.set(keys.source_episodes, torch.tensor([n]))
        return True

    def _retrieves(self, steer: torch.Tensor | None) -> bool:
        """Whether this decision runs retrieval: a prior-guided sampler, a non-empty memory
        and (with the steering switch) at least one element steered."""
        return (self.sampler.uses_prior and len(self.memory) > 0
                and (steer is None or bool(steer.any())))

    def _prior_in_background(self, steer: torch.Tensor | None,
                             retrieves: bool | None = None) -> bool:
        """Whether this decision builds its whole prior (:meth:`_steer`: retrieval, DTW
        filter, guidance, aggregation) on the background thread during the agreement gate's
        first network evaluation: where the search would run there
        (:meth:`_search_in_background`) and no agreement filter reads that evaluation's mean
        action before DTW."""
        return self.agreement_filter is None and self._search_in_background(steer, retrieves)

    def _steer_aside(self, td: TensorDictBase, shape: tuple[int, int, int],
                     steer: torch.Tensor | None) -> TensorDictBase:
        """:meth:`_steer` on ``td`` (a copy of the decision's) on the background thread,
        under the decision's grad and inference modes (both are per thread)."""
        mode = torch.inference_mode() if self.inference_mode else contextlib.nullcontext()
        with torch.no_grad(), mode:
            self._steer(td, shape, steer)
        return td

    def _search_in_background(self, steer: torch.Tensor | None,
                              retrieves: bool | None = None) -> bool:
        """Whether this decision's memory search runs on the background thread, during the
        first network evaluation of the agreement stages (see ``background_search``);
        ``retrieves``: :meth:`_retrieves`, where the caller has it already."""
        if self.background_search is False or (self.agreement_gate is None
                                                and self.agreement_filter is None):
            return False
        if not (self._retrieves(steer) if retrieves is None else retrieves):
            return False  # no retrieval runs
        retriever = self.retriever
        if (type(retriever).forward is not SuccessRetriever.forward
                or "forward" in vars(retriever)
                or retriever._forward_hooks or retriever._forward_pre_hooks):
            return False  # a retriever of its own (or hooked): its forward runs as it is
        if self.background_search:
            return True
        memory = self.memory
        large = memory._index_in_use() or (
            len(memory) * memory.key_dim >= self.BACKGROUND_SEARCH_MIN_VALUES)
        return large and spare_core()

    def _steps_during_search(self) -> bool:
        """Whether base Euler steps run while this decision's search is on the background
        thread (:attr:`base_steps_during_search`): the shipped prior-guided flow sampler,
        whose ``base_run`` finishes them or drops them, a memory that searches its
        approximate index (an exact memory's background job holds the GIL: the steps would
        slow it), and the last decision that searched there did not steer."""
        return (self.base_steps_during_search and not self._steered_last
                and type(self.sampler) is PriorGuidedFlowSampler
                and self.memory._index_in_use())

    def _check_observation(self, td: TensorDictBase) -> None:
        """Every floating entry the frozen policy reads must be finite (integer images pass)."""
        for key in self.in_keys:
            value = td.get(key, None)
            if value is None:
                continue  # missing: the frozen policy's encode says which key it needs
            tensors = value.values(True, True) if isinstance(value, TensorDictBase) else (value,)
            for tensor in tensors:
                check_finite(
                    tensor, type(self).__name__, f"the observation entry {key!r}",
                    hint="Check the environment's sensors/reset, or drop the step.",
                )

    def _check_key(self, key: torch.Tensor) -> None:
        check_finite(
            key, type(self).__name__, f"the retrieval key at {self.tensor_keys.key}",
            hint=f"The frozen {type(self.policy).__name__}'s encoder produced NaN/Inf tokens "
            "from a finite observation: check its weights.",
        )

    @torch.no_grad()
    def retrieval_key(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The retrieval key ``[*B, D]`` of an observation, without sampling anything.

        For :class:`~rts_torchrl.envs.SuccessMemoryWriter` under
        :class:`~torchrl.modules.MultiStepActorWrapper`, which does not pass the key on.

        Raises:
            ValueError: for a NaN/Inf observation entry or retrieval key.
        """
        td = tensordict.copy()
        unbatched = td.batch_dims == 0
        if unbatched:
            td = td.unsqueeze(0)
        self._check_observation(td)
        td.set(self.tensor_keys.tokens, self.policy.encode(td).get("tokens"))
        key = self.key_encoder(td).get(self.tensor_keys.key)
        self._check_key(key)
        return key.squeeze(0) if unbatched else key

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        if tensordict.batch_dims > 1:
            raise ValueError(
                f"{type(self).__name__}: expected an unbatched or 1-D batched tensordict, got "
                f"batch_size={tuple(tensordict.batch_size)}. Flatten the batch first."
            )
        if tensordict.is_locked:
            raise RuntimeError(
                f"{type(self).__name__}: the input tensordict is locked, so the decision's "
                f"entries ({self.out_keys[0]!r}, ...) cannot be written to it. Unlock it "
                "(tensordict.unlock_()) or pass a copy.")
        # The decision runs under inference mode (no autograd bookkeeping: the frozen
        # policy's evaluations and the pipeline's small ops cost less) on a shallow copy of
        # the input, whose written entries go back as ordinary tensors (clones): an inference
        # tensor could not be updated in place outside inference mode by the caller (a
        # collector's buffers, a wrapper). Nothing is written to the input before the
        # decision has succeeded.
        mode = torch.inference_mode() if self.inference_mode else contextlib.nullcontext()
        with mode:
            td = tensordict.unsqueeze(0) if unbatched else tensordict.copy()
            self._decide(td)
            written = self._written_entries(tensordict, td)
            if unbatched:
                written = [(key, value.squeeze(0)) for key, value in written]
        for key, value in written:
            tensordict.set(key, value.clone())
        return tensordict

    def _written_entries(self, tensordict: TensorDictBase,
                         td: TensorDictBase) -> list[tuple[NestedKey, torch.Tensor]]:
        """What the decision on ``td`` (a copy of ``tensordict``) wrote: the entries of
        :attr:`out_keys` it holds, and any other entry new to the input at its top level or
        in a sub-tensordict the entries go to (e.g. ``("rts", "mine")`` from a stage of your
        own); the rest of the input is not searched (a key listing costs ~0.1 ms)."""
        out = [(key, value) for key in self.out_keys
               if (value := td.get(key, None)) is not None]
        skipped = self._skipped_by_scan
        for prefix in self._write_prefixes:
            sub = td.get(prefix, None) if prefix else td
            if not isinstance(sub, TensorDictBase):
                continue
            original = tensordict.get(prefix, None) if prefix else tensordict
            known = set(original.keys()) if isinstance(original, TensorDictBase) else set()
            for name in sub.keys():
                key = (*prefix, name)
                if name in known or key in skipped:
                    continue  # the input's, an out_key, or a sub-tensordict scanned on its own
                value = sub.get(name)
                if isinstance(value, TensorDictBase):
                    out += [((*key, *(k if isinstance(k, tuple) else (k,))), v)
                            for k, v in value.items(True, True) if isinstance(v, torch.Tensor)]
                elif isinstance(value, torch.Tensor):
                    out.append((key, value))
        return out

    def _decide(self, td: TensorDictBase) -> None:
        """One decision on the 1-D batched ``td`` (under inference mode): writes
        :attr:`out_keys` there."""
        policy, keys = self.policy, self.tensor_keys
        # before anything is written
        self._check_observation(td)
        noise = td.get(keys.noise, None)
        if noise is not None:
            check_finite(noise, type(self).__name__, f"the noise at {keys.noise}")
        cond = policy.encode(td)
        td.set(keys.tokens, cond.get("tokens"))
        self.key_encoder(td)
        key = td.get(keys.key)
        self._check_key(key)
        batch = td.shape[0]
        shape = (batch, policy.chunk_size, policy.action_dim)
        noise = td.get(keys.noise, None)
        if noise is None:
            noise = torch.randn(shape, generator=self.generator, dtype=key.dtype)
        elif tuple(noise.shape) != shape:
            raise ValueError(
                f"{type(self).__name__}: noise at {keys.noise} must have shape "
                f"{shape}, got {tuple(noise.shape)}."
            )
        steer = td.get(keys.steer, None)  # the env's SteeringGuard: False runs unsteered
        if steer is not None:
            steer = steer.reshape(batch).to(torch.bool)
        extra, found, aside = {}, None, None
        retrieves = self._retrieves(steer)
        try:
            if self.agreement_gate is not None or self.agreement_filter is not None:
                if self._prior_in_background(steer, retrieves):
                    # without the agreement filter nothing before the gate reads the mean
                    # action: the whole prior is built during the evaluation, on a copy
                    # without the mean action (written here meanwhile: an input's from an
                    # earlier step, e.g. kept by step_mdp, must not come back over it)
                    early = td.copy()
                    if early.get(keys.mean_action, None) is not None:
                        del early[keys.mean_action]
                    aside = submit(self._steer_aside, early, shape, steer)
                elif self._search_in_background(steer, retrieves):
                    # the search reads only the key and the memory: it runs during the
                    # evaluation
                    found = submit(self.retriever.search, key)
                # the base path's first evaluation: the policy's mean action, reused by the
                # sampler
                if policy.kind == "flow":
                    ones = noise.new_ones(batch)
                    first = policy.velocity(noise, ones, cond)
                    td.set(keys.mean_action, policy.unnormalize(flow_mean_action(noise, first)))
                    extra["first_velocity"] = first
                    job = aside if aside is not None else found
                    if job is not None and not job.done() and self._steps_during_search():
                        # the base schedule goes on while the search runs (see
                        # base_steps_during_search); the sampler keeps or drops it
                        run = FlowEulerSampler.start(policy, cond, noise, ones,
                                                     first_velocity=first)
                        while not job.done() and not run.done:
                            run.step()
                        extra["base_run"] = run
                else:  # DDIM: the denoised estimate from pure noise at the top grid step
                    first, mean = self.sampler.first_estimate(policy, cond, noise)
                    td.set(keys.mean_action, policy.unnormalize(mean))
                    extra["first_eps"] = first
            if retrieves:
                if aside is not None:
                    for name, value in self._written_entries(td, aside.result()):
                        td.set(name, value)
                else:
                    self._steer(td, shape, steer, found)
                if steer is not None:
                    has = td.get(keys.has_prior) & steer
                    td.set(keys.has_prior, has)
                    td.set(keys.t0, torch.where(has, td.get(keys.t0),
                                                torch.ones_like(td.get(keys.t0))))
            else:
                # no retrieval: the same entries, with the values of an empty memory
                self._fill_without_retrieval(td, shape)
        finally:
            for job in (found, aside):
                if job is not None and not job.done():
                    wait([job])  # nothing of this decision runs on after it ends (or fails)
        if self.agreement_gate is not None:
            self.agreement_gate(td)
        has_prior = td.get(keys.has_prior)
        t0 = td.get(keys.t0)
        prior = policy.normalize(td.get(keys.prior))
        if getattr(self.sampler, "wants_candidates", False):
            # a verifier over the memory (best-of-N): the candidates that passed the filters
            extra["candidates"] = policy.normalize(td.get(keys.cand_actions))
            extra["weights"] = td.get(keys.weights)
        if found is not None or aside is not None:  # what the next such decision expects
            self._steered_last = bool((has_prior & (t0 < 1.0)).any())
        x = self.sampler(policy, cond, noise, prior=prior, t0=t0, has_prior=has_prior, **extra)
        chunk = policy.unnormalize(x)
        if self.agreement_gate is not None and self.agreement_gate.calibrate is not None:
            # the policy's own (unsteered) chunks: the gate's online scale
            own = ~has_prior
            self.agreement_gate.observe(chunk[own], td.get(keys.mean_action)[own])
        try:
            check_finite(chunk, type(self).__name__, "the sampled chunk")
        except ValueError as err:
            raise RuntimeError(
                f"{err} The observation, noise, key and prior were finite: the frozen "
                f"{type(policy).__name__} or the {type(self.sampler).__name__} produced it "
                f"(has_prior={has_prior.tolist()}, t0={t0.tolist()}); check the policy's "
                "weights and normalisation statistics."
            ) from None
        td.set(keys.action_chunk, chunk)


def _float32(value: float) -> float:
    """``value`` rounded to float32 (as a one-element float32 tensor would hold it)."""
    return struct.unpack("f", struct.pack("f", value))[0]


@dataclass
class _OneCall:
    """A prepared kernel call of :meth:`RetrieveThenSteerPolicy._one_call`."""

    kernel: _kernels.SteerCall
    dtw: bool  # the DTW filter ran: dtw_r is written
    evidence: bool  # EvidenceGuidance: evidence and source_episodes are written
