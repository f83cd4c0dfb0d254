"""The online success memory: progress-verified observation-action segments (Sec. 3.1)."""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyTensorStorage, ReplayBuffer, RoundRobinWriter, TensorStorage
from torchrl.envs.transforms import ActionChunkTransform

from rts_torchrl._io import atomic_write_json
from rts_torchrl.functional._checks import check_finite
from rts_torchrl.functional.retrieval import _cosine_topk, cosine_topk, gate_topk
from rts_torchrl.memory import persistence as files
from rts_torchrl.memory.float16_keys import Float16KeyCodes
from rts_torchrl.memory.index import ApproximateKeyIndex
from rts_torchrl.memory.progress import (
    EnvStageProgress,
    ProgressCalibration,
    ProgressEstimator,
    calibrate_episode,
)

__all__ = ["SuccessMemory", "EpisodeBuffer", "CommitResult", "AppendResult"]

_META = files.META
# 2: the FIFO position is the memory's own ``rows`` counter plus the writer's state_dict, both
# in memory.json (1 kept a copy of the writer's private cursor); 1 is migrated on open. Since
# the crash-safe layout (raw per-field files, commit id, block checksums, undo journal) the
# files are the ones format 2 always had, so a format-2 directory without checksums is read
# (sizes checked) and gains them at its next commit.
_FORMAT_VERSION = files.FORMAT_VERSION
_CHUNK_ROWS = 8192  # rows copied at a time when a memory is rewritten (bounded extra RAM)


@dataclass
class EpisodeBuffer:
    """Temporary per-environment buffer :math:`\\mathcal{B}^{(i)}` of the running episode.

    The one recorder of an episode: ``keys[n]`` is the retrieval key of the ``n``-th
    decision, taken at control step ``decision_steps[n]``; ``actions`` are every executed
    control action, in order; ``signals[n]`` is the progress signal observed at decision
    ``n`` (``None`` where it is never evaluated), empty when the signal is passed whole to
    :meth:`SuccessMemory.commit` instead.
    """

    keys: list[Tensor] = field(default_factory=list)
    decision_steps: list[int] = field(default_factory=list)
    actions: list[Tensor] = field(default_factory=list)
    signals: list[Any] = field(default_factory=list)

    def clear(self) -> None:
        self.keys.clear()
        self.decision_steps.clear()
        self.actions.clear()
        self.signals.clear()

    @property
    def num_decisions(self) -> int:
        return len(self.keys)

    @property
    def records_signals(self) -> bool:
        """Whether this episode's progress signals are recorded with its decisions."""
        return bool(self.signals)


@dataclass(frozen=True)
class CommitResult:
    """What :meth:`SuccessMemory.commit` did with one finished episode.

    ``written - evicted`` is the change of ``len(memory)``; the same numbers are added to
    ``stats()["entries_written"]`` and ``stats()["entries_evicted"]``.
    """

    episode: int  #: id given to the episode (ids count every finished or discarded episode)
    accepted: bool  #: the episode's prefix was written (P >= eta, or verification is off)
    written: int  #: entries written for this episode (0 when it was rejected)
    evicted: int  #: entries FIFO-evicted by this write (the oldest of the memory)
    calibration: ProgressCalibration  #: progress calibration of the episode

    @property
    def score(self) -> float:
        """The episode's completion score :math:`P` (``calibration.score``)."""
        return self.calibration.score


@dataclass(frozen=True)
class AppendResult:
    """What :meth:`SuccessMemory.append_episode` wrote: the episode id it got, the entries
    written and evicted, and whether it was a retry of an episode already written (then
    nothing was written now and the fields are those of the first write)."""

    episode: int
    written: int
    evicted: int
    duplicate: bool = False


