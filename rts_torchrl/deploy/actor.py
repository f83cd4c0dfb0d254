"""The deployed actor: a steered policy whose chunk slice is the env action."""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rts_torchrl.keys import (
    ACTION_CHUNK_KEY,
    CAND_ACTIONS_KEY,
    CAND_INDEX_KEY,
    CAND_MASK_KEY,
    DTW_R_KEY,
    NOISE_KEY,
    PRIOR_KEY,
    SIMS_KEY,
    TOKENS_KEY,
    WEIGHTS_KEY,
)
from rts_torchrl.memory import calibrate_similarity
from rts_torchrl.modules import RetrieveThenSteerPolicy

__all__ = ["ChunkExecutionActor", "LATENCY_KEY", "OnlineSimilarityCalibration"]

#: wall-clock seconds of the decision (policy call) that produced the step's action
LATENCY_KEY = ("rts", "latency")

# per-decision intermediates that are large or change shape with the memory: not kept in
# the collected rollouts
_DROPPED = (TOKENS_KEY, SIMS_KEY, CAND_INDEX_KEY, CAND_ACTIONS_KEY, CAND_MASK_KEY, DTW_R_KEY,
            WEIGHTS_KEY, PRIOR_KEY, NOISE_KEY, ("rts", "confidence"))


class ChunkExecutionActor(TensorDictModuleBase):
    """Runs a :class:`RetrieveThenSteerPolicy` and hands the first ``execute`` chunk actions on.

    The env steps the slice at once (``action`` ``[*B, execute, A]``, e.g.
    :class:`~rts_torchrl.envs.AlohaBimanualEnv` with ``actions_per_step=execute``), so
    every TorchRL step is one decision. The actor writes the decision latency at
    ``("rts", "latency")`` and drops the bulky per-decision intermediates (tokens,
    candidates) so collector rollouts keep a fixed set of entries: the chunk, the key,
    ``has_prior``, ``t0`` and the latency.

    Args:
        policy (RetrieveThenSteerPolicy): the steered (or base-sampler) policy.
        execute (int): actions executed per decision, ``1 <= execute <= H``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import FlowMatchingPolicy
        >>> from rts_torchrl.memory import SuccessMemory
        >>> from rts_torchrl.policies import FlowMatchingPolicyAdapter
        >>> actor = FlowMatchingPolicy(torch.nn.Linear(3 + 8 + 1, 8), action_dim=8)
        >>> frozen = FlowMatchingPolicyAdapter(actor, chunk_size=4, action_dim=2)
        >>> rts = RetrieveThenSteerPolicy(frozen, SuccessMemory(3, 4, 2))
        >>> td = ChunkExecutionActor(rts, execute=3)(TensorDict(observation=torch.randn(2, 3),
        ...                                                     batch_size=[2]))
        >>> td["action"].shape, ("rts", "tokens") in td.keys(True)
        (torch.Size([2, 3, 2]), False)
    """

    def __init__(self, policy: RetrieveThenSteerPolicy, execute: int) -> None:
        super().__init__()
        chunk = policy.policy.chunk_size
        if not 1 <= int(execute) <= chunk:
            raise ValueError(
                f"ChunkExecutionActor: execute must be in [1, {chunk}] (the chunk size), got "
                f"{execute!r}."
            )
        self.policy = policy
        self.execute = int(execute)
        self.in_keys = list(policy.in_keys)
        self.out_keys = ["action", ACTION_CHUNK_KEY, *policy.out_keys[1:], LATENCY_KEY,
                         ("rts", "key")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
        tensordict = self.policy(tensordict)
        latency = time.perf_counter() - start
        chunk = tensordict.get(self.policy.tensor_keys.action_chunk)
        tensordict.set("action", chunk[..., : self.execute, :])
        tensordict.set(LATENCY_KEY, torch.full(tensordict.shape, latency, dtype=torch.float64))
        return tensordict.exclude(*_DROPPED, inplace=True)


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
        self._written = policy.memory.stats()["entries_written"]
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

    def __call__(self, env_index: int, calibration) -> None:
        written = self.policy.memory.stats()["entries_written"]
        grew, self._written = written > self._written, written
        if not grew:
            return
        self._accepted += 1
        if len(self.history) == 0 or self._accepted % self.every == 0:
            self.update()
