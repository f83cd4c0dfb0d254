"""Approximate nearest-neighbour retrieval for large success memories (faiss IVF).

Exact retrieval (:func:`~rts_torchrl.functional.cosine_topk`) reads every key at every
decision: fine for thousands of entries, ~200 ms at a million. Above ``min_size`` entries an
:class:`ApproximateKeyIndex` attached to a :class:`~rts_torchrl.memory.SuccessMemory` answers
the same query from an inverted-file index (faiss ``IndexIVFFlat``, inner product on the unit
keys): the keys are split into ``nlist`` cells by k-means, a query scans the ``nprobe`` nearest
cells only, and at most twice the vectors ``nprobe`` balanced cells would hold. (Indexing the
keys minus their mean, which balances the cells of a concentrated memory and keeps the
ranking, was tried: probing cells of residuals of unequal norm lost recall, 0.99 -> 0.90 on
the recorded keys at 4 cells of 54, so the index holds the unit keys.) The similarities it returns are the exact inner products of the entries it finds;
only *which* entries are found is approximate (recall@10 is measured in docs/retrieval.md and
benchmarks/bench_ann.py).

The index follows the memory's life: ids are storage rows, so a commit adds the new rows and a
FIFO write replaces the evicted ones (the row is removed, then re-added with its new key); it
is retrained from scratch when the memory has grown ``rebuild_growth`` times since the last
training (``nlist`` follows ``sqrt(N)``) or its content was replaced. A persisted memory saves
its index beside the entries (``index.json`` naming ``index_<n>.faiss``, both written
new-then-renamed, so a kill leaves the previous or the next index) every ``save_every`` written
rows and on :meth:`~rts_torchrl.memory.SuccessMemory.close`; reopening loads it, checks it
against the entries (size, and the stored vectors of a sample of rows) and adds the rows
committed after it was saved. An index that does not check out is rebuilt, with a warning
saying why: the index is a cache of the entries, never the record.
"""

from __future__ import annotations

import functools
import math
import os
import re
import tempfile
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from rts_torchrl._io import atomic_write_json, fsync_dir

if TYPE_CHECKING:  # pragma: no cover
    from rts_torchrl.memory.success_memory import SuccessMemory

__all__ = ["ApproximateKeyIndex", "INDEX_META"]

INDEX_META = "index.json"
INDEX_FILE_RE = re.compile(r"^index_(\d+)\.faiss$")
_FORMAT = "rts_torchrl.ApproximateKeyIndex/1"
_ADD_ROWS = 65536  # rows added to faiss at a time (bounded extra RAM on a rebuild)
_CHECK_ROWS = 32  # stored vectors compared with the entries when a saved index is loaded


def _faiss():
    try:
        import faiss
    except ImportError as err:  # pragma: no cover - faiss-cpu is a dependency
        raise ImportError(
            "ApproximateKeyIndex needs faiss: `pip install -c constraints.txt faiss-cpu` "
            "(or use memory.index=exact)."
        ) from err
    return faiss


