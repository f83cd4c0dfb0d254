"""Float16 copy of a success memory's keys: an exact search that reads half the bytes.

Above ~2,000 entries, the exact search of one query is a pass over every stored key
(``N x D`` float32: 23 MB at 5,000 entries of 1152 values), bound by memory bandwidth, and it
pushes the frozen policy's weights out of the caches. :class:`Float16KeyCodes` keeps a
float16 copy of the keys (:func:`~rts_torchrl.functional.retrieval.float16_codes`, with the
norm of what each row lost) in step with the memory's rows, scans it in one compiled call
(:func:`~rts_torchrl.functional._dtw_kernel.float16_topk`), which bounds every score's
distance from the float32 similarity (:func:`~rts_torchrl.functional.retrieval.float16_score_bound`)
and computes the float32 similarity of only the rows whose upper bound reaches the ``k``-th
best lower bound. Every row of the float32 top-``k`` is among them, so the result is the exact
search's: the similarities are float32 inner products of the rows found (summed in another
order than the float32 scan's, so equal to its similarities to float rounding; rows whose
similarities tie to that rounding may come in another order). Where the bounds leave more than
:attr:`Float16KeyCodes.MAX_RERANK` of the rows (entries that are near-copies of each other
around the query), the search declines and the float32 scan runs.
"""

from __future__ import annotations

import os
import threading
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from rts_torchrl.functional import _dtw_kernel
from rts_torchrl.functional._modes import kept_state
from rts_torchrl.functional.retrieval import float16_codes

if TYPE_CHECKING:
    from rts_torchrl.memory.success_memory import SuccessMemory

__all__ = ["Float16KeyCodes"]

#: rows encoded at a time (bounds the float temporaries of a rebuild)
_CHUNK_ROWS = 8192


