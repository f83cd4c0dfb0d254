"""Top-K retrieval from the success memory with a similarity gate."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.functional._checks import check_finite
from rts_torchrl.keys import CAND_ACTIONS_KEY, CAND_INDEX_KEY, CAND_MASK_KEY, KEY_KEY, SIMS_KEY
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules._keys import KeyedModule

__all__ = ["SuccessRetriever"]

#: the shipped SuccessMemory.search: the retriever's lean path applies only while it is in place
_MEMORY_SEARCH = SuccessMemory.search


class SuccessRetriever(KeyedModule):
    """Retrieves the top-``k`` memory entries by cosine similarity, gated by ``gamma_sim``.

    The search is :meth:`SuccessMemory.search <rts_torchrl.memory.SuccessMemory.search>`:
    exact, or approximate above the ``min_size`` of an
    :class:`~rts_torchrl.memory.ApproximateKeyIndex` attached to the memory.

    Writes the candidates' similarities, memory rows, executed action windows and the gate
    mask; with an empty memory every candidate is masked out.

    Args:
        memory (SuccessMemory): the success memory.

    Keyword Args:
        k (int, optional): candidates per query (``K``). Defaults to ``10``.
        gamma_sim (float, optional): similarity threshold. Defaults to ``-1`` (no gate).
        task (str or int, optional): restrict retrieval to one task. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rts_torchrl.memory import SuccessMemory
        >>> memory = SuccessMemory(key_dim=2, horizon=1, action_dim=1)
        >>> memory.extend(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[[5.0]], [[7.0]]]))
        >>> retriever = SuccessRetriever(memory, k=2, gamma_sim=0.5)
        >>> td = retriever(TensorDict({("rts", "key"): torch.tensor([[1.0, 0.0]])}, batch_size=[1]))
        >>> td["rts", "cand_mask"], td["rts", "cand_actions"][0, :, 0, 0]
        (tensor([[ True, False]]), tensor([5., 7.]))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`SuccessRetriever`.

        Attributes:
            key: query keys ``[B, D]``.
            sims: similarities ``[B, K]``.
            cand_index: memory rows ``[B, K]``.
            cand_actions: action windows ``[B, K, H, A]``.
            cand_mask: gate mask ``[B, K]``.
        """

        key: NestedKey = KEY_KEY
        sims: NestedKey = SIMS_KEY
        cand_index: NestedKey = CAND_INDEX_KEY
        cand_actions: NestedKey = CAND_ACTIONS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY

    _in = ("key",)
    _out = ("sims", "cand_index", "cand_actions", "cand_mask")

    def __init__(
        self,
        memory: SuccessMemory,
        *,
        k: int = 10,
        gamma_sim: float = -1.0,
        task: str | int | None = None,
    ) -> None:
        if k < 1:
            raise ValueError(f"SuccessRetriever: k must be >= 1, got {k}.")
        self.memory = memory
        self.k = int(k)
        self.gamma_sim = float(gamma_sim)
        self.task = task
        super().__init__()

    def search(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(sims, cand_index, cand_mask)`` ``[B, K]`` of the query keys ``[B, D]`` (checked
        and normalised here): the search half of :meth:`forward`, with no TensorDict traffic
        and no Python state touched, so it can run on another thread (the RtS policy runs it
        beside the frozen policy's first network evaluation for large memories)."""
        check_finite(query, type(self).__name__, f"the query key at {self.tensor_keys.key}")
        query = torch.nn.functional.normalize(query, dim=-1)
        memory = self.memory
        if len(memory) == 0:
            batch = query.shape[0]
            return (query.new_full((batch, self.k), float("-inf")),
                    torch.zeros(batch, self.k, dtype=torch.long, device=query.device),
                    torch.zeros(batch, self.k, dtype=torch.bool, device=query.device))
        if (self.task is None and type(memory).search is _MEMORY_SEARCH
                and "search" not in vars(memory)):
            # one query over a small memory: its exact scan, lean (a search of your own, or
            # one patched on the class, runs instead)
            found = memory._exact_one(query, self.k, self.gamma_sim)
            if found is not None:
                return found
        # exact, or the memory's approximate index once it is large enough
        return memory.search(query, self.k, self.gamma_sim, valid=memory.task_mask(self.task),
                             normalized=True)

    def write(self, tensordict: TensorDictBase,
              found: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> TensorDictBase:
        """Writes the candidates of :meth:`search`'s ``found`` (with their action windows)."""
        sims, index, mask = found
        memory = self.memory
        batch, horizon, adim = sims.shape[0], memory.horizon, memory.action_dim
        if len(memory) == 0:
            actions = sims.new_zeros(batch, self.k, horizon, adim)
        else:
            actions = memory.column("actions", index.reshape(-1))
            actions = actions.reshape(batch, self.k, horizon, adim)
            if actions.dtype != sims.dtype or actions.device != sims.device:
                actions = actions.to(sims)
        tensordict.set(self.tensor_keys.sims, sims)
        tensordict.set(self.tensor_keys.cand_index, index)
        tensordict.set(self.tensor_keys.cand_actions, actions)
        tensordict.set(self.tensor_keys.cand_mask, mask)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.write(tensordict, self.search(tensordict.get(self.tensor_keys.key)))