class ApproximateKeyIndex:
    """An IVF index over a success memory's keys, used above ``min_size`` entries.

    Attach it with ``SuccessMemory(..., index=ApproximateKeyIndex())``; the memory keeps it
    in sync and :meth:`SuccessMemory.search <rts_torchrl.memory.SuccessMemory.search>` uses
    it whenever it is :meth:`ready`. Below ``min_size`` entries (and before the first
    training) retrieval stays exact.

    Keyword Args:
        min_size (int, optional): entries from which the index is used. Defaults to
            ``100_000`` (where exact retrieval of 1152-value keys takes ~20 ms on 2 cores).
        nlist (int, optional): number of IVF cells; ``None`` picks ``round(sqrt(N))`` at each
            training (at least 1). Defaults to ``None``.
        nprobe (int, optional): cells scanned per query. Defaults to ``32``.
        rebuild_growth (float, optional): retrain when the memory holds this many times the
            entries of the last training, or when this many times that number of entries was
            written since (a FIFO memory at capacity turning over). Defaults to ``4.0``.
        save_every (int, optional): rows written between two saves of a persisted memory's
            index (it is also saved on close). Defaults to ``20_000``.
        threads (int, optional): faiss OpenMP threads for training and adding (queries of one
            key run on one thread). ``None`` leaves faiss's setting. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from rts_torchrl.memory import SuccessMemory
        >>> index = ApproximateKeyIndex(min_size=64, nprobe=4)
        >>> memory = SuccessMemory(8, 1, 1, index=index)
        >>> gen = torch.Generator().manual_seed(0)
        >>> memory.extend(torch.randn(200, 8, generator=gen), torch.zeros(200, 1, 1))
        >>> index.ready(memory), index.nlist_trained
        (True, 14)
        >>> query = memory.keys()[:1].clone()
        >>> sims, rows, mask = memory.search(query, k=3)
        >>> rows[0, 0].item(), round(sims[0, 0].item(), 4)
        (0, 1.0)
    """

    def __init__(
        self,
        *,
        min_size: int = 100_000,
        nlist: int | None = None,
        nprobe: int = 32,
        rebuild_growth: float = 4.0,
        save_every: int = 20_000,
        threads: int | None = None,
    ) -> None:
        for name, value, low in (("min_size", min_size, 0), ("nprobe", nprobe, 1),
                                 ("save_every", save_every, 1)):
            if int(value) < low:
                raise ValueError(f"ApproximateKeyIndex: {name} must be >= {low}, got {value}.")
        if nlist is not None and int(nlist) < 1:
            raise ValueError(f"ApproximateKeyIndex: nlist must be >= 1 (or None), got {nlist}.")
        if not rebuild_growth > 1:
            raise ValueError(
                f"ApproximateKeyIndex: rebuild_growth must be > 1, got {rebuild_growth}.")
        if threads is not None and int(threads) < 1:
            raise ValueError(f"ApproximateKeyIndex: threads must be >= 1, got {threads}.")
        self.min_size = int(min_size)
        self.nlist = None if nlist is None else int(nlist)
        self.nprobe = int(nprobe)
        self.rebuild_growth = float(rebuild_growth)
        self.save_every = int(save_every)
        self.threads = None if threads is None else int(threads)
        self._reset()
        #: what happened: ``builds``, ``loads``, ``rebuilt_because`` (last reason), ``saves``,
        #: ``mapped`` (the loaded index is a read-only memory map of its file)
        self.events: dict[str, Any] = {"builds": 0, "loads": 0, "saves": 0,
                                       "rebuilt_because": None, "mapped": False}

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._index = None
        self._rows = 0  # memory rows (its FIFO write counter) the index reflects
        self._trained_size = 0
        self._trained_rows = 0  # memory rows at the last training
        self._saved_rows = None  # rows at the last save (None: nothing saved by us)
        self._file_counter = 0

    @property
    def nlist_trained(self) -> int:
        """Cells of the current index (``0`` before the first training)."""
        return 0 if self._index is None else int(self._index.nlist)

    @property
    def ntotal(self) -> int:
        """Vectors the index holds."""
        return 0 if self._index is None else int(self._index.ntotal)

    def ready(self, memory: SuccessMemory) -> bool:
        """Whether queries of ``memory`` are answered by this index (else exactly)."""
        return self._index is not None and len(memory) >= max(1, self.min_size)

    def _pick_nlist(self, n: int) -> int:
        nlist = self.nlist if self.nlist is not None else round(math.sqrt(n))
        return max(1, min(int(nlist), n))

    def _with_threads(self):
        faiss = _faiss()
        previous = faiss.omp_get_max_threads()
        if self.threads is not None:
            faiss.omp_set_num_threads(self.threads)
        return faiss, previous

    # --------------------------------------------------------------- building
    def _new_index(self, dim: int, nlist: int):
        faiss = _faiss()
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        index.own_fields = True
        quantizer.this.disown()
        index.set_direct_map_type(faiss.DirectMap.Hashtable)  # remove / reconstruct by id
        # sqrt(N) cells of a small memory have < 39 training points each, by design: no
        # warning on stderr for it (k-means still needs >= 1 point per cell: nlist <= N)
        index.cp.min_points_per_centroid = 1
        return index

    def build(self, memory: SuccessMemory, reason: str | None = None) -> None:
        """(Re)trains the index on the memory's current keys and adds them all (the rows
        written up to its start: a write during the build is the next :meth:`sync`'s)."""
        written = memory._rows
        n = min(written, memory.max_size)
        if n == 0:
            self._reset()
            return
        faiss, previous = self._with_threads()
        try:
            keys = memory.keys()
            nlist = self._pick_nlist(n)
            index = self._new_index(memory.key_dim, nlist)
            sample = min(n, max(64 * nlist, 4096))
            gen = np.random.default_rng(0)
            rows = np.sort(gen.choice(n, size=sample, replace=False)) if sample < n else None
            train = keys.numpy() if rows is None else keys[torch.from_numpy(rows)].numpy()
            index.train(np.ascontiguousarray(train, dtype=np.float32))
            for start in range(0, n, _ADD_ROWS):
                stop = min(n, start + _ADD_ROWS)
                block = np.ascontiguousarray(keys[start:stop].numpy(), dtype=np.float32)
                index.add_with_ids(block, np.arange(start, stop, dtype=np.int64))
        finally:
            faiss.omp_set_num_threads(previous)
        self._index = index
        self._rows = written
        self._trained_size = n
        self._trained_rows = written
        self.events["builds"] += 1
        if reason is not None:
            self.events["rebuilt_because"] = reason

    def sync(self, memory: SuccessMemory) -> None:
        """Brings the index up to the memory's committed rows (cheap: only new rows)."""
        n = len(memory)
        if n < max(1, self.min_size):
            if self._index is not None:
                self._reset()
            return
        if self._index is None:
            self.build(memory)
            return
        if n >= self.rebuild_growth * self._trained_size:
            self.build(memory, reason=f"the memory grew {n / self._trained_size:.1f}x since "
                                      "the last training")
            return
        written = memory._rows  # one snapshot: rows written during this sync are the next's
        if written - self._trained_rows >= self.rebuild_growth * self._trained_size:
            # a FIFO memory at capacity: its cells were trained on entries long evicted
            self.build(memory, reason="the memory's entries turned over since the last training")
            return
        new = written - self._rows
        if new == 0:
            return
        if new < 0 or new >= memory.max_size:
            self.build(memory, reason="the memory was rewritten since the index was built")
            return
        positions = (self._rows + np.arange(new, dtype=np.int64)) % memory.max_size
        positions = np.unique(positions)
        faiss = _faiss()
        previous = faiss.omp_get_max_threads()
        # one episode's rows: OpenMP threads only cost here (and spin when the cores are
        # busy); large catch-ups use the configured threads
        faiss.omp_set_num_threads(1 if positions.size < 4096 else (self.threads or previous))
        try:
            self._index.remove_ids(
                faiss.IDSelectorArray(positions.size, faiss.swig_ptr(positions)))
            keys = memory.keys()[torch.from_numpy(positions)].numpy()
            self._index.add_with_ids(np.ascontiguousarray(keys, dtype=np.float32), positions)
        finally:
            faiss.omp_set_num_threads(previous)
        self._rows = written

    # ---------------------------------------------------------------- queries
    def search(self, query: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """``(sims [B, k], rows [B, k])`` of the approximate top-``k`` (``-inf`` / ``-1``
        where fewer were found). ``query`` must be unit-norm ``[B, D]``."""
        q = np.ascontiguousarray(query.detach().cpu().numpy(), dtype=np.float32)
        nprobe = min(self.nprobe, self.nlist_trained)
        # at most twice the vectors nprobe balanced cells hold: a query landing in an overfull
        # cell (k-means on a memory concentrated in one direction makes some) costs a
        # bounded scan; the rest of such a cell is not read
        cap = max(4 * int(k), 2 * nprobe * -(-self.ntotal // max(1, self.nlist_trained)))
        params = _faiss().SearchParametersIVF(nprobe=nprobe, max_codes=cap)
        sims, rows = self._index.search(q, int(k), params=params)
        sims = torch.from_numpy(sims).to(query.dtype)
        rows = torch.from_numpy(rows)
        return sims.masked_fill(rows < 0, float("-inf")), rows

    # ------------------------------------------------------------ persistence
    def _index_files(self, directory: Path) -> list[Path]:
        return sorted(p for p in directory.iterdir() if INDEX_FILE_RE.match(p.name))

    def save(self, memory: SuccessMemory) -> None:
        """Writes the index beside the memory's entries (a new file, then ``index.json``)."""
        directory = memory.directory
        if directory is None or memory.read_only or self._index is None:
            return
        if self._saved_rows == self._rows:
            return
        faiss = _faiss()
        self._file_counter = max([self._file_counter, *(
            int(INDEX_FILE_RE.match(p.name).group(1)) for p in self._index_files(directory))]) + 1
        name = f"index_{self._file_counter}.faiss"
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=directory)
        os.close(fd)
        try:
            faiss.write_index(self._index, tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, directory / name)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        fsync_dir(directory)
        atomic_write_json(directory / INDEX_META, {
            "format": _FORMAT, "file": name, "key_dim": memory.key_dim, "rows": self._rows,
            "length": self.ntotal, "max_size": memory.max_size, "nlist": self.nlist_trained,
            "trained_size": self._trained_size, "trained_rows": self._trained_rows,
            "commit": memory._commit})
        for old in self._index_files(directory):
            if old.name != name:
                old.unlink(missing_ok=True)
        self._saved_rows = self._rows
        self.events["saves"] += 1

    def maybe_save(self, memory: SuccessMemory) -> None:
        """Saves when ``save_every`` rows were written since the last save."""
        if self._index is None:
            return
        last = self._saved_rows if self._saved_rows is not None else -self.save_every
        if self._rows - last >= self.save_every:
            self.save(memory)

    def _check_loaded(self, memory: SuccessMemory, meta: dict[str, Any], index) -> str | None:
        """Why a loaded index cannot serve ``memory`` as it is, or ``None``."""
        if meta.get("format") != _FORMAT:
            return f"{INDEX_META} has format {meta.get('format')!r}, expected {_FORMAT!r}"
        if meta.get("key_dim") != memory.key_dim or index.d != memory.key_dim:
            return f"the index holds keys of size {index.d}, the memory {memory.key_dim}"
        rows, length = int(meta.get("rows", -1)), int(meta.get("length", -1))
        if index.ntotal != length:
            return f"the index file holds {index.ntotal} vectors, {INDEX_META} says {length}"
        if rows < 0 or rows > memory._rows:
            return (f"the index reflects {rows} written rows, the memory has only "
                    f"{memory._rows} (it was rolled back or rewritten)")
        if memory._rows - rows >= memory.max_size:
            return "every row was rewritten since the index was saved"
        if length != min(rows, int(meta.get("max_size", memory.max_size))):
            return "the index does not cover the rows it records"
        # rows written after the save are re-added by sync; the others must hold the
        # vectors the memory serves
        # positions rewritten since the save are the ring interval [rows, memory rows)
        # modulo max_size: a row is stable iff its offset from `rows` falls outside it
        span, size = min(length, len(memory)), memory.max_size
        draw = np.random.default_rng(memory._rows).integers(0, max(1, span), 8 * _CHECK_ROWS)
        stable = draw[((draw - rows) % size) >= memory._rows - rows] if span else draw[:0]
        stable = np.unique(stable)
        if stable.size:
            pick = stable[:_CHECK_ROWS]
            keys = memory.keys()[torch.from_numpy(np.sort(pick))].numpy()
            try:
                stored = np.stack([index.reconstruct(int(i)) for i in np.sort(pick)])
            except RuntimeError:
                return "some rows of the memory are missing from the index"
            if not np.allclose(stored, keys, atol=1e-6):
                return "its vectors differ from the memory's keys (the memory was rewritten)"
        return None

    def load(self, memory: SuccessMemory) -> bool:
        """Loads the saved index of a persisted memory (then :meth:`sync`). Returns whether
        a saved index was used; a missing one is built, a bad one rebuilt with a warning."""
        directory = memory.directory
        reason = None
        meta_path = None if directory is None else directory / INDEX_META
        if meta_path is None or not meta_path.exists():
            self.sync(memory)
            return False
        try:
            import json

            meta = json.loads(meta_path.read_text())
            path = directory / str(meta.get("file"))
            if not INDEX_FILE_RE.match(path.name) or not path.exists():
                raise OSError(f"{INDEX_META} names {path.name}, which is missing")
            faiss = _faiss()
            # a reader whose saved index is current maps its lists read-only (0.06 s instead
            # of 3-5 s for 1M entries; pages come in as queries touch them); a writer, or a
            # reader that must catch up, reads them into RAM
            mapped = memory.read_only and int(meta.get("rows", -1)) == memory._rows
            index = faiss.read_index(str(path), faiss.IO_FLAG_MMAP if mapped else 0)
            reason = self._check_loaded(memory, meta, index)
        except (OSError, ValueError, RuntimeError, TypeError, KeyError) as err:
            reason = f"{type(err).__name__}: {err}"
        if reason is None:
            if not mapped:
                _reserve_slack(index)
            self._index = index
            self._rows = int(meta["rows"])
            self._trained_size = int(meta.get("trained_size", index.ntotal)) or index.ntotal
            self._trained_rows = int(meta.get("trained_rows", self._rows))
            self._saved_rows = self._rows
            self._file_counter = int(INDEX_FILE_RE.match(path.name).group(1))
            self.events["loads"] += 1
            self.events["mapped"] = mapped
            self.sync(memory)
            return True
        self._reset()
        if len(memory) >= max(1, self.min_size):
            warnings.warn(f"ApproximateKeyIndex: rebuilding the index of {directory}: {reason}.",
                          RuntimeWarning, stacklevel=3)
            self.build(memory, reason=reason)
        return False

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(min_size={self.min_size}, nlist={self.nlist}, "
                f"nprobe={self.nprobe}, ntotal={self.ntotal})")


def _reserve_slack(index, batch: int = 128) -> None:
    """Gives every inverted list of a loaded IVF index spare capacity, untouched.

    ``read_index`` sizes each list exactly, so after a reopen the first vector added to a
    list reallocates and copies it whole (~1 MB at 1M entries / 1000 cells): a 20-entry
    commit touching 20 lists took 20-70 ms in faiss alone for the first ~50 commits
    (0.2-0.4 ms once every list had grown). Growing each list by one entry and shrinking it
    back makes that one reallocation here: ``std::vector`` doubles its capacity, leaves the
    new half untouched (not resident) and keeps it on the shrink; the lists' contents are
    unchanged. The old lists' memory goes back to the system after every ``batch`` cells
    (:func:`_release_freed`): without that the allocator kept it (+1 GB resident at 1M).
    """
    faiss = _faiss()
    invlists = faiss.downcast_InvertedLists(faiss.extract_index_ivf(index).invlists)
    if not hasattr(invlists, "resize"):  # pragma: no cover - not ArrayInvertedLists
        return

    def grow(cells) -> None:
        for cell in cells:
            size = int(invlists.list_size(cell))
            invlists.resize(cell, size + 1)
            invlists.resize(cell, size)

    # faiss releases the GIL in resize: two threads share the copies and page faults
    workers = min(2, os.cpu_count() or 1) if invlists.nlist >= 64 else 1
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
    try:
        for start in range(0, invlists.nlist, batch):
            stop = min(invlists.nlist, start + batch)
            if pool is None:
                grow(range(start, stop))
            else:
                list(pool.map(grow, [range(start + w, stop, workers) for w in range(workers)]))
            _release_freed()
    finally:
        if pool is not None:
            pool.shutdown()


def _release_freed() -> None:
    """Returns freed heap memory to the system (glibc's ``malloc_trim``; a no-op elsewhere)."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim`` from the process's own symbols, looked up once (``None``
    where the C library has none)."""
    import ctypes

    try:
        return ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return None