def _episode_digest(key: Any, actions: Any) -> str:
    """A short hash of an episode's keys and actions as sent (a retry sends the same bytes)."""
    import hashlib

    h = hashlib.blake2b(digest_size=8)
    for value in (key, actions):
        h.update(torch.as_tensor(value).detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _snapshot(value: Any) -> Any:
    """A copy of a signal value that later env steps cannot overwrite."""
    if isinstance(value, (bool, int, float)):
        return torch.tensor(value)
    if isinstance(value, (Tensor, TensorDictBase)):
        return value.detach().clone()
    return value


def _is_scalar(value: Any) -> bool:
    return isinstance(value, Tensor) and value.numel() == 1


class SuccessMemory:
    """Online success memory backed by a TorchRL :class:`~torchrl.data.ReplayBuffer`.

    One entry per decision step ``t`` of an accepted episode: the retrieval key
    :math:`k_t`, the executed action window ``a[t:t+H]`` (padded with the last action past
    the episode's end, flagged in ``pad_mask``), and the episode id, decision index, task id,
    progress at that step, the episode's completion score and wall-clock time. Only
    decisions ``t <= tau*`` of episodes with ``P >= eta`` are written.

    Storage is a :class:`~torchrl.data.LazyTensorStorage` in RAM, or, under ``directory``, a
    :class:`~torchrl.data.TensorStorage` over raw memory-mapped files (one per entry field);
    eviction at ``capacity`` is FIFO through TorchRL's :class:`~torchrl.data.RoundRobinWriter`.
    ``capacity=None`` is unlimited: the storage doubles when full (on disk the files are
    extended in place, nothing is copied). Reopening a directory restores every entry
    committed there (the dimensions must match); :meth:`open` reopens one from its directory
    alone.

    A persisted memory survives a kill at any instant (see
    :mod:`rts_torchrl.memory.persistence`): ``memory.json`` is the commit record, written last
    and atomically, with a checksum per block of rows; rows a commit overwrites (FIFO at
    capacity) are journaled first and rolled back on reopen if the commit did not finish.
    Reopening verifies what it serves and refuses a damaged directory with a one-line
    ``ValueError`` naming the problem and ``rts memory repair dir=DIR`` (:meth:`check`,
    :meth:`repair`). One writer at a time: the memory holds an OS lock on the directory until
    :meth:`close` (or garbage collection; it is a context manager); a second writer gets a
    ``RuntimeError`` naming the holder's PID. ``SuccessMemory.open(dir, read_only=True)``
    reads without the lock. Nothing in the directory is unpickled.

    An episode is recorded decision by decision (:meth:`record_decision` with the key and,
    optionally, the progress signal observed then; :meth:`record_action` for every executed
    control action) and ended by :meth:`commit` or :meth:`discard`.

    Args:
        key_dim (int): size ``D`` of a retrieval key.
        horizon (int): chunk horizon ``H`` (control steps per entry).
        action_dim (int): size ``A`` of one action.

    Keyword Args:
        capacity (int, optional): maximum number of entries; ``None`` = unlimited.
            Defaults to ``None``.
        directory (str or Path, optional): persist the memory there (memmap). Defaults to
            ``None`` (RAM).
        num_envs (int, optional): number of parallel episode buffers. Defaults to ``1``.
        estimator (ProgressEstimator, optional): progress estimator used by :meth:`commit`.
            Defaults to :class:`EnvStageProgress` with 4 stages.
        interval (int, optional): evaluation interval :math:`\\Delta` in decision steps.
            Defaults to ``1``.
        eta (float, optional): success threshold on the completion score, in ``(0, 1]``.
            Defaults to ``0.95``.
        verify (bool, optional): ``False`` accepts every episode (the "unverified memory"
            baseline). Defaults to ``True``.
        truncate (bool, optional): ``False`` keeps the whole accepted episode instead of the
            prefix up to the progress peak. Defaults to ``True``.
        initial_size (int, optional): rows of an unlimited memory's first storage. Defaults to
            ``1024``.
        read_only (bool, optional): serve a persisted memory without the writer lock; every
            write raises ``RuntimeError``. Defaults to ``False``.
        index (ApproximateKeyIndex, optional): approximate retrieval above its ``min_size``
            entries (kept in sync with every write, saved beside a persisted memory's
            entries); ``None`` keeps :meth:`search` exact. Defaults to ``None``.
        float16_search (bool, optional): the exact search of one query over a large memory
            (at least :attr:`Float16KeyCodes.MIN_VALUES
            <rts_torchrl.memory.Float16KeyCodes.MIN_VALUES>` key values) first scans a float16
            copy of the keys, held in RAM, then reranks the rows that can still be in the top
            ``k`` with the float32 keys: the exact top ``k`` from half the bytes, its
            similarities summed in another order than the float32 scan's (so equal to float
            rounding: near-tied rows may swap, a similarity at ``threshold`` may fall on the
            other side; :class:`~rts_torchrl.memory.Float16KeyCodes`). ``False`` always scans
            the float32 keys. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> memory = SuccessMemory(key_dim=4, horizon=3, action_dim=2, capacity=100)
        >>> for t in range(4):  # one decision per control step here
        ...     memory.record_decision(torch.randn(4))
        ...     memory.record_action(torch.full((2,), float(t)))
        >>> result = memory.commit(0, torch.tensor([0, 1, 4, 4, 2]))  # stages 0..4, peak at t=2
        >>> result.accepted, result.written, result.calibration.peak_step, len(memory)
        (True, 3, 2, 3)
        >>> memory.get(2)["actions"][:, 0], memory.get(2)["pad_mask"]
        (tensor([2., 3., 3.]), tensor([False, False,  True]))
        >>> for t in range(2):  # the signal may be recorded with each decision instead
        ...     memory.record_decision(torch.randn(4), signal=torch.tensor(4 * t))
        ...     memory.record_action(torch.zeros(2))
        >>> memory.commit(0, final_signal=torch.tensor(4)).written  # stages 0, 4, 4: peak at t=1
        2
    """

    def __init__(
        self,
        key_dim: int,
        horizon: int,
        action_dim: int,
        *,
        capacity: int | None = None,
        directory: str | os.PathLike | None = None,
        num_envs: int = 1,
        estimator: ProgressEstimator | None = None,
        interval: int = 1,
        eta: float = 0.95,
        verify: bool = True,
        truncate: bool = True,
        initial_size: int = 1024,
        read_only: bool = False,
        index: ApproximateKeyIndex | None = None,
        float16_search: bool = True,
    ) -> None:
        for name, value in (("key_dim", key_dim), ("horizon", horizon), ("action_dim", action_dim),
                            ("num_envs", num_envs), ("interval", interval)):
            if int(value) < 1:
                raise ValueError(f"SuccessMemory: {name} must be >= 1, got {value!r}.")
        if capacity is not None and int(capacity) < 0:
            raise ValueError(f"SuccessMemory: capacity must be >= 0 or None, got {capacity!r}.")
        if not 0.0 < eta <= 1.0:
            raise ValueError(f"SuccessMemory: eta must be in (0, 1], got {eta!r}.")
        self.key_dim, self.horizon, self.action_dim = int(key_dim), int(horizon), int(action_dim)
        self.capacity = None if capacity is None else int(capacity)
        self.directory = None if directory is None else Path(directory)
        self.estimator = estimator if estimator is not None else EnvStageProgress(4)
        self.interval = int(interval)
        self.eta = float(eta)
        self.verify = bool(verify)
        self.truncate = bool(truncate)
        self.buffers = [EpisodeBuffer() for _ in range(int(num_envs))]
        self._tasks: dict[str, int] = {}
        # producer -> its last episode written by append_episode (exactly-once commits)
        self._sources: dict[str, dict[str, int]] = {}
        self._counters = {"next_episode": 0, "committed": 0, "discarded": 0, "rejected": 0,
                          "written": 0, "evicted": 0}
        self._generation = 0
        # rows written into the current buffer since it was made: len = min(rows, max_size),
        # FIFO cursor = rows % max_size (TorchRL keeps its own cursor private)
        self._rows = 0
        self._initial_size = max(1, int(initial_size))
        self._chunker = ActionChunkTransform(self.horizon, action_key="actions",
                                             chunk_key="windows", pad_key="pad", done_key=None)
        self.read_only = bool(read_only)
        self._lock: files.DirectoryLock | None = None
        self._closed = False
        self._arrays: dict[str, np.ndarray] | None = None  # raw files of the served generation
        self._fields = files.schema(self.key_dim, self.horizon, self.action_dim)
        self._commit = 0  # commit id recorded in memory.json
        self._checksums: list[int] = []  # CRC32 per block of rows, as in memory.json
        self._checksum_length = 0  # the length they were computed at
        self._dirty: set[int] = set()  # blocks written since the last commit record
        self._journaled = False
        if index is not None and not isinstance(index, ApproximateKeyIndex):
            raise TypeError(
                f"SuccessMemory: index must be an ApproximateKeyIndex or None, got "
                f"{type(index).__name__}.")
        self.index = index
        self.float16_search = bool(float16_search)
        self._float16 = Float16KeyCodes()
        if self.directory is None:
            if self.read_only:
                raise ValueError("SuccessMemory: read_only=True needs the directory to read.")
            self._rb = self._ram_buffer(self._start_size())
            return
        try:
            self._open_directory()
            if self.index is not None:
                self.index.load(self)
            self._sync_float16()  # a large reopened memory's copy, before its first decision
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, directory: str | os.PathLike, *, read_only: bool = False,
             **overrides: Any) -> SuccessMemory:
        """Reopens the memory persisted in ``directory`` from what its ``memory.json`` records.

        ``key_dim``, ``horizon``, ``action_dim`` and ``capacity`` are read from the
        directory; the other arguments of :class:`SuccessMemory` (``num_envs``,
        ``estimator``, ``interval``, ``eta``, ...) can be passed as overrides.

        Args:
            directory (str or Path): a directory a :class:`SuccessMemory` was persisted in.

        Keyword Args:
            read_only (bool, optional): read without taking the writer lock (``rts memory
                inspect``, another process's memory); writes raise. Defaults to ``False``.
            **overrides: keyword arguments of :class:`SuccessMemory`; a dimension or capacity
                that differs from the stored one raises ``ValueError``.

        Raises:
            FileNotFoundError: if ``directory`` does not exist or holds no memory at all.
            ValueError: if the directory is damaged (the message names the problem and the
                repair command) or its ``memory.json`` is not a success memory's metadata.
            RuntimeError: if another writer holds the directory (its PID is named).

        Examples:
            >>> import tempfile, torch
            >>> d = tempfile.mkdtemp()
            >>> memory = SuccessMemory(4, 2, 1, capacity=10, directory=d)
            >>> memory.extend(torch.ones(3, 4), torch.zeros(3, 2, 1))
            >>> memory.close()  # release the writer lock (or use ``with SuccessMemory(...)``)
            >>> again = SuccessMemory.open(d, read_only=True)
            >>> len(again), again.key_dim, again.capacity
            (3, 4, 10)
        """
        if "directory" in overrides:
            raise TypeError("SuccessMemory.open: the directory is its first argument, not an override.")
        path = Path(directory)
        if not path.is_dir():
            raise FileNotFoundError(f"SuccessMemory.open: {path} is not a directory.")
        meta = files.read_meta(path)
        if meta is None and not files.storage_generations(path):
            raise FileNotFoundError(
                f"SuccessMemory.open: {path} holds no success memory (no {_META}); pass the "
                "directory a deployment persisted its memory in."
            )
        if meta is None:
            raise files.damaged(path, f"{_META} is missing but storage files remain")
        kwargs = {name: meta[name] for name in ("key_dim", "horizon", "action_dim", "capacity")}
        kwargs.update(overrides)
        return cls(kwargs.pop("key_dim"), kwargs.pop("horizon"), kwargs.pop("action_dim"),
                   directory=path, read_only=read_only, **kwargs)

    @staticmethod
    def check(directory: str | os.PathLike) -> dict[str, Any]:
        """Reports on a persisted memory without changing it (no lock needed).

        Args:
            directory (str or Path): the memory's directory.

        Returns:
            a dict: ``ok`` (the directory would be served as it is), ``entries`` (intact
            committed entries), ``recorded`` (entries ``memory.json`` records), ``lost``,
            ``problems`` (one line each) and ``notes`` (e.g. an interrupted commit that a
            reopen rolls back, ignored foreign files).

        Examples:
            >>> import tempfile, torch
            >>> d = tempfile.mkdtemp()
            >>> with SuccessMemory(4, 2, 1, directory=d) as memory:
            ...     memory.extend(torch.ones(3, 4), torch.zeros(3, 2, 1))
            >>> report = SuccessMemory.check(d)
            >>> report["ok"], report["entries"], report["problems"]
            (True, 3, [])
        """
        return files.check_directory(directory)

    @staticmethod
    def repair(directory: str | os.PathLike) -> dict[str, Any]:
        """Salvages the intact committed entries of a damaged directory (takes the lock).

        The entries that verify (whole blocks whose checksums match, rows of files that are
        still there; with ``memory.json`` lost, the rows of the newest storage generation that
        hold an entry) are rewritten, oldest first, into a new storage generation with a new
        ``memory.json``; an interrupted commit is rolled back. Counters keep the committed
        history (lost entries count as evicted, and in ``counters["lost"]``).

        Args:
            directory (str or Path): the memory's directory.

        Returns:
            a dict: ``repaired`` (whether anything was rewritten), ``kept``, ``lost``,
            ``problems`` found, ``notes``.

        Examples:
            >>> import pathlib, tempfile, torch
            >>> d = pathlib.Path(tempfile.mkdtemp())
            >>> with SuccessMemory(4, 2, 1, capacity=8, directory=d) as memory:
            ...     memory.extend(torch.ones(3, 4), torch.zeros(3, 2, 1))
            >>> (d / "memory.json").unlink()  # the commit record is lost
            >>> report = SuccessMemory.repair(d)
            >>> report["repaired"], report["kept"], len(SuccessMemory.open(d, read_only=True))
            (True, 3, 3)
        """
        return files.repair_directory(directory)

    def close(self) -> None:
        """Saves the index (if any) and releases the writer lock; the memory stays readable,
        writes raise afterwards."""
        index = getattr(self, "index", None)
        if index is not None and getattr(self, "_lock", None) is not None and not self._closed:
            index.save(self)
        lock, self._lock = getattr(self, "_lock", None), None
        if lock is not None:
            lock.release()
        if getattr(self, "directory", None) is not None:
            self._closed = True

    def __enter__(self) -> SuccessMemory:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        lock = getattr(self, "_lock", None)
        if lock is not None:
            lock.release()

    def _check_writable(self, what: str) -> None:
        if self.read_only:
            raise RuntimeError(
                f"SuccessMemory.{what}: the memory in {self.directory} was opened read-only; "
                "open it with SuccessMemory.open(dir) to write."
            )
        if self._closed:
            raise RuntimeError(
                f"SuccessMemory.{what}: the memory in {self.directory} was closed; reopen it "
                "with SuccessMemory.open(dir) to write."
            )

    # ------------------------------------------------------------------ storage
    def _start_size(self) -> int:
        if self.capacity is None:
            return self._initial_size
        return max(1, self.capacity)

    def _storage_dir(self, generation: int) -> Path:
        return files.storage_dir(self.directory, generation)

    def _layout(self, max_size: int, generation: int) -> dict[str, Any]:
        return {"format_version": _FORMAT_VERSION, "key_dim": self.key_dim,
                "horizon": self.horizon, "action_dim": self.action_dim,
                "capacity": self.capacity, "max_size": max_size, "generation": generation}

    @staticmethod
    def _ram_buffer(size: int) -> ReplayBuffer:
        return ReplayBuffer(storage=LazyTensorStorage(size), writer=RoundRobinWriter(), batch_size=1)

    def _file_buffer(self, arrays: dict[str, np.ndarray], size: int) -> ReplayBuffer:
        """A TorchRL buffer whose storage tensors are the raw files' memory maps."""
        self._arrays = arrays
        data = TensorDict({name: torch.from_numpy(arr) for name, arr in arrays.items()},
                          batch_size=[size])
        return ReplayBuffer(storage=TensorStorage(data, max_size=size), writer=RoundRobinWriter(),
                            batch_size=1)

    def _map(self, generation: int, size: int) -> dict[str, np.ndarray]:
        return files.map_generation(self._storage_dir(generation), self._fields, size,
                                    writable=not self.read_only)

    @property
    def max_size(self) -> int:
        """Current number of rows the storage holds (grows when ``capacity`` is ``None``)."""
        return self._rb.storage.max_size

    def __len__(self) -> int:
        return min(self._rows, self.max_size)

    def _cursor(self) -> int:
        """Storage row of the oldest entry once the ring is full (where the next write goes)."""
        return self._rows % self.max_size

    def _fill(self, entries: TensorDictBase | None, order: Tensor | None = None) -> None:
        """Writes ``entries[order]`` (oldest first) into the fresh buffer, a chunk at a time."""
        self._rows = 0
        if entries is None:
            return
        n = entries.shape[0] if order is None else order.numel()
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(n, start + _CHUNK_ROWS)
            chunk = entries[start:stop] if order is None else entries[order[start:stop]]
            self._rb.extend(chunk)
        self._rows = n

    def _replace_buffer(self, size: int, entries: TensorDictBase | None,
                        order: Tensor | None = None) -> None:
        """Moves to a new storage of ``size`` rows holding ``entries[order]`` (oldest first).

        On disk it is a new generation of new files, committed by ``memory.json``; the old
        generation is removed afterwards.
        """
        if getattr(self, "index", None) is not None:
            self.index._reset()  # rebuilt from the new content by the next sync
        if getattr(self, "_float16", None) is not None:
            self._float16.reset()  # encoded again by the next large search
        if self.directory is None or self.read_only:
            self._rb, self._arrays = self._ram_buffer(size), None
            self._fill(entries, order)
            return
        old = self._generation
        new = max([old, *files.storage_generations(self.directory)]) + 1
        files.create_generation(self._storage_dir(new), self._fields, size, self._layout(size, new))
        self._rb = self._file_buffer(self._map(new, size), size)
        self._fill(entries, order)
        files.flush(self._arrays)
        self._generation = new
        self._checksums = files.block_checksums(self._arrays, len(self))
        self._checksum_length = len(self)
        self._dirty.clear()
        self._commit_record()
        files.remove_journal(self.directory)
        shutil.rmtree(self._storage_dir(old), ignore_errors=True)

    def _grow(self, needed: int) -> None:
        """A bigger storage for an unlimited memory; the stored rows stay where they are.

        In RAM they are copied once into the new storage; on disk the new generation's files
        are hard links of the old ones, extended in place (nothing is copied).
        """
        size = self.max_size
        while size < needed:
            size *= 2
        n = len(self)  # an unlimited memory never wraps: storage order is FIFO order
        if self.directory is None:
            old = self._rb
            self._rb = self._ram_buffer(size)
            if n:
                self._rb.extend(old.storage.get(slice(0, n)))
            return
        old, new = self._generation, self._generation + 1
        files.extend_generation(self._storage_dir(old), self._storage_dir(new), self._fields, size,
                                self._layout(size, new))
        writer = dict(self._rb.writer.state_dict(), _cursor=self._rows % size)
        self._rb = self._file_buffer(self._map(new, size), size)
        self._rb.writer.load_state_dict(writer)
        self._generation = new
        self._commit_record()  # the same entries, served from the new generation
        shutil.rmtree(self._storage_dir(old), ignore_errors=True)

    def _write(self, entries: TensorDict) -> tuple[int, int]:
        """Writes ``entries`` through the FIFO writer; returns and counts ``(written, evicted)``.

        ``entries_written - entries_evicted == len(self)`` always holds. On disk, committed
        rows about to be overwritten are journaled first; :meth:`_flush` commits.
        """
        n = entries.shape[0]
        if n == 0:
            return 0, 0
        written, evicted = n, 0
        if self.capacity == 0:
            evicted = n
        else:
            if self.capacity is not None and n > self.capacity:
                # only the newest `capacity` entries can survive this write
                evicted += n - self.capacity
                entries = entries[-self.capacity :]
                n = self.capacity
            if self.capacity is None and len(self) + n > self.max_size:
                self._grow(len(self) + n)
            evicted += max(0, len(self) + n - self.max_size)
            positions = (self._rows + np.arange(n)) % self.max_size
            if self._arrays is not None:
                overwritten = positions[positions < len(self)]
                if overwritten.size:
                    files.write_journal(self.directory, self._commit, self._generation,
                                        overwritten, self._arrays)
                    self._journaled = True
                self._dirty.update((positions // files.BLOCK_ROWS).tolist())
            self._rb.extend(entries)
            self._rows += n
        self._counters["written"] += written
        self._counters["evicted"] += evicted
        return written, evicted

    # -------------------------------------------------------------- validation
    def _check_finite(self, name: str, value: Tensor) -> None:
        if not torch.is_floating_point(value):
            raise TypeError(f"SuccessMemory: {name} must be a floating tensor, got {value.dtype}.")
        if not torch.isfinite(value).all():
            raise ValueError(f"SuccessMemory: {name} contains NaN or Inf; nothing was recorded.")

    def _check_key(self, key: Tensor) -> Tensor:
        key = torch.as_tensor(key)
        if key.shape[-1:] != (self.key_dim,):
            raise ValueError(
                f"SuccessMemory: key must have size {self.key_dim} in its last dimension, "
                f"got shape {tuple(key.shape)}."
            )
        self._check_finite("key", key)
        key = key.detach().cpu()
        # scale by the largest magnitude first: the norm of a finite key of 1e38 overflows
        # (float32), which would store all zeros
        scale = key.abs().amax(dim=-1, keepdim=True)
        key = key / torch.where(scale > 0, scale, torch.ones_like(scale))
        return torch.nn.functional.normalize(key.float(), dim=-1)

    def _check_signal(self, value: Any, name: str = "signal") -> None:
        """NaN/Inf in a float signal, and what the estimator's ``check_signal`` refuses."""
        if isinstance(value, (bool, int, float)):
            value = torch.tensor(value)
        if isinstance(value, Tensor) and torch.is_floating_point(value) and not torch.isfinite(value).all():
            raise ValueError(f"SuccessMemory: {name} contains NaN or Inf; nothing was recorded.")
        check = getattr(self.estimator, "check_signal", None)
        if check is not None and value is not None:
            try:
                check(value)
            except ValueError as err:
                raise ValueError(f"SuccessMemory: {name} refused by the estimator: {err}") from None

    def validate(self, env_index: int = 0, *, key: Tensor | None = None,
                 actions: Tensor | None = None, signal: Any = None,
                 final_signal: Any = None) -> None:
        """Raises what :meth:`record_decision`, :meth:`record_action` or :meth:`commit` would
        raise for these values, recording nothing.

        :class:`~rts_torchrl.envs.SuccessMemoryWriter` validates every environment of a
        batched step this way before it records any of them.

        Args:
            env_index (int, optional): the environment. Defaults to ``0``.

        Keyword Args:
            key (Tensor, optional): a decision's key ``[D]``.
            actions (Tensor, optional): executed actions ``[n, A]`` (or one ``[A]``).
            signal, final_signal (optional): a progress signal value.

        Examples:
            >>> import torch
            >>> memory = SuccessMemory(2, 1, 1)
            >>> memory.validate(key=torch.ones(2), signal=torch.tensor(3))
            >>> memory.validate(signal=torch.tensor(7))
            Traceback (most recent call last):
            ...
            ValueError: SuccessMemory: signal refused by the estimator: EnvStageProgress: ...
        """
        self._check_env(env_index)
        if key is not None:
            key = torch.as_tensor(key)
            if key.numel() != self.key_dim:
                raise ValueError(
                    f"SuccessMemory: a key must have size {self.key_dim}, got shape {tuple(key.shape)}."
                )
            self._check_key(key.reshape(self.key_dim))
        if actions is not None:
            actions = torch.as_tensor(actions)
            if actions.shape[-1:] != (self.action_dim,):
                raise ValueError(
                    f"SuccessMemory: an action must have shape ({self.action_dim},), got "
                    f"{tuple(actions.shape)}."
                )
            self._check_finite("action", actions)
        if signal is not None:
            self._check_signal(signal)
        if final_signal is not None:
            self._check_signal(final_signal, "final_signal")

    def _check_env(self, env_index: int) -> EpisodeBuffer:
        if not 0 <= int(env_index) < len(self.buffers):
            raise IndexError(
                f"SuccessMemory: env_index {env_index} out of range for num_envs={len(self.buffers)}."
            )
        return self.buffers[int(env_index)]

    def task_id(self, task: str | int) -> int:
        """Integer id of a task name (``0, 1, ...`` assigned on first use); ints pass through.

        ``-1`` is the "unspecified task" id used when no task is given.
        """
        if isinstance(task, int):
            return task
        if task not in self._tasks:
            self._tasks[task] = len(self._tasks)
        return self._tasks[task]

    # ---------------------------------------------------------------- episodes
    def record_decision(self, key: Tensor, env_index: int = 0, *, signal: Any = None) -> None:
        """Buffers a new decision of environment ``env_index``: its key and progress signal.

        Args:
            key (Tensor): the retrieval key the policy used, ``[D]``.
            env_index (int, optional): which environment's episode. Defaults to ``0``.

        Keyword Args:
            signal (optional): the progress signal observed at this decision (what the
                estimator reads, e.g. the stage or a camera frame). A scalar is always kept;
                a larger signal only at the evaluation times ``0, interval, 2 interval, ...``
                (the calibration never reads the others). Record it at every decision of an
                episode or at none (then pass the whole signal to :meth:`commit`).
                Defaults to ``None``.
        """
        buf = self._check_env(env_index)
        key = torch.as_tensor(key)
        if key.numel() != self.key_dim:
            raise ValueError(
                f"SuccessMemory: record_decision takes one key of size {self.key_dim}, got shape "
                f"{tuple(key.shape)}; record a batch of environments one env_index at a time."
            )
        key = self._check_key(key).reshape(self.key_dim)
        if signal is not None:
            self._check_signal(signal)
        if buf.num_decisions and buf.records_signals != (signal is not None):
            raise ValueError(
                f"SuccessMemory: env {env_index} recorded its first decisions "
                f"{'with' if buf.records_signals else 'without'} a progress signal; pass "
                "signal= at every decision of an episode or at none."
            )
        if signal is not None:
            n = buf.num_decisions
            keep = _is_scalar(signal) or n % self.interval == 0
            buf.signals.append(_snapshot(signal) if keep else None)
        buf.keys.append(key)
        buf.decision_steps.append(len(buf.actions))

    def record_action(self, action: Tensor, env_index: int = 0) -> None:
        """Buffers one executed control action of environment ``env_index``."""
        buf = self._check_env(env_index)
        action = torch.as_tensor(action)
        if action.shape[-1:] != (self.action_dim,) or action.numel() != self.action_dim:
            raise ValueError(
                f"SuccessMemory: an action must have shape ({self.action_dim},), got "
                f"{tuple(action.shape)}."
            )
        self._check_finite("action", action)
        if not buf.keys:
            raise RuntimeError(
                "SuccessMemory: record_decision must be called before the first action of an "
                "episode (an action window starts at a decision)."
            )
        buf.actions.append(action.detach().float().cpu().reshape(self.action_dim))

    def discard(self, env_index: int = 0) -> None:
        """Drops the running episode of ``env_index`` without writing anything."""
        buf = self._check_env(env_index)
        if buf.num_decisions:
            self._counters["discarded"] += 1
            self._counters["next_episode"] += 1
        buf.clear()

    def commit(
        self,
        env_index: int,
        progress_signal: Any = None,
        *,
        final_signal: Any = None,
        task: str | int = -1,
    ) -> CommitResult:
        """Ends the running episode of ``env_index``: calibrates progress and writes the prefix.

        The progress signal is either the one recorded with each decision
        (:meth:`record_decision` ``signal=``) plus ``final_signal``, or given whole as
        ``progress_signal``.

        Args:
            env_index (int): which environment's episode ends.
            progress_signal (optional): signal for the estimator, one value per decision plus
                one for the final observation (length ``num_decisions + 1``). Defaults to
                ``None`` (use the recorded signal).

        Keyword Args:
            final_signal (optional): the signal of the final observation, completing the
                recorded one. Defaults to ``None``.
            task (str or int, optional): task name (or id) of the episode. Defaults to ``-1``
                ("unspecified"), which never collides with a named task.

        Returns:
            a :class:`CommitResult`: the episode id, whether it was written, how many entries
            were written and evicted, and its :class:`~rts_torchrl.memory.ProgressCalibration`.

        Raises:
            RuntimeError: if the episode has no decision or no executed action.
            ValueError: if the signal is missing, given twice or of the wrong length; the
                episode stays buffered.
        """
        buf = self._check_env(env_index)
        if self.directory is not None:
            self._check_writable("commit")
        num = buf.num_decisions
        if num == 0:
            raise RuntimeError(f"SuccessMemory: env {env_index} has no recorded decision to commit.")
        if not buf.actions:
            raise RuntimeError(f"SuccessMemory: env {env_index} recorded no executed action.")
        signal = self._episode_signal(buf, env_index, progress_signal, final_signal)
        cal = calibrate_episode(
            signal, num, estimator=self.estimator, interval=self.interval, eta=self.eta
        )
        episode = self._counters["next_episode"]
        accepted = cal.accepted or not self.verify
        written = evicted = 0
        if accepted:
            last = cal.peak_step if (self.truncate and self.verify) else num - 1
            keep = min(last, num - 1) + 1
            entries = self._episode_entries(buf, keep, cal, episode, self.task_id(task))
            episode, written, evicted = self._store_episode(entries, task)
            self._counters["committed"] += 1
        else:
            self._counters["rejected"] += 1
        self._counters["next_episode"] += 1
        buf.clear()
        self._flush()
        self._sync_index()
        return CommitResult(episode=episode, accepted=accepted, written=written,
                            evicted=evicted, calibration=cal)

    def _store_episode(self, entries: TensorDict, task: str | int) -> tuple[int, int, int]:
        """Stores an accepted episode's entries; returns ``(episode id, written, evicted)``.

        Here: written into this memory under the id :meth:`commit` assigned. A memory that
        keeps its entries elsewhere (:class:`~rts_torchrl.fleet.FleetMemoryReplica` sends
        them to the fleet's host) overrides it."""
        written, evicted = self._write(entries)
        return int(entries["episode"][0]), written, evicted

    def _episode_signal(self, buf: EpisodeBuffer, env_index: int, progress_signal: Any,
                        final_signal: Any) -> Any:
        """The episode's signal, ``num_decisions + 1`` values: given whole, or as recorded."""
        if progress_signal is not None:
            if isinstance(progress_signal, Tensor):
                self._check_signal(progress_signal, "progress_signal")
            else:
                for value in progress_signal:
                    self._check_signal(value, "progress_signal")
            if buf.records_signals or final_signal is not None:
                raise ValueError(
                    f"SuccessMemory.commit: env {env_index} got progress_signal and also "
                    f"{'signals recorded with its decisions' if buf.records_signals else 'final_signal'}; "
                    "pass the whole signal or record it, not both."
                )
            return progress_signal
        if not buf.records_signals:
            raise ValueError(
                f"SuccessMemory.commit: env {env_index} recorded no progress signal; pass "
                "progress_signal (one value per decision plus the final one) or record "
                "signal= with each decision."
            )
        if final_signal is None:
            raise ValueError(
                f"SuccessMemory.commit: env {env_index} recorded its signal with its "
                "decisions; pass final_signal= (the signal of the final observation)."
            )
        self._check_signal(final_signal, "final_signal")
        signals = [*buf.signals, _snapshot(final_signal)]
        if isinstance(signals[-1], Tensor) and all(s is not None for s in signals):
            stacked = torch.stack(signals)  # [T + 1, *shape]; scalars (e.g. stage [1]) -> [T + 1]
            return stacked.reshape(len(signals)) if signals[-1].numel() == 1 else stacked
        return signals

    def _episode_entries(
        self, buf: EpisodeBuffer, keep: int, cal: ProgressCalibration, episode: int, task: int
    ) -> TensorDict:
        # a[t:t+H] of every control step t, padded with the last action and flagged in the
        # pad mask: TorchRL's ActionChunkTransform (done_key=None: the episode is one
        # trajectory); the decisions' windows are the rows at their start steps.
        actions = torch.stack(buf.actions)  # [T, A]
        chunks = self._chunker(TensorDict(actions=actions, batch_size=actions.shape[:1]))
        starts = torch.tensor(buf.decision_steps[:keep])
        windows, pad = chunks["windows"][starts], chunks["pad"][starts]
        steps = torch.arange(keep)
        # progress at a decision: the accumulated value at the last evaluation time <= t
        eval_idx = torch.searchsorted(cal.steps, steps, right=True) - 1
        progress = cal.progress[eval_idx] / 100.0
        now = time.time()
        return TensorDict(
            {
                "key": torch.stack(buf.keys[:keep]),
                "actions": windows,
                "pad_mask": pad,
                "episode": torch.full((keep,), episode, dtype=torch.int64),
                "step": steps.to(torch.int64),
                "task": torch.full((keep,), task, dtype=torch.int64),
                "progress": progress.float(),
                "score": torch.full((keep,), cal.score, dtype=torch.float32),
                "time": torch.full((keep,), now, dtype=torch.float64),
            },
            batch_size=[keep],
        )

    # ------------------------------------------------------------- direct I/O
    def extend(
        self,
        key: Tensor,
        actions: Tensor,
        *,
        pad_mask: Tensor | None = None,
        episode: Tensor | int = -1,
        step: Tensor | int = 0,
        task: str | int | Tensor = -1,
        progress: Tensor | float = 1.0,
        score: Tensor | float = 1.0,
    ) -> None:
        """Writes ``N`` entries directly (already verified), e.g. to seed a memory.

        Args:
            key (Tensor): ``[N, D]`` retrieval keys (normalised on the way in).
            actions (Tensor): ``[N, H, A]`` action windows.

        Keyword Args:
            pad_mask (Tensor, optional): ``[N, H]``, ``True`` for padded steps.
            episode, step, task, progress, score: per-entry metadata (broadcast).
        """
        if self.directory is not None:
            self._check_writable("extend")
        entries = self._direct_entries("extend", key, actions, pad_mask=pad_mask, episode=episode,
                                       step=step, task=task, progress=progress, score=score)
        self._write(entries)
        self._flush()
        self._sync_index()

    def append_episode(
        self,
        key: Tensor,
        actions: Tensor,
        *,
        pad_mask: Tensor | None = None,
        step: Tensor | int | None = None,
        task: str | int = -1,
        progress: Tensor | float = 1.0,
        score: Tensor | float = 1.0,
        source: str | None = None,
        sequence: int | None = None,
    ) -> AppendResult:
        """Writes one already verified episode under a new episode id, at most once.

        The write path of a memory that receives episodes other processes verified (the
        fleet's :class:`~rts_torchrl.fleet.SuccessMemoryHost`): the entries get this memory's
        next episode id and the current time. With ``source`` and ``sequence`` the episode is
        the ``sequence``-th of that producer: a ``sequence`` already written (a retried
        commit whose acknowledgement was lost) writes nothing and returns the recorded result
        with ``duplicate=True``, and the last sequence of every producer is saved in the same
        commit record as the entries, so this holds across a kill and a reopen. A producer's
        sequences must come in order: one past the last is written, a gap raises, and the
        last one sent again with other entries raises (two producers with one name).

        Args:
            key (Tensor): ``[N, D]`` retrieval keys (normalised on the way in).
            actions (Tensor): ``[N, H, A]`` action windows.

        Keyword Args:
            pad_mask (Tensor, optional): ``[N, H]``, ``True`` for padded steps.
            step (Tensor, optional): decision index of each entry. Defaults to ``0..N-1``.
            task (str or int, optional): the episode's task. Defaults to ``-1``.
            progress, score: per-entry metadata (broadcast).
            source (str, optional): the producer (e.g. a robot's name).
            sequence (int, optional): the producer's episode number, from ``0``.

        Returns:
            an :class:`AppendResult`.

        Raises:
            ValueError: on a ``sequence`` without ``source`` (or the reverse), a gap in a
                producer's sequence, or malformed entries (nothing is written).

        Examples:
            >>> import torch
            >>> memory = SuccessMemory(2, 1, 1)
            >>> keys, acts = torch.eye(2), torch.zeros(2, 1, 1)
            >>> memory.append_episode(keys, acts, source="robot-0", sequence=0)
            AppendResult(episode=0, written=2, evicted=0, duplicate=False)
            >>> memory.append_episode(keys, acts, source="robot-0", sequence=0)  # a retry
            AppendResult(episode=0, written=2, evicted=0, duplicate=True)
            >>> memory.append_episode(keys, acts, source="robot-1", sequence=0).episode, len(memory)
            (1, 4)
            >>> memory.sources()["robot-0"]["sequence"]
            0
        """
        if self.directory is not None:
            self._check_writable("append_episode")
        if (source is None) != (sequence is None):
            raise ValueError("SuccessMemory.append_episode: pass source and sequence together "
                             f"(got source={source!r}, sequence={sequence!r}).")
        digest = None
        if source is not None:
            sequence = int(sequence)
            digest = _episode_digest(key, actions)
            last = self._sources.get(str(source))
            # a producer this memory has no record of starts where it says (e.g. after a
            # repair that lost the record)
            expected = sequence if last is None else last["sequence"] + 1
            if last is not None and sequence <= last["sequence"]:
                if sequence == last["sequence"]:
                    if last.get("digest", digest) != digest:
                        raise ValueError(
                            f"SuccessMemory.append_episode: {source!r} sent sequence {sequence} "
                            "again with other entries than the episode written under it: two "
                            "producers share that name (give every robot its own).")
                    return AppendResult(last["episode"], last["written"], last["evicted"], True)
                raise ValueError(
                    f"SuccessMemory.append_episode: {source!r} sent sequence {sequence}, older "
                    f"than its last written one ({last['sequence']}); only the last one is "
                    "remembered, so a retry must come before the producer's next episode.")
            if sequence != expected:
                raise ValueError(
                    f"SuccessMemory.append_episode: {source!r} sent sequence {sequence} but "
                    f"{expected} is the next one (a producer sends its episodes in order, "
                    "starting at 0 or after the last acknowledged one: SuccessMemory.sources()).")
        key = torch.as_tensor(key)
        n = key.shape[0] if key.ndim else 0
        if n == 0:
            raise ValueError("SuccessMemory.append_episode: the episode has no entries (key must "
                             f"be [N >= 1, D], got {tuple(key.shape)}).")
        episode = self._counters["next_episode"]
        entries = self._direct_entries(
            "append_episode", key, actions, pad_mask=pad_mask, episode=episode,
            step=torch.arange(n) if step is None else step, task=task, progress=progress,
            score=score)
        written, evicted = self._write(entries)
        self._counters["next_episode"] += 1
        self._counters["committed"] += 1
        if source is not None:
            self._sources[str(source)] = {"sequence": sequence, "episode": episode,
                                          "written": written, "evicted": evicted,
                                          "digest": digest}
        self._flush()
        self._sync_index()
        return AppendResult(episode, written, evicted, False)

    def sources(self) -> dict[str, dict[str, int]]:
        """The last episode :meth:`append_episode` wrote for each producer:
        ``{source: {"sequence", "episode", "written", "evicted"}}`` (a copy)."""
        return {k: dict(v) for k, v in self._sources.items()}

    def episodes_after(self, episode: int) -> TensorDict:
        """The stored entries of episodes with an id above ``episode``, oldest first.

        Episode ids grow with every commit, so a reader that applied everything up to
        episode ``e`` gets exactly what it has not seen (entries since evicted are gone).

        Examples:
            >>> import torch
            >>> memory = SuccessMemory(2, 1, 1)
            >>> for _ in range(3):
            ...     _ = memory.append_episode(torch.eye(2), torch.zeros(2, 1, 1))
            >>> memory.episodes_after(0)["episode"].tolist()
            [1, 1, 2, 2]
        """
        if len(self) == 0:
            return TensorDict({}, batch_size=[0])
        episodes = self.column("episode")
        rows = torch.nonzero(episodes > int(episode)).squeeze(-1)
        if rows.numel() == 0:
            return self.get(rows)
        if self._rows > self.max_size:  # wrapped: storage order is not FIFO order
            age = (rows - self._cursor()) % len(self)
            rows = rows[torch.argsort(age)]
        return self.get(rows)

    def _direct_entries(self, owner: str, key, actions, *, pad_mask, episode, step, task,
                        progress, score) -> TensorDict:
        """Checked entries of :meth:`extend` / :meth:`append_episode` (nothing written)."""
        owner = f"SuccessMemory.{owner}"
        key = torch.as_tensor(key)
        actions = torch.as_tensor(actions)
        if key.ndim != 2:
            raise ValueError(f"{owner}: key must be [N, D], got {tuple(key.shape)}.")
        key = self._check_key(key)
        if actions.ndim != 3 or actions.shape[0] != key.shape[0] or actions.shape[2] != self.action_dim:
            raise ValueError(
                f"{owner}: actions must be [N={key.shape[0]}, H={self.horizon}, "
                f"A={self.action_dim}], got {tuple(actions.shape)}."
            )
        if actions.shape[1] != self.horizon:
            raise ValueError(
                f"{owner}: actions have horizon {actions.shape[1]}, the memory "
                f"stores chunks of horizon {self.horizon}."
            )
        self._check_finite("actions", actions)
        n = key.shape[0]
        if pad_mask is None:
            pad_mask = torch.zeros(n, self.horizon, dtype=torch.bool)
        elif tuple(pad_mask.shape) != (n, self.horizon):
            raise ValueError(
                f"{owner}: pad_mask must be [{n}, {self.horizon}], got "
                f"{tuple(pad_mask.shape)}."
            )
        for name, value in (("progress", progress), ("score", score)):
            value = torch.as_tensor(value, dtype=torch.float64)
            if not torch.isfinite(value).all():
                raise ValueError(f"{owner}: {name} contains NaN or Inf; nothing was written.")
        if isinstance(task, str):
            task = self.task_id(task)

        def col(value, dtype):
            return torch.as_tensor(value, dtype=dtype).expand(n).clone()

        entries = TensorDict(
            {
                "key": key,
                "actions": actions.detach().float().cpu(),
                "pad_mask": pad_mask.to(torch.bool).cpu(),
                "episode": col(episode, torch.int64),
                "step": col(step, torch.int64),
                "task": col(task, torch.int64),
                "progress": col(progress, torch.float32),
                "score": col(score, torch.float32),
                "time": col(time.time(), torch.float64),
            },
            batch_size=[n],
        )
        return entries

    def _sync_index(self) -> None:
        """Brings the attached index up to the committed rows (and saves it now and then),
        and the float16 copy of the keys where the exact search uses it: encoded at the
        commit, between episodes, not by the next decision's search."""
        if self.index is not None:
            self.index.sync(self)
            self.index.maybe_save(self)
        self._sync_float16()

    def _sync_float16(self) -> None:
        """Encodes what was written since into the float16 copy of the keys, where the exact
        search uses it (:meth:`_float16_in_use`)."""
        if self._float16_in_use():
            self._float16.update(self)

    def _index_in_use(self) -> bool:
        """Whether :meth:`search` asks the approximate index (attached and ready)."""
        return self.index is not None and self.index.ready(self)

    def _float16_in_use(self) -> bool:
        """Whether the exact search of one query tries the float16 pre-scan first
        (``float16_search``, at least :attr:`Float16KeyCodes.MIN_VALUES` key values, no index
        in use)."""
        return (getattr(self, "float16_search", False)
                and len(self) * self.key_dim >= Float16KeyCodes.MIN_VALUES
                and not self._index_in_use())

    def search(self, query: Tensor, k: int, threshold: float = float("-inf"),
               valid: Tensor | None = None, *,
               normalized: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """Top-``k`` entries by cosine similarity: the contract of
        :func:`~rts_torchrl.functional.cosine_topk` over :meth:`keys`.

        Exact, unless an attached :class:`~rts_torchrl.memory.ApproximateKeyIndex` is
        :meth:`~rts_torchrl.memory.ApproximateKeyIndex.ready` (the memory holds at least its
        ``min_size`` entries): then the index finds the candidates (their similarities are
        exact). With ``valid`` (e.g. :meth:`task_mask`), the index is asked for ``4 k``
        candidates and a query left with fewer than ``k`` valid ones falls back to the exact
        search over the valid rows.

        Args:
            query (Tensor): ``[B, D]`` query keys (normalised here).
            k (int): candidates per query.
            threshold (float, optional): similarity gate. Defaults to ``-inf``.
            valid (Tensor, optional): ``[N]`` usable rows. Defaults to ``None`` (all).

        Keyword Args:
            normalized (bool, optional): the query is already L2-normalised (it is used as
                given, bit for bit). Defaults to ``False``.

        Returns:
            ``(sims [B, k], rows [B, k], mask [B, k])`` as :func:`cosine_topk` returns them.

        Examples:
            >>> import torch
            >>> memory = SuccessMemory(2, 1, 1)
            >>> memory.extend(torch.tensor([[1.0, 0.0], [0.6, 0.8]]), torch.zeros(2, 1, 1))
            >>> sims, rows, mask = memory.search(torch.tensor([[1.0, 0.0]]), k=3, threshold=0.5)
            >>> rows.tolist(), mask.tolist()
            ([[0, 1, 0]], [[True, True, False]])
        """
        if query.ndim != 2 or query.shape[-1] != self.key_dim:
            raise ValueError(
                f"SuccessMemory.search: query must be [B, {self.key_dim}], got "
                f"{tuple(query.shape)}.")
        if k < 1:
            raise ValueError(f"SuccessMemory.search: k must be >= 1, got {k}.")
        if threshold != threshold:
            raise ValueError("SuccessMemory.search: threshold must not be NaN (use -inf).")
        check_finite(query, "SuccessMemory.search", "the query")
        if not normalized:
            query = torch.nn.functional.normalize(query, dim=-1)
        if not self._index_in_use():
            if query.shape[0] == 1 and self._float16_in_use():
                found = self._float16.search(self, query, k, valid)
                if found is not None:
                    return gate_topk(*found, k, threshold)
            if valid is None:
                found = self._exact_one(query, k, threshold)
                if found is not None:
                    return found
            return _cosine_topk(query, self.keys(), k, threshold, valid, normalized=True)
        fetch = k if valid is None else min(len(self), 4 * k)
        sims, rows = self.index.search(query, fetch)
        if valid is not None:
            valid = valid.to(torch.bool)
            ok = (rows >= 0) & valid[rows.clamp_min(0)]
            sims = sims.masked_fill(~ok, float("-inf"))
            sims, order = sims.sort(dim=-1, descending=True)
            rows = rows.gather(-1, order)
            short = torch.isinf(sims[:, k - 1]) if fetch >= k else torch.ones(
                sims.shape[0], dtype=torch.bool)
            short &= valid.sum() > torch.isfinite(sims).sum(-1)
            if bool(short.any()):  # too few valid candidates found: exact over the valid rows
                exact = cosine_topk(query[short], self.keys(), max(k, fetch), valid=valid,
                                    normalized=True)
                sims[short], rows[short] = exact[0][:, :fetch], exact[1][:, :fetch]
        return gate_topk(sims, rows, k, threshold)

    def _exact_one(self, query: Tensor, k: int,
                   threshold: float) -> tuple[Tensor, Tensor, Tensor] | None:
        """:meth:`search` of one unit query ``[1, D]`` (used as given) over all rows, bit for
        bit, in the fewest tensor ops (without the general path's argument checks, slicing and
        padding: a retriever's search of 249 entries 35-45 us faster warm): the float32 scan
        and its top ``k``, one finiteness check, the gate. ``None`` where the general path
        must run: another shape or dtype, fewer than ``k`` entries, an approximate index or
        the float16 pre-scan in use, a NaN threshold, or a NaN / +inf similarity among the
        top ``k`` (it raises there; a -inf one is kept, as there)."""
        if (len(self) < k or k < 1 or query.shape != (1, self.key_dim) or threshold != threshold
                or self._index_in_use() or self._float16_in_use()):
            return None
        keys = self.column("key")
        if keys.dtype != query.dtype or keys.device != query.device:
            return None
        sims, rows = (query @ keys.T).topk(k, dim=-1)
        if not all(map(math.isfinite, sims.tolist()[0])):
            return None
        return sims, rows, sims >= threshold

    def _data(self) -> TensorDict | None:
        if len(self) == 0:
            return None
        return self._rb.storage.get(slice(0, len(self)))

    def keys(self) -> Tensor:
        """``[N, D]`` unit-norm keys of the stored entries (a view of the storage)."""
        if len(self) == 0:
            return torch.empty(0, self.key_dim)
        return self.column("key")

    def column(self, name: str, rows: Tensor | slice | None = None) -> Tensor:
        """One field of the stored entries, read from the storage directly.

        What a decision needs (the candidates' ``actions``, their ``episode`` ids) without
        building a TensorDict of every field first (:meth:`get`): ~8 us instead of ~100 us.

        Args:
            name (str): a field of the entries (``key``, ``actions``, ``pad_mask``,
                ``episode``, ``step``, ``task``, ``progress``, ``score``, ``time``).
            rows (Tensor or slice, optional): storage rows; ``None`` = all stored rows (a
                view). Defaults to ``None``.

        Examples:
            >>> import torch
            >>> memory = SuccessMemory(2, 1, 1)
            >>> memory.extend(torch.eye(2), torch.tensor([[[5.0]], [[7.0]]]), episode=3)
            >>> memory.column("actions", torch.tensor([1, 0]))[:, 0, 0], memory.column("episode")
            (tensor([7., 5.]), tensor([3, 3]))
        """
        if name not in self._fields:
            raise KeyError(f"SuccessMemory.column: no field {name!r}; fields: {list(self._fields)}.")
        if len(self) == 0:
            raise IndexError("SuccessMemory: the memory is empty.")
        values = self._rb.storage._storage.get(name)  # the storage's own TensorDict
        if hasattr(values, "as_tensor"):
            values = values.as_tensor()
        return values[: len(self)] if rows is None else values[: len(self)][rows]

    def get(self, index: int | Tensor | slice) -> TensorDict:
        """Entries at storage rows ``index``."""
        data = self._data()
        if data is None:
            raise IndexError("SuccessMemory: the memory is empty.")
        return data[index]

    def task_mask(self, task: str | int | None) -> Tensor | None:
        """``[N]`` rows belonging to ``task`` (``None`` = all rows, returned as ``None``)."""
        if task is None:
            return None
        data = self._data()
        if data is None:
            return torch.zeros(0, dtype=torch.bool)
        if isinstance(task, str) and task not in self._tasks:
            return torch.zeros(len(self), dtype=torch.bool)
        return data.get("task") == self.task_id(task)

    def chronological(self) -> TensorDict:
        """All stored entries, oldest first (FIFO order)."""
        data = self._data()
        if data is None:
            return TensorDict({}, batch_size=[0])
        if self._rows <= self.max_size:  # the ring has not wrapped: storage order is FIFO order
            return data
        order = (torch.arange(len(self)) + self._cursor()) % len(self)
        return data[order]

    @property
    def next_episode(self) -> int:
        """The id the next committed (or discarded) episode gets; ids only grow."""
        return self._counters["next_episode"]

    def stats(self) -> dict[str, Any]:
        """Counters of the memory: size, capacity, episodes and entries seen."""
        total = self._counters["committed"] + self._counters["rejected"]
        return {
            "size": len(self),
            "capacity": self.capacity,
            "episodes_committed": self._counters["committed"],
            "episodes_rejected": self._counters["rejected"],
            "episodes_discarded": self._counters["discarded"],
            "entries_written": self._counters["written"],
            "entries_evicted": self._counters["evicted"],
            "accept_rate": self._counters["committed"] / total if total else 0.0,
            "tasks": dict(self._tasks),
        }

    # ------------------------------------------------------------ persistence
    def _meta(self) -> dict[str, Any]:
        return {
            "format_version": _FORMAT_VERSION,
            "key_dim": self.key_dim,
            "horizon": self.horizon,
            "action_dim": self.action_dim,
            "capacity": self.capacity,
            "generation": self._generation,
            "max_size": self.max_size,
            "length": len(self),
            "rows": self._rows,
            # RoundRobinWriter's own state_dict, saved beside the counters it must agree
            # with (one atomic file), restored with its load_state_dict
            "writer": self._rb.writer.state_dict(),
            "counters": dict(self._counters),
            "tasks": dict(self._tasks),
            "commit": self._commit,
            "sources": {k: dict(v) for k, v in self._sources.items()},
            "checksums": {"block_rows": files.BLOCK_ROWS, "length": len(self),
                          "blocks": list(self._checksums)},
        }

    def _commit_record(self) -> None:
        """Writes ``memory.json`` (atomically): from now on it is what a reopen serves."""
        self._commit += 1
        # compact: json's C encoder (an indented dump runs the pure-Python one, ~2 ms a
        # commit for the block checksums of a 1M-entry memory)
        atomic_write_json(self.directory / _META, self._meta(), indent=None)

    def _flush(self) -> None:
        """Commits what was written: storage rows to disk, then (atomically) ``memory.json``."""
        if self.directory is None:
            return
        self._check_writable("commit")
        files.flush(self._arrays, self._dirty)  # only the rows this commit wrote
        self._checksums = files.block_checksums(self._arrays, len(self), self._dirty,
                                                self._checksums,
                                                previous_length=self._checksum_length)
        self._checksum_length = len(self)
        self._dirty.clear()
        self._commit_record()
        if self._journaled:
            files.remove_journal(self.directory)
            self._journaled = False

    def _open_directory(self) -> None:
        path = self.directory
        if self.read_only:
            if not path.is_dir():
                raise FileNotFoundError(f"SuccessMemory: {path} is not a directory.")
        else:
            path.mkdir(parents=True, exist_ok=True)
            self._lock = files.DirectoryLock(path)
        meta = files.read_meta(path)
        for _ in range(3):
            if meta is None:
                break
            try:
                self._restore(meta)
                return
            except files.DamagedMemoryError:
                again = files.read_meta(path) if self.read_only else None
                if again is None or again.get("commit") == meta.get("commit"):
                    raise
                meta = again  # a writer committed while this reader verified: read the new state
        generations = files.storage_generations(path)
        if generations:
            raise files.damaged(
                path, f"{_META} is missing but storage_{generations[-1]}/ remains (refusing to "
                "start over on top of its entries)")
        if self.read_only:
            raise FileNotFoundError(f"SuccessMemory: {path} holds no success memory (no {_META}).")
        # a new memory: the commit record first (0 entries), then the files it names
        size = self._start_size()
        self._generation = 0
        self._rb = self._ram_buffer(size)
        self._commit_record()
        files.create_generation(self._storage_dir(0), self._fields, size, self._layout(size, 0))
        self._rb = self._file_buffer(self._map(0, size), size)

    def _restore(self, meta: dict[str, Any]) -> None:
        path = self.directory
        for name in ("key_dim", "horizon", "action_dim"):
            if meta[name] != getattr(self, name):
                raise ValueError(
                    f"SuccessMemory: the memory in {path} has {name}={meta[name]}, "
                    f"but {name}={getattr(self, name)} was requested. Open it with matching "
                    "dimensions or choose another directory."
                )
        if meta["capacity"] != self.capacity:
            raise ValueError(
                f"SuccessMemory: the memory in {path} was created with capacity="
                f"{meta['capacity']}, got capacity={self.capacity}."
            )
        length, size, generation = meta["length"], meta["max_size"], meta["generation"]
        if meta["format_version"] != 1 and (
                "rows" not in meta or "writer" not in meta or not isinstance(meta["rows"], int)
                or min(meta["rows"], size) != length):
            raise files.damaged(
                path, f"{_META} is inconsistent (rows={meta.get('rows')!r}, max_size={size}, "
                f"length={length})")
        self._generation = generation
        self._commit = int(meta.get("commit", 0))
        self._counters.update(meta["counters"])
        self._tasks = dict(meta["tasks"])
        self._sources = {str(k): dict(v) for k, v in meta.get("sources", {}).items()}
        problem = files.file_problem(self._storage_dir(generation), self._fields, size)
        if problem is not None:
            if length:
                raise files.damaged(path, problem)
            if self.read_only:  # nothing committed yet: serve an empty memory
                self._rb, self._rows = self._ram_buffer(size), 0
                return
            files.create_generation(self._storage_dir(generation), self._fields, size,
                                    self._layout(size, generation))
        arrays = self._map(generation, size)
        journal = files.read_journal(path, self._fields)
        rolled_back_privately = False
        if journal is not None:
            if journal["commit"] == self._commit and journal["generation"] == generation:
                files.apply_journal(arrays, journal)  # the interrupted commit never happened
                rolled_back_privately = self.read_only  # in this reader's copy-on-write pages
                if not self.read_only:
                    files.flush(arrays)
            if not self.read_only:
                files.remove_journal(path)
        # the checksum pass reads every row and unmaps each block once read; not where a
        # reader rolled a journal back: those rows live in its own copy-on-write pages
        release = not rolled_back_privately
        recorded = meta.get("checksums")
        if recorded is None:  # written before checksums: sizes were checked
            self._checksums = files.block_checksums(arrays, length, release=release)
            self._checksum_length = length
        else:
            blocks = recorded.get("blocks") if isinstance(recorded, dict) else None
            if not isinstance(blocks, list) or recorded.get("block_rows") != files.BLOCK_ROWS:
                raise files.damaged(path, f"{_META} records its checksums in an unknown layout")
            if recorded.get("length", length) != length:
                raise files.damaged(
                    path, f"{_META} records {length} entries but its checksums cover "
                    f"{recorded.get('length')!r}")
            bad = files.bad_blocks(arrays, length, blocks, release=release)
            if bad:
                rows = sum(min(files.BLOCK_ROWS, length - b * files.BLOCK_ROWS) for b in bad)
                raise files.damaged(
                    path, f"{rows} of {length} entries in storage_{generation}/ do not match the "
                    f"checksums {_META} records (commit {self._commit})")
            self._checksums = list(blocks)
            self._checksum_length = length
        if not self.read_only:
            files.remove_stale(path, generation)
        files.warn_unknown(path, files.unknown_files(path, generation, self._fields))
        self._rb = self._file_buffer(arrays, size)
        if meta["format_version"] == 1:
            self._rows = length
            self._migrate_v1(meta)
            return
        self._rb.writer.load_state_dict(meta["writer"])
        self._rows = meta["rows"]

    def _migrate_v1(self, meta: dict[str, Any]) -> None:
        """Format 1 kept TorchRL's private cursor: rewrite the entries oldest first (rows 0..)."""
        length = meta["length"]
        entries, order = None, None
        if length:
            entries = self._rb.storage.get(slice(0, length))
            start = meta["cursor"] if length == meta["max_size"] else 0
            order = (torch.arange(length) + start) % length
        self._replace_buffer(meta["max_size"], entries, order)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the memory: its entries and counters.

        ``entries`` are the stored rows in storage order, sharing memory with the storage (as
        :meth:`torch.nn.Module.state_dict` does: nothing is copied, so a state of a large
        memory costs no RAM); ``meta["rows"]`` gives the FIFO position. Save it (or clone it)
        before writing to the memory again.
        """
        data = self._data()
        entries = data if data is not None else TensorDict({}, batch_size=[0])
        return {"meta": self._meta(), "entries": entries, "order": "storage"}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Replaces the content with that of :meth:`state_dict` (dimensions must match).

        A state with more entries than this memory's ``capacity`` keeps the newest ones.
        """
        meta, entries = state_dict["meta"], state_dict["entries"]
        for name in ("key_dim", "horizon", "action_dim"):
            if meta[name] != getattr(self, name):
                raise ValueError(
                    f"SuccessMemory.load_state_dict: {name}={meta[name]} in the state, "
                    f"{name}={getattr(self, name)} in this memory."
                )
        if self.directory is not None:
            self._check_writable("load_state_dict")
        n = entries.shape[0]
        if state_dict.get("order") == "storage" and meta.get("rows", n) > n and n:
            order = (torch.arange(n) + meta["rows"] % n) % n  # the ring wrapped: oldest first
        else:
            order = torch.arange(n)  # not wrapped, or a state saved oldest first
        self._counters.update(meta["counters"])
        if self.capacity is not None and n > self.capacity:
            # a smaller memory keeps the newest entries, FIFO
            self._counters["evicted"] += n - self.capacity
            order = order[n - self.capacity :]
        self._tasks = dict(meta["tasks"])
        self._sources = {str(k): dict(v) for k, v in meta.get("sources", {}).items()}
        for buf in self.buffers:
            buf.clear()
        self._replace_buffer(max(self._start_size(), order.numel()), entries if n else None, order)
        self._sync_index()

    def __repr__(self) -> str:
        where = "RAM" if self.directory is None else str(self.directory)
        return (
            f"{type(self).__name__}(size={len(self)}, capacity={self.capacity}, key_dim="
            f"{self.key_dim}, horizon={self.horizon}, action_dim={self.action_dim}, storage={where})"
        )
