"""The deployed actor: a steered policy whose chunk slice is the env action."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from rts_torchrl.keys import LATENCY_KEY, rename_keys
from rts_torchrl.memory import calibrate_similarity
from rts_torchrl.modules.policy import RetrieveThenSteerPolicy

__all__ = ["ChunkExecutionActor", "OnlineSimilarityCalibration"]


class ChunkExecutionActor(TensorDictModuleBase):
    """Runs a :class:`RetrieveThenSteerPolicy` and hands the first ``execute`` chunk actions on.

    The env steps the slice at once (``action`` ``[*B, execute, A]``, e.g.
    :class:`~rts_torchrl.envs.AlohaBimanualEnv` with ``actions_per_step=execute``), so
    every TorchRL step is one decision. The actor writes the decision latency at
    ``("rts", "latency")`` and keeps, with TorchRL's
    :meth:`~tensordict.nn.TensorDictModuleBase.select_out_keys`, only some of the policy's
    entries, so collector rollouts hold a fixed set: by default the action, the chunk, the
    key, ``has_prior``, ``t0`` and the latency (:attr:`out_keys`; everything the call writes
    is in :attr:`out_keys_source`). Inputs, such as a ``noise`` entry, are left as they are.

    Keys are those of the policy plus the actor's own ``action`` and ``latency``, all in
    :attr:`tensor_keys`. :meth:`set_keys` renames any of them and forwards the policy's to
    the policy (and from there to its stages); rename through the actor once it is built.

    Args:
        policy (RetrieveThenSteerPolicy): the steered (or base-sampler) policy.
        execute (int): actions executed per decision, ``1 <= execute <= H``.

    Keyword Args:
        keep (sequence of str, optional): the ``tensor_keys`` fields kept in the output.
            Defaults to :attr:`KEEP`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import FlowMatchingPolicy
        >>> from rts_torchrl.memory import SuccessMemory
        >>> from rts_torchrl.policies import FlowMatchingPolicyAdapter
        >>> actor = FlowMatchingPolicy(torch.nn.Linear(3 + 8 + 1, 8), action_dim=8)
        >>> frozen = FlowMatchingPolicyAdapter(actor, chunk_size=4, action_dim=2)
        >>> rts = RetrieveThenSteerPolicy(frozen, SuccessMemory(3, 4, 2))
        >>> chunk_actor = ChunkExecutionActor(rts, execute=3)
        >>> td = chunk_actor(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))
        >>> td["action"].shape, ("rts", "tokens") in td.keys(True)
        (torch.Size([2, 3, 2]), False)
        >>> _ = chunk_actor.set_keys(t0=("log", "t0"), latency=("log", "latency"))
        >>> td = chunk_actor(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))
        >>> td["log", "t0"], td["log", "latency"].dtype, rts.tensor_keys.t0
        (tensor([1., 1.]), torch.float64, ('log', 't0'))
    """

    @dataclass
    class _AcceptedKeys(RetrieveThenSteerPolicy._AcceptedKeys):
        """Keys of :class:`ChunkExecutionActor`: the policy's (see
        :class:`RetrieveThenSteerPolicy`), and

        Attributes:
            action: the executed slice ``[*B, execute, A]``. Defaults to ``"action"``.
            latency: wall-clock seconds of the decision, float64 ``[*B]``. Defaults to
                ``("rts", "latency")``.
        """

        action: NestedKey = "action"
        latency: NestedKey = LATENCY_KEY

    #: the ``tensor_keys`` fields a rollout keeps by default
    KEEP = ("action", "action_chunk", "key", "has_prior", "t0", "latency")

    def __init__(self, policy: RetrieveThenSteerPolicy, execute: int, *,
                 keep: Sequence[str] | None = None) -> None:
        super().__init__()
        if not isinstance(policy, RetrieveThenSteerPolicy):
            raise TypeError(
                "ChunkExecutionActor: policy must be a RetrieveThenSteerPolicy, got "
                f"{type(policy).__name__}."
            )
        chunk = policy.policy.chunk_size
        if not 1 <= int(execute) <= chunk:
            raise ValueError(
                f"ChunkExecutionActor: execute must be in [1, {chunk}] (the chunk size), got "
                f"{execute!r}."
            )
        self.policy = policy
        self.execute = int(execute)
        self._tensor_keys = self._AcceptedKeys()
        keep = tuple(self.KEEP if keep is None else keep)
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        bad = [n for n in keep if n not in fields]
        if bad:
            raise ValueError(
                f"ChunkExecutionActor: keep names {bad!r}, which are not keys of the actor; "
                f"valid keys are {sorted(fields)}."
            )
        self.keep = keep
        self._refresh_keys()

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        return self._tensor_keys

    def _policy_fields(self) -> list[str]:
        return [f.name for f in dataclasses.fields(self.policy.tensor_keys)]

    def _refresh_keys(self) -> None:
        for name in self._policy_fields():
            setattr(self._tensor_keys, name, getattr(self.policy.tensor_keys, name))
        keys = self.tensor_keys
        self.reset_out_keys()
        self.in_keys = list(self.policy.in_keys)
        written = [keys.action, *self.policy.out_keys, keys.latency]
        self.out_keys = list(dict.fromkeys(written))
        kept = [getattr(keys, n) for n in self.keep]
        missing = [n for n, k in zip(self.keep, kept) if k not in self.out_keys]
        if missing:
            raise ValueError(
                f"ChunkExecutionActor: keep names {missing!r}, which this policy does not write "
                f"(it writes {self.out_keys}); e.g. dtw_r needs use_dtw=True."
            )
        self.select_out_keys(*kept)

    def set_keys(self, **kwargs) -> ChunkExecutionActor:
        """Renames keys of the actor and, for the policy's, of the policy and its stages,
        e.g. ``set_keys(latency=("log", "latency"), t0=("log", "t0"))``.

        Raises:
            ValueError: for a name that is not a key of the actor (or that the policy refuses).
        """
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        unknown = [n for n in kwargs if n not in fields]
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.set_keys: {unknown[0]!r} is not one of its keys; "
                f"valid keys are {sorted(fields)}."
            )
        policy_fields = set(self._policy_fields())
        renames = {n: v for n, v in kwargs.items() if n in policy_fields}
        if renames:
            self.policy.set_keys(**renames)  # forwarded to the stages from there
        rename_keys(self, {n: v for n, v in kwargs.items() if n not in policy_fields})
        self._refresh_keys()
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        start = time.perf_counter()
        tensordict = self.policy(tensordict)
        latency = time.perf_counter() - start
        chunk = tensordict.get(keys.action_chunk)
        tensordict.set(keys.action, chunk[..., : self.execute, :])
        tensordict.set(keys.latency, torch.full(tensordict.shape, latency, dtype=torch.float64))
        return tensordict  # the select_out_keys hook drops the entries not kept


class OnlineSimilarityCalibration:
    """Keeps the retrieval gate of a deployment calibrated to its own memory.

    Until the memory holds two committed episodes the gate is closed (no prior: the base
    sampler); afterwards :func:`~rts_torchrl.memory.calibrate_similarity` sets
    ``gamma_sim``, ``s_ref`` and ``s_scale`` after every ``every``-th commit. Use it as the
    ``on_commit`` callback of :class:`~rts_torchrl.envs.SuccessMemoryWriter`.

    Args:
        policy (RetrieveThenSteerPolicy): the steered policy whose gate is set.

    Keyword Args:
        every (int, optional): recalibrate after this many episodes that wrote entries. Defaults to ``5``.
        gate_quantile (float, optional): see ``calibrate_similarity``. Defaults to ``0.25``.
        s_scale (float, optional): a fixed similarity scale instead of the calibrated one.
    """

    CLOSED = 2.0  # no cosine similarity passes it

    def __init__(self, policy: RetrieveThenSteerPolicy, *, every: int = 5,
                 gate_quantile: float = 0.25, s_scale: float | None = None) -> None:
        if int(every) < 1:
            raise ValueError(f"OnlineSimilarityCalibration: every must be >= 1, got {every!r}.")
        self.policy = policy
        self.every = int(every)
        self.gate_quantile = float(gate_quantile)
        self.s_scale = s_scale
        self.history: list[dict] = []
        self._accepted = 0
        self.policy.retriever.gamma_sim = self.CLOSED
        self.update()

    def update(self) -> bool:
        """Calibrates now if the memory allows; returns whether the gate was set."""
        memory = self.policy.memory
        if len(memory) == 0 or memory.get(slice(0, len(memory)))["episode"].unique().numel() < 2:
            return False
        cal = calibrate_similarity(memory, k=self.policy.retriever.k,
                                   gate_quantile=self.gate_quantile)
        self.policy.retriever.gamma_sim = cal.gamma_sim
        self.policy.guidance.params["s_ref"] = cal.s_ref
        self.policy.guidance.params["s_scale"] = (cal.s_scale if self.s_scale is None
                                                  else float(self.s_scale))
        self.history.append({"entries": len(memory), "gamma_sim": cal.gamma_sim,
                             "s_scale": self.policy.guidance.params["s_scale"]})
        return True

    def __call__(self, env_index: int, result) -> None:
        """The writer's ``on_commit``: ``result`` is the memory's
        :class:`~rts_torchrl.memory.CommitResult`; episodes that wrote nothing are skipped."""
        if not result.written:
            return
        self._accepted += 1
        if len(self.history) == 0 or self._accepted % self.every == 0:
            self.update()