class Float16KeyCodes:
    """Float16 copy of a :class:`~rts_torchrl.memory.SuccessMemory`'s keys, for its exact
    search.

    The memory owns one and asks it first for single queries once it holds at least
    :attr:`MIN_VALUES` key values; ``None`` from :meth:`search` sends the query to the
    float32 scan. The copy follows the memory's written rows (``memory._rows``, as
    :class:`~rts_torchrl.memory.ApproximateKeyIndex` does): the memory calls :meth:`update`
    after each commit (and each search first encodes anything written since, such as a
    commit that landed during an encode); a memory rewritten since, or a new
    storage, is encoded again (every row: ~17 us per 1152-value entry, at the commit that
    crosses :attr:`MIN_VALUES`, grows the storage, or at a ``load_state_dict``).

    Costs two bytes per key value plus 8 bytes per row (a 1152-value key: 2,312 bytes, half
    its float32 copy), for the stored entries (not the storage's capacity; doubled as it
    fills), in RAM only: nothing is persisted; a reopened memory encodes its keys on its
    first large search.

    Examples:
        >>> import torch
        >>> from rts_torchrl.memory import SuccessMemory
        >>> memory = SuccessMemory(key_dim=64, horizon=1, action_dim=1)
        >>> gen = torch.Generator().manual_seed(0)
        >>> keys = torch.nn.functional.normalize(torch.randn(500, 64, generator=gen), dim=-1)
        >>> memory.extend(keys, torch.zeros(500, 1, 1))
        >>> sims, rows = Float16KeyCodes().search(memory, memory.keys()[7:8], k=3)
        >>> rows[0, 0].item(), round(sims[0, 0].item(), 4)
        (7, 1.0)
    """

    #: key values (entries x key size) from which the memory's single queries use the copy:
    #: 8 MB of float32 keys, ~1,820 entries of 1152 (benchmarks/bench_float16_search.py: 1.1-1.2x
    #: faster at 2,000 entries, 1.3-1.5x at 5,000, 1.5-1.85x at 20,000-60,000). The shipped
    #: deployments' memories (40-60 episodes: 700-1,600 entries) stay below it.
    MIN_VALUES = 1 << 21
    #: the largest share of the rows reranked with float32 keys; more and the search declines
    MAX_RERANK = 0.25

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pid = os.getpid()
        self.reset()

    def __getstate__(self) -> dict:
        # a pickled or copied memory carries no copy (nor the lock): it encodes on its own
        return {}

    def __setstate__(self, state: dict) -> None:
        self.__init__()

    def _held(self) -> threading.Lock:
        """The lock, new in a forked child (where another thread may have held it)."""
        if self._pid != os.getpid():
            self._lock, self._pid = threading.Lock(), os.getpid()
            self.reset()
        return self._lock

    def reset(self) -> None:
        """Forgets the copy (the memory's content was replaced): the next search encodes."""
        self._codes: Tensor | None = None
        self._errors: Tensor | None = None
        self._norms: Tensor | None = None
        self._finite = True
        self._rows = 0
        self._size = 0

    @property
    def nbytes(self) -> int:
        """Bytes the copy and its per-row error and norm hold."""
        return sum(t.numel() * t.element_size()
                   for t in (self._codes, self._errors, self._norms) if t is not None)

    def _encode(self, keys: Tensor, positions: Tensor | slice) -> None:
        rows = keys[positions].float()
        if not bool(torch.isfinite(rows).all()):
            self._finite = False  # the float32 scan names the rows and raises
        codes, errors = float16_codes(rows)
        self._codes[positions], self._errors[positions] = codes, errors
        self._norms[positions] = rows.norm(dim=-1) * (1.0 + 1e-5)

    def update(self, memory: SuccessMemory) -> None:
        """:meth:`sync` under the copy's lock (the memory calls it after each commit)."""
        with self._held():
            self.sync(memory)

    def sync(self, memory: SuccessMemory) -> None:
        """Brings the copy up to the memory's written rows (only new rows, unless the
        memory was rewritten or its storage replaced since).

        The memory's write counter is read once, before any key: rows written while this
        runs are encoded by the next call (they count as new then), never skipped.

        The copy is built outside inference mode whoever calls (a decision of the RtS policy
        runs under it): later commits update it in place."""
        if (self._codes is not None and memory._rows == self._rows
                and self._size == memory.max_size and self._codes.shape[1] == memory.key_dim):
            return  # nothing written since the last call (each search of a decision asks)
        with kept_state():
            self._sync(memory)

    def _sync(self, memory: SuccessMemory) -> None:
        written = memory._rows  # one snapshot: a later write is the next call's
        size, dim = memory.max_size, memory.key_dim
        n, keys = min(written, size), memory.keys()
        new = written - self._rows
        if (self._codes is None or self._size != size or self._codes.shape[1] != dim
                or new < 0 or new >= size):
            self.reset()
            self._size = size
            self._reserve(n, dim)
            for start in range(0, n, _CHUNK_ROWS):
                self._encode(keys, slice(start, min(n, start + _CHUNK_ROWS)))
        elif new:
            self._reserve(n, dim)
            positions = torch.unique((self._rows + torch.arange(new)) % size)
            positions = positions[positions < n]
            for start in range(0, positions.numel(), _CHUNK_ROWS):
                self._encode(keys, positions[start:start + _CHUNK_ROWS])
        self._rows = written

    def _reserve(self, n: int, dim: int) -> None:
        """Room for ``n`` rows: sized to the entries, not the storage (a disk memory's
        storage may be far larger than its content), doubled as it fills."""
        held = 0 if self._codes is None else self._codes.shape[0]
        if n <= held and self._codes is not None:
            return
        rows = min(self._size, max(n, 2 * held, 1024))
        codes = torch.zeros(rows, dim, dtype=torch.float16)
        errors, norms = torch.zeros(rows), torch.zeros(rows)
        if held:
            codes[:held], errors[:held], norms[:held] = self._codes, self._errors, self._norms
        self._codes, self._errors, self._norms = codes, errors, norms

    def search(self, memory: SuccessMemory, query: Tensor, k: int,
               valid: Tensor | None = None) -> tuple[Tensor, Tensor] | None:
        """``(sims [1, k], rows [1, k])``: the float32 top-``k`` of one query ``[1, D]`` over
        the memory's keys, best first, or ``None`` where this path does not take the query:
        a batch of queries, not float32 on the CPU, fewer than ``k`` usable rows, a
        non-finite key or query, no compiled kernel, or bounds that leave more than
        :attr:`MAX_RERANK` of the rows."""
        n = len(memory)
        if (query.ndim != 2 or query.shape[0] != 1 or query.dtype != torch.float32
                or query.device.type != "cpu" or k < 1 or n < k):
            return None
        q = query[0].contiguous()
        if valid is not None:
            valid = valid.to(torch.bool).contiguous()
        with self._held():  # the RtS policy may search on its background thread
            self.sync(memory)
            if not self._finite:
                return None
            n = min(self._rows, self._size)  # the rows encoded (a later write: next search)
            found = _dtw_kernel.float16_topk(
                self._codes[:n], self._errors[:n], self._norms[:n], memory.keys()[:n], q, k,
                max_rerank=max(k, int(self.MAX_RERANK * n)), valid=valid)
        if found is None:
            return None
        sims, rows, _ = found
        return sims[None], rows[None]

    def __repr__(self) -> str:
        rows = 0 if self._codes is None else self._codes.shape[0]
        return f"{type(self).__name__}(rows={rows}, nbytes={self.nbytes})"
