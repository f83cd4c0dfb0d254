"""A robot's copy of the fleet's success memory, kept in sync from the host's commits."""

from __future__ import annotations

import collections
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform

from rts_torchrl.fleet.host import episode_payload
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.memory.success_memory import _episode_digest

__all__ = ["FleetMemoryReplica", "FleetMemorySync", "delay_quantiles", "read_acks_file"]

log = logging.getLogger("rts_torchrl.fleet")


@dataclass
class _Outgoing:
    sequence: int
    payload: dict[str, Any]
    queued: float
    done: threading.Event = field(default_factory=threading.Event)
    ack: dict[str, Any] | None = None


def delay_quantiles(values: list[float]) -> dict[str, float | int | None]:
    """``{"median", "p99", "n"}`` of delays in seconds (``None`` without any).

    Examples:
        >>> delay_quantiles([0.1, 0.2, 0.3])["median"], delay_quantiles([])
        (0.2, {'median': None, 'p99': None, 'n': 0})
    """
    if not values:
        return {"median": None, "p99": None, "n": 0}
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p99": float(np.quantile(v, 0.99)), "n": int(v.size)}


def read_acks_file(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The acknowledgements a :class:`FleetMemoryReplica` logged to ``path`` (JSON lines;
    a line a kill cut short is skipped; no file: none)."""
    path = Path(path)
    acks = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                acks.append(json.loads(line))
            except ValueError:
                continue
    return acks


def call_host(host, method: str, *args, timeout: float):
    """``host.method(*args)``: through Ray (``ray.get`` with ``timeout``) for an actor
    handle, directly for a :class:`~rts_torchrl.fleet.SuccessMemoryHost` in this process."""
    fn = getattr(host, method)
    remote = getattr(fn, "remote", None)
    if remote is None:
        return fn(*args)
    import ray

    return ray.get(remote(*args), timeout=timeout)


def _refused(err: BaseException) -> bool:
    """Whether the host refused the episode (``append_episode`` raised ``ValueError``: a retry
    would be refused again), as opposed to being unreachable or failing to write (retried).
    Ray raises a task's error as an instance of both ``RayTaskError`` and its cause."""
    return isinstance(err, ValueError) or isinstance(getattr(err, "cause", None), ValueError)


class FleetMemoryReplica(SuccessMemory):
    """The success memory of one robot of a fleet: a local copy of a host's partition.

    Retrieval never leaves the robot's process: the replica is a RAM
    :class:`~rts_torchrl.memory.SuccessMemory` that a background thread keeps in sync with
    the host (:meth:`SuccessMemoryHost.changes <rts_torchrl.fleet.SuccessMemoryHost.changes>`,
    a long poll that returns as soon as any robot committed). What it fetched is applied in
    the robot's own thread, between decisions (:meth:`apply_pending`, called by the
    :class:`FleetMemorySync` env transform), oldest first, so every replica of a partition
    holds the same rows in the same FIFO order as the host.

    The robot records its episodes as with any memory (the
    :class:`~rts_torchrl.envs.SuccessMemoryWriter` calls :meth:`record_decision` /
    :meth:`commit`); the calibration runs here, and an accepted episode is sent to the host
    tagged ``(source, sequence)`` instead of being written locally. A sender thread sends
    the episodes in order and retries one until the host acknowledges it (the host writes it
    once, however often it is retried); :meth:`commit` waits up to ``commit_timeout_s`` for
    the acknowledgement and then applies the host's changes (its own episode included). When
    the host does not answer in time the robot goes on with the replica it has (logged,
    counted in ``fleet_stats()["late_commits"]``) and the episode is acknowledged later. Every
    acknowledgement is appended to ``acks`` (JSON lines) when given.

    Args:
        host: the :class:`~rts_torchrl.fleet.SuccessMemoryHost` (a Ray actor handle from
            :func:`~rts_torchrl.fleet.start_host`, or an instance in this process).
        key_dim (int): size ``D`` of a retrieval key (the host's).
        horizon (int): chunk horizon ``H`` (the host's).
        action_dim (int): size ``A`` of one action (the host's).

    Keyword Args:
        partition (str, optional): which of the host's memories to follow and commit to.
            Defaults to ``"fleet"``.
        source (str, optional): this robot's name in the commits. Defaults to ``"robot-0"``.
        acks (str or Path, optional): JSON-lines log of the acknowledged commits.
            Defaults to ``None``.
        commit_timeout_s (float, optional): how long :meth:`commit` waits for the host.
            Defaults to ``5.0``.
        call_timeout_s (float, optional): timeout of one call to the host. Defaults to ``10.0``.
        poll_s (float, optional): the long poll's wait. Defaults to ``1.0``.
        start_timeout_s (float, optional): how long the first contact with the host is
            retried (it may be restarting). Defaults to ``120.0``.
        **kwargs: the :class:`~rts_torchrl.memory.SuccessMemory` settings (``capacity``
            must be the host's, ``num_envs``, ``estimator``, ``eta`` ...; no ``directory``:
            the host persists).

    Examples:
        >>> import tempfile, torch
        >>> from rts_torchrl.fleet import SuccessMemoryHost
        >>> host = SuccessMemoryHost(tempfile.mkdtemp(), key_dim=4, horizon=2, action_dim=1)
        >>> a = FleetMemoryReplica(host, 4, 2, 1, source="robot-0", verify=False)
        >>> b = FleetMemoryReplica(host, 4, 2, 1, source="robot-1", verify=False)
        >>> for t in range(3):
        ...     a.record_decision(torch.randn(4))
        ...     a.record_action(torch.zeros(1))
        >>> a.commit(0, torch.zeros(4)).episode, len(a)  # host's id; applied on the ack
        (0, 3)
        >>> b.catch_up(), len(b)  # what robot-1 sees at its next step
        (3, 3)
        >>> torch.equal(a.keys(), b.keys())
        True
        >>> a.close(); b.close(); host.close()
    """

    def __init__(self, host, key_dim: int, horizon: int, action_dim: int, *,
                 partition: str = "fleet", source: str = "robot-0",
                 acks: str | os.PathLike | None = None, commit_timeout_s: float = 5.0,
                 call_timeout_s: float = 10.0, poll_s: float = 1.0,
                 start_timeout_s: float = 120.0, **kwargs: Any) -> None:
        if kwargs.get("directory") is not None:
            raise ValueError("FleetMemoryReplica: the host persists the fleet's memory; a "
                             "replica lives in RAM (drop directory=).")
        for name, value in (("commit_timeout_s", commit_timeout_s),
                            ("call_timeout_s", call_timeout_s), ("poll_s", poll_s)):
            if not float(value) > 0:
                raise ValueError(f"FleetMemoryReplica: {name} must be > 0, got {value!r}.")
        super().__init__(key_dim, horizon, action_dim, **kwargs)
        self.host, self.partition, self.source = host, str(partition), str(source)
        self.commit_timeout_s, self.call_timeout_s = float(commit_timeout_s), float(call_timeout_s)
        self.poll_s = float(poll_s)
        self.acks = None if acks is None else Path(acks)
        self._applied = -1  # newest host episode id applied here
        self._fetched = -1  # newest host episode id the puller has seen
        self._own: set[int] = set()
        self._pending: queue.SimpleQueue = queue.SimpleQueue()
        self._outbox: collections.deque[_Outgoing] = collections.deque()
        self._wake = threading.Condition()
        self._halt = threading.Event()  # stop polling
        self._give_up = threading.Event()  # stop retrying the unacknowledged commits
        self._fleet = {"acknowledged": 0, "duplicates": 0, "late_commits": 0, "host_errors": 0,
                       "refused": 0, "applied_episodes": 0}
        self.ack_delays_s: list[float] = []  # own commit queued -> acknowledged
        self._counter_lock = threading.Lock()
        self._applied_delays: list[tuple[int, float]] = []  # (episode, delay) of every applied one
        # the host may be restarting (a robot restarted with it): retried up to start_timeout_s
        layout = self._call_until("layout", timeout=start_timeout_s)
        mine = {"key_dim": self.key_dim, "horizon": self.horizon,
                "action_dim": self.action_dim, "capacity": self.capacity}
        if layout != mine:
            raise ValueError(
                f"FleetMemoryReplica: the host's memory has {layout}, this replica {mine}; build "
                "the replica with the host's dimensions and capacity (a different capacity "
                "would evict other rows than the host does).")
        last = self._call_until("producer", self.partition, self.source,
                                timeout=start_timeout_s)
        self._next_sequence = int(last["sequence"]) + 1
        self._recover_ack(last)
        self._apply(self._call_until("changes", self.partition, -1, 0.0,
                                     timeout=start_timeout_s))
        self._threads = [threading.Thread(target=self._pull_loop, daemon=True,
                                          name=f"rts-fleet-pull-{self.source}"),
                         threading.Thread(target=self._send_loop, daemon=True,
                                          name=f"rts-fleet-send-{self.source}")]
        for thread in self._threads:
            thread.start()

    def _call_until(self, method: str, *args, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            try:
                return call_host(self.host, method, *args, timeout=self.call_timeout_s)
            except Exception as err:
                if _refused(err) or time.monotonic() > deadline:
                    raise
                self._host_error(method, err)
                time.sleep(0.5)

    # ------------------------------------------------------------ the host's commits
    def apply_pending(self) -> int:
        """Applies what the background thread fetched; returns the entries added.

        Call it from the thread that runs the policy, between decisions
        (:class:`FleetMemorySync` does, at every env step)."""
        added = 0
        while True:
            try:
                payload = self._pending.get_nowait()
            except queue.Empty:
                return added
            added += self._apply(payload)

    def catch_up(self, timeout: float | None = None) -> int:
        """Fetches and applies the host's changes now (a blocking call, for the moments a
        robot may wait: its start, an episode's end); returns the entries added. Raises what
        the call to the host raised."""
        added = self.apply_pending()
        payload = call_host(self.host, "changes", self.partition, self._applied, 0.0,
                            timeout=self.call_timeout_s if timeout is None else timeout)
        return added + self._apply(payload)

    def _apply(self, payload: dict[str, Any]) -> int:
        # arrays from Ray are read-only views of its object store: copied into tensors
        cols = {name: torch.from_numpy(np.array(value))
                for name, value in (payload.get("columns") or {}).items()}
        if not cols:
            return 0
        episodes = cols["episode"]
        keep = episodes > self._applied
        n = int(keep.sum())
        if n == 0:
            return 0
        names = payload.get("tasks", {})
        host_tasks = cols["task"][keep].numpy()
        local = {int(t): (self.task_id(names[str(int(t))]) if str(int(t)) in names else -1)
                 for t in np.unique(host_tasks)}
        tasks = torch.as_tensor([local[int(t)] for t in host_tasks], dtype=torch.int64)
        entries = TensorDict({name: tasks if name == "task" else cols[name][keep]
                              for name in self._fields}, batch_size=[n])
        self._write(entries)
        self._sync_index()
        now = time.time()
        new = torch.unique(entries["episode"]).tolist()
        self._fleet["applied_episodes"] += len(new)
        for e in new:
            first = entries["time"][entries["episode"] == e][0]
            self._applied_delays.append((int(e), now - float(first)))
        self._applied = max(self._applied, int(entries["episode"].max()))
        return n

    def _pull_loop(self) -> None:
        while not self._halt.is_set():
            try:
                payload = call_host(self.host, "changes", self.partition,
                                    max(self._fetched, self._applied), self.poll_s,
                                    timeout=self.poll_s + self.call_timeout_s)
            except Exception as err:  # the host is down or restarting: retry, keep serving
                self._host_error("changes", err)
                self._halt.wait(0.2)
                continue
            self._fetched = max(self._fetched, int(payload["last"]))
            if payload.get("columns"):
                self._pending.put(payload)

    # ------------------------------------------------------------ own commits
    def _store_episode(self, entries: TensorDictBase, task: str | int) -> tuple[int, int, int]:
        if isinstance(task, int) and task != -1:
            names = {i: name for name, i in self._tasks.items()}
            task = names.get(task, task)
        payload = episode_payload(entries, task)
        with self._wake:
            item = _Outgoing(self._next_sequence, payload, time.monotonic())
            self._next_sequence += 1
            self._outbox.append(item)
            self._wake.notify_all()
        if not item.done.wait(self.commit_timeout_s):
            with self._counter_lock:
                self._fleet["late_commits"] += 1
            log.warning("%s: the memory host did not acknowledge episode %d within %.1f s; it "
                        "is retried in the background, the robot goes on with its replica",
                        self.source, item.sequence, self.commit_timeout_s)
            return -1, 0, 0
        try:
            self.catch_up()
        except Exception as err:  # the ack came; the puller brings the rows later
            self._host_error("changes", err)
        ack = item.ack
        if ack is None:  # the host refused it (logged by the sender)
            return -1, 0, 0
        return int(ack["episode"]), int(ack["written"]), int(ack["evicted"])

    def _send_loop(self) -> None:
        while True:
            with self._wake:
                while not self._outbox and not self._halt.is_set():
                    self._wake.wait()
                if not self._outbox:
                    return
                item = self._outbox[0]
            try:
                ack = call_host(self.host, "commit", self.partition, self.source, item.sequence,
                                item.payload, timeout=self.call_timeout_s)
            except Exception as err:
                if _refused(err) and self._refuse(item, err):
                    continue
                # unreachable, restarting or a failed write: retried with the same sequence
                # (written once); a refusal whose host record could not be read, too
                self._host_error("commit", err)
                if self._give_up.wait(0.2):
                    return
                continue
            try:
                self._acknowledged(item, ack)
            except Exception:  # noqa: BLE001 - e.g. the acks log's disk: never kill the sender
                log.exception("%s: recording the acknowledgement of episode %d failed",
                              self.source, item.sequence)

    def _acknowledged(self, item: _Outgoing, ack: dict[str, Any], recovered: bool = False) -> None:
        self._own.add(int(ack["episode"]))
        item.ack = ack
        with self._counter_lock:
            self._fleet["acknowledged"] += 1
            self._fleet["duplicates"] += int(bool(ack.get("duplicate", False)))
        self.ack_delays_s.append(time.monotonic() - item.queued)
        with self._wake:
            if self._outbox and self._outbox[0] is item:
                self._outbox.popleft()
            self._wake.notify_all()
        item.done.set()
        self._log_ack(item, ack, recovered=recovered)

    def _refuse(self, item: _Outgoing, err: BaseException) -> bool:
        """The host refused an episode (``ValueError``): drop it, log it, and renumber the
        episodes queued after it from the host's record, so that they are not refused as a
        gap. Returns ``False`` (retry later) when that record cannot be read now."""
        try:
            last = call_host(self.host, "producer", self.partition, self.source,
                             timeout=self.call_timeout_s)
        except Exception:  # noqa: BLE001 - retried as an unreachable host
            return False
        cols = item.payload["columns"]
        if int(last["sequence"]) == item.sequence and last.get("digest") == _episode_digest(
                cols["key"], cols["actions"]):
            # the host holds it after all (it raised after the write): that is the ack
            self._acknowledged(item, {**last, "duplicate": True, "time": time.time()},
                               recovered=True)
            return True
        with self._counter_lock:
            self._fleet["refused"] += 1
        log.error("%s: the memory host refused episode %d (%s: %s); it is dropped", self.source,
                  item.sequence, type(err).__name__, str(err).splitlines()[0][:300])
        with self._wake:
            if self._outbox and self._outbox[0] is item:
                self._outbox.popleft()
            for i, queued in enumerate(self._outbox):
                queued.sequence = int(last["sequence"]) + 1 + i
            self._next_sequence = int(last["sequence"]) + 1 + len(self._outbox)
            self._wake.notify_all()
        item.done.set()
        return True

    def _log_ack(self, item: _Outgoing, ack: dict[str, Any], recovered: bool = False) -> None:
        if self.acks is None:
            return
        line = json.dumps({"source": self.source, "partition": self.partition,
                           "sequence": item.sequence, "episode": int(ack["episode"]),
                           "written": int(ack["written"]), "duplicate": bool(ack["duplicate"]),
                           "recovered": recovered, "time": float(ack.get("time", 0.0))})
        with open(self.acks, "a") as fh:
            if fh.tell() and not self._ends_with_newline():
                fh.write("\n")  # after a line a kill cut short
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def _ends_with_newline(self) -> bool:
        with open(self.acks, "rb") as fh:
            fh.seek(-1, os.SEEK_END)
            return fh.read(1) == b"\n"

    def _recover_ack(self, last: dict[str, Any]) -> None:
        """A robot killed after the host wrote its episode but before the acknowledgement
        reached it: the host's record of that commit is logged now (``"recovered": true``), so
        that the acks log holds every episode the host has of this robot."""
        if self.acks is None or last["sequence"] < 0:
            return
        logged = max((int(rec["sequence"]) for rec in read_acks_file(self.acks)
                      if rec.get("source") == self.source
                      and rec.get("partition") == self.partition), default=-1)
        if last["sequence"] > logged:
            item = _Outgoing(int(last["sequence"]), {}, time.monotonic())
            self._log_ack(item, {**last, "duplicate": False, "time": time.time()},
                          recovered=True)

    def _host_error(self, what: str, err: BaseException) -> None:
        with self._counter_lock:
            self._fleet["host_errors"] += 1
            count = self._fleet["host_errors"]
        if count in (1, 10, 100) or count % 1000 == 0:
            log.warning("%s: call %s to the memory host failed (%s: %s); retrying (%d errors "
                        "so far)", self.source, what, type(err).__name__, err,
                        count)

    # ------------------------------------------------------------ state
    @property
    def visible_delays_s(self) -> list[float]:
        """Seconds from the host's write to this replica applying it, for every episode of
        the other robots applied so far (this robot's own are applied at their ack)."""
        return [d for e, d in self._applied_delays if e not in self._own]

    @property
    def unacknowledged(self) -> int:
        """Committed episodes the host has not acknowledged yet."""
        with self._wake:
            return len(self._outbox)

    def fleet_stats(self) -> dict[str, Any]:
        """The replica's side of the fleet: its commits, what it applied, the delays."""

        return {"source": self.source, "partition": self.partition,
                "next_sequence": self._next_sequence, "applied_episode": self._applied,
                "unacknowledged": self.unacknowledged, **self._fleet,
                "visible_delay_s": delay_quantiles(self.visible_delays_s),
                "visible_delays": list(self.visible_delays_s),
                "ack_delay_s": delay_quantiles(self.ack_delays_s)}

    def flush(self, timeout: float = 30.0) -> bool:
        """Waits up to ``timeout`` for every commit to be acknowledged; ``True`` if all were."""
        deadline = time.monotonic() + timeout
        with self._wake:
            while self._outbox:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._wake.wait(left)
        return True

    def close(self, timeout: float = 30.0) -> None:
        """Waits (up to ``timeout``) for the outstanding commits, then stops syncing."""
        if getattr(self, "_threads", None):
            done = self.flush(timeout)
            if not done:
                log.warning("%s: %d committed episodes were not acknowledged by the memory "
                            "host within %.0f s and are dropped", self.source,
                            self.unacknowledged, timeout)
            self._give_up.set()
            self._halt.set()
            with self._wake:
                self._outbox.clear()
                self._wake.notify_all()
            for thread in self._threads:
                thread.join(timeout=self.poll_s + self.call_timeout_s)
            self._threads = []
        super().close()


class FleetMemorySync(Transform):
    """Applies the fleet's new commits to a robot's :class:`FleetMemoryReplica` at every
    env step and reset, in the thread that runs the policy: the next decision retrieves
    from them. The transform changes no entry of the tensordicts.

    Args:
        replica (FleetMemoryReplica): the robot's replica.

    Examples:
        >>> import tempfile
        >>> from torchrl.envs import TransformedEnv
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> from rts_torchrl.fleet import SuccessMemoryHost
        >>> host = SuccessMemoryHost(tempfile.mkdtemp(), key_dim=4, horizon=2, action_dim=14)
        >>> replica = FleetMemoryReplica(host, 4, 2, 14)
        >>> env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=2),
        ...                      FleetMemorySync(replica))
        >>> _ = env.rollout(2)
        >>> replica.close(); host.close()
    """

    def __init__(self, replica: FleetMemoryReplica) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if not isinstance(replica, FleetMemoryReplica):
            raise TypeError(f"FleetMemorySync: expected a FleetMemoryReplica, got "
                            f"{type(replica).__name__}.")
        self.replica = replica

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.replica.apply_pending()
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.replica.apply_pending()
        return tensordict_reset
