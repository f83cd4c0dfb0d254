"""The fleet's success memory, hosted by one process that every robot commits to."""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rts_torchrl.memory import ApproximateKeyIndex, SuccessMemory

__all__ = ["SuccessMemoryHost", "ENTRY_COLUMNS", "episode_payload"]

#: the columns a robot sends with an episode (the host sets ``episode``, ``task`` and ``time``)
ENTRY_COLUMNS = ("key", "actions", "pad_mask", "step", "progress", "score")
_SERVED_COLUMNS = (*ENTRY_COLUMNS, "episode", "task", "time")
_PARTITION_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def episode_payload(entries, task: str | int) -> dict[str, Any]:
    """One verified episode as plain arrays for the host (``entries``: the rows a
    :meth:`SuccessMemory.commit` would write)."""
    cols = {name: entries.get(name).detach().cpu().numpy() for name in ENTRY_COLUMNS}
    return {"columns": cols, "task": task}


class SuccessMemoryHost:
    """The success memory a fleet shares: persisted :class:`SuccessMemory` partitions, many
    writers, many readers, each commit exactly once.

    A partition is one memory, in its own directory ``directory/<name>``: ``"fleet"`` when
    every robot shares one memory, ``"robot-<i>"`` for robots that keep their own (the
    isolated scope). Robots verify their episodes themselves and send the accepted entries
    with :meth:`commit`, tagged ``(source, sequence)``; the partition's
    :meth:`SuccessMemory.append_episode` gives them the next episode id and records the
    producer's last sequence in the same atomic commit record, so a retried commit (its
    acknowledgement was lost to a kill of either side) is written once, also after the host
    was killed and reopened the directory. Readers keep replicas in sync with
    :meth:`changes` (a long poll: it returns as soon as a newer episode was committed).

    The class is plain Python (thread-safe: one lock per host, as a threaded Ray actor
    calls it from several threads); :func:`rts_torchrl.fleet.start_host` runs it as a Ray
    actor that Ray restarts when its process dies.

    Args:
        directory (str or Path): where the partitions are persisted.
        key_dim (int): size of a retrieval key.
        horizon (int): chunk horizon ``H``.
        action_dim (int): size of one action.

    Keyword Args:
        capacity (int, optional): capacity of each partition (FIFO). Defaults to ``None``.
        index_min_size (int, optional): attach an
            :class:`~rts_torchrl.memory.ApproximateKeyIndex` from this many entries
            (``None``: exact only). Defaults to ``None``.
        index_nprobe (int, optional): the index's ``nprobe``. Defaults to ``32``.

    Examples:
        >>> import tempfile, torch
        >>> host = SuccessMemoryHost(tempfile.mkdtemp(), key_dim=2, horizon=1, action_dim=1)
        >>> episode = {"columns": {"key": torch.eye(2).numpy(), "actions": torch.zeros(2, 1, 1).numpy()},
        ...            "task": "transfer_cube"}
        >>> ack = host.commit("fleet", "robot-0", 0, episode)
        >>> ack["episode"], ack["written"], ack["duplicate"]
        (0, 2, False)
        >>> host.commit("fleet", "robot-0", 0, episode)["duplicate"]  # the retry of a lost ack
        True
        >>> changes = host.changes("fleet", after=-1)
        >>> changes["last"], changes["columns"]["episode"].tolist(), changes["tasks"]
        (0, [0, 0], {'0': 'transfer_cube'})
        >>> host.producer("fleet", "robot-0")["sequence"], host.producer("fleet", "robot-1")["sequence"]
        (0, -1)
        >>> host.close()
    """

    def __init__(self, directory: str | os.PathLike, key_dim: int, horizon: int,
                 action_dim: int, *, capacity: int | None = None,
                 index_min_size: int | None = None, index_nprobe: int = 32) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._dims = (int(key_dim), int(horizon), int(action_dim))
        self._capacity = capacity
        self._index = (index_min_size, index_nprobe)
        self._memories: dict[str, SuccessMemory] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._started = time.time()
        # partitions already on disk are reopened now (a restarted host serves them at once)
        for path in sorted(self.directory.iterdir()):
            if path.is_dir() and (path / "memory.json").exists():
                self._memory(path.name)

    def _memory(self, partition: str) -> SuccessMemory:
        memory = self._memories.get(partition)
        if memory is not None:
            return memory
        if not isinstance(partition, str) or not _PARTITION_RE.match(partition):
            raise ValueError(
                f"SuccessMemoryHost: a partition is a name of letters, digits, '_', '.' or "
                f"'-' (e.g. 'fleet' or 'robot-3'), got {partition!r}.")
        min_size, nprobe = self._index
        index = None if min_size is None else ApproximateKeyIndex(min_size=min_size, nprobe=nprobe)
        memory = SuccessMemory(*self._dims, capacity=self._capacity,
                               directory=self.directory / partition, index=index)
        self._memories[partition] = memory
        return memory

    def pid(self) -> int:
        """The host's process id (the fault tests kill it)."""
        return os.getpid()

    def layout(self) -> dict[str, Any]:
        """``{"key_dim", "horizon", "action_dim", "capacity"}`` of every partition: a replica
        must hold the same (the same FIFO order needs the same capacity)."""
        key_dim, horizon, action_dim = self._dims
        return {"key_dim": key_dim, "horizon": horizon, "action_dim": action_dim,
                "capacity": self._capacity}

    def commit(self, partition: str, source: str, sequence: int,
               episode: dict[str, Any]) -> dict[str, Any]:
        """Writes one verified episode of ``source`` into ``partition``, at most once.

        Args:
            partition (str): the memory to write to.
            source (str): the producer (a robot's name).
            sequence (int): the producer's episode number in that partition (from
                :meth:`producer`'s ``sequence + 1``, then one more per acknowledged commit).
            episode (dict): ``{"columns": {name: array}, "task": name or id}``
                (:func:`episode_payload`).

        Returns:
            the acknowledgement ``{"episode", "written", "evicted", "duplicate", "size",
            "time"}``: once this returns, the episode is on disk.
        """
        # arrays from Ray are read-only views of its object store: copied into tensors
        cols = {name: torch.from_numpy(np.array(value))
                for name, value in episode["columns"].items()}
        missing = [c for c in ("key", "actions") if c not in cols]
        if missing:
            raise ValueError(f"SuccessMemoryHost.commit: the episode has no {missing} column.")
        with self._changed:
            memory = self._memory(partition)
            try:
                result = memory.append_episode(
                    cols["key"], cols["actions"], pad_mask=cols.get("pad_mask"),
                    step=cols.get("step"), task=episode.get("task", -1),
                    progress=cols.get("progress", 1.0), score=cols.get("score", 1.0),
                    source=str(source), sequence=int(sequence))
            except ValueError:
                raise  # refused before anything was written
            except BaseException:
                # the write or its flush failed (I/O): what this process holds may be ahead of
                # the disk; serve the partition again from its directory (the last commit)
                memory.close()
                del self._memories[partition]
                raise
            self._changed.notify_all()
            return {"episode": result.episode, "written": result.written,
                    "evicted": result.evicted, "duplicate": result.duplicate,
                    "size": len(memory), "time": time.time()}

    def producer(self, partition: str, source: str) -> dict[str, Any]:
        """The last episode ``source`` committed to ``partition``:
        ``{"sequence", "episode", "written", "evicted"}`` (``sequence=-1``: none yet). Its
        next commit carries ``sequence + 1``."""
        with self._lock:
            last = self._memory(partition).sources().get(str(source))
            return {"sequence": -1, "episode": -1, "written": 0, "evicted": 0} if last is None \
                else last

    def changes(self, partition: str, after: int, wait_s: float = 0.0) -> dict[str, Any]:
        """The entries of episodes above ``after`` in ``partition``, oldest first.

        With ``wait_s > 0`` the call waits up to that long for a commit when there is
        nothing newer (a long poll).

        Returns:
            ``{"last": newest episode id or -1, "columns": {name: array}, "tasks": {id: name},
            "size": entries in the partition}``.
        """
        deadline = time.monotonic() + max(0.0, float(wait_s))
        with self._changed:
            memory = self._memory(partition)
            while self._last(memory) <= after:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            rows = memory.episodes_after(int(after))
            cols = {} if rows.shape[0] == 0 else {
                name: rows.get(name).numpy() for name in _SERVED_COLUMNS}  # a gathered copy
            tasks = {str(i): name for name, i in memory.stats()["tasks"].items()}
            return {"last": self._last(memory), "columns": cols, "tasks": tasks,
                    "size": len(memory)}

    def search(self, partition: str, query, k: int, threshold: float = float("-inf")
               ) -> dict[str, Any]:
        """Retrieval on the host (remote retrieval per decision, the alternative to a local
        replica that ``benchmarks/bench_fleet.py`` measures): the top-``k`` of
        :meth:`SuccessMemory.search` for ``query`` ``[B, D]`` with the candidates' actions and
        episodes, as arrays."""
        with self._lock:
            memory = self._memory(partition)
            query = torch.from_numpy(np.array(query))
            if len(memory) == 0:
                b = query.shape[0]
                return {"sims": np.full((b, k), -np.inf, np.float32),
                        "rows": np.zeros((b, k), np.int64), "mask": np.zeros((b, k), bool),
                        "actions": np.zeros((b, k, memory.horizon, memory.action_dim), np.float32),
                        "episodes": np.full((b, k), -1, np.int64)}
            sims, rows, mask = memory.search(query, k, threshold)
            flat = rows.reshape(-1)
            return {"sims": sims.numpy(), "rows": rows.numpy(), "mask": mask.numpy(),
                    "actions": memory.column("actions", flat).reshape(
                        *rows.shape, memory.horizon, memory.action_dim).numpy(),
                    "episodes": memory.column("episode", flat).reshape(rows.shape).numpy()}

    @staticmethod
    def _last(memory: SuccessMemory) -> int:
        return memory.next_episode - 1

    def stats(self) -> dict[str, Any]:
        """``{partition: SuccessMemory.stats() plus its producers' last commits}``."""
        with self._lock:
            return {name: {**m.stats(), "sources": m.sources()}
                    for name, m in self._memories.items()}

    def close(self) -> None:
        """Closes every partition (each released its directory lock)."""
        with self._lock:
            for memory in self._memories.values():
                memory.close()
            self._memories.clear()
