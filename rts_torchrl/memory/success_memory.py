"""The online success memory: progress-verified observation-action segments (Sec. 3.1)."""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, RoundRobinWriter
from torchrl.envs.transforms import ActionChunkTransform

from rts_torchrl._io import atomic_write_json
from rts_torchrl.memory.progress import (
    EnvStageProgress,
    ProgressCalibration,
    ProgressEstimator,
    calibrate_episode,
)

__all__ = ["SuccessMemory", "EpisodeBuffer", "CommitResult"]

_META = "memory.json"
# 2: the FIFO position is the memory's own ``rows`` counter plus the writer's state_dict, both
# in memory.json (1 kept a copy of the writer's private cursor); 1 is migrated on open.
_FORMAT_VERSION = 2
_REQUIRED_META = ("format_version", "key_dim", "horizon", "action_dim", "capacity",
                  "generation", "max_size", "length", "counters", "tasks")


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

    Storage is a :class:`~torchrl.data.LazyTensorStorage` in RAM, or a
    :class:`~torchrl.data.LazyMemmapStorage` under ``directory``; eviction at ``capacity``
    is FIFO through TorchRL's :class:`~torchrl.data.RoundRobinWriter`. ``capacity=None`` is
    unlimited: the storage doubles when full. Reopening a directory restores every entry
    committed there (the dimensions must match); :meth:`open` reopens one from its directory
    alone.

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
        self._counters = {"next_episode": 0, "committed": 0, "discarded": 0, "rejected": 0,
                          "written": 0, "evicted": 0}
        self._generation = 0
        # rows written into the current buffer since it was made: len = min(rows, max_size),
        # FIFO cursor = rows % max_size (TorchRL keeps its own cursor private)
        self._rows = 0
        self._initial_size = max(1, int(initial_size))
        self._chunker = ActionChunkTransform(self.horizon, action_key="actions",
                                             chunk_key="windows", pad_key="pad", done_key=None)
        meta = None if self.directory is None else self._read_meta(self.directory)
        if meta is not None:
            self._restore(meta)
        else:
            self._rb = self._make_buffer(self._start_size(), generation=0)

    @classmethod
    def open(cls, directory: str | os.PathLike, **overrides: Any) -> SuccessMemory:
        """Reopens the memory persisted in ``directory`` from what its ``memory.json`` records.

        ``key_dim``, ``horizon``, ``action_dim`` and ``capacity`` are read from the
        directory; the other arguments of :class:`SuccessMemory` (``num_envs``,
        ``estimator``, ``interval``, ``eta``, ...) can be passed as overrides.

        Args:
            directory (str or Path): a directory a :class:`SuccessMemory` was persisted in.

        Keyword Args:
            **overrides: keyword arguments of :class:`SuccessMemory`; a dimension or capacity
                that differs from the stored one raises ``ValueError``.

        Raises:
            FileNotFoundError: if ``directory`` does not exist or holds no ``memory.json``.
            ValueError: if its ``memory.json`` is not a success memory's metadata.

        Examples:
            >>> import tempfile, torch
            >>> d = tempfile.mkdtemp()
            >>> memory = SuccessMemory(4, 2, 1, capacity=10, directory=d)
            >>> memory.extend(torch.ones(3, 4), torch.zeros(3, 2, 1))
            >>> again = SuccessMemory.open(d)
            >>> len(again), again.key_dim, again.capacity
            (3, 4, 10)
        """
        if "directory" in overrides:
            raise TypeError("SuccessMemory.open: the directory is its first argument, not an override.")
        path = Path(directory)
        if not path.is_dir():
            raise FileNotFoundError(f"SuccessMemory.open: {path} is not a directory.")
        meta = cls._read_meta(path)
        if meta is None:
            raise FileNotFoundError(
                f"SuccessMemory.open: {path} holds no success memory (no {_META}); pass the "
                "directory a deployment persisted its memory in."
            )
        kwargs = {name: meta[name] for name in ("key_dim", "horizon", "action_dim", "capacity")}
        kwargs.update(overrides)
        return cls(kwargs.pop("key_dim"), kwargs.pop("horizon"), kwargs.pop("action_dim"),
                   directory=path, **kwargs)

    # ------------------------------------------------------------------ storage
    def _start_size(self) -> int:
        if self.capacity is None:
            return self._initial_size
        return max(1, self.capacity)

    def _storage_dir(self, generation: int) -> Path:
        assert self.directory is not None
        return self.directory / f"storage_{generation}"

    def _make_buffer(self, size: int, generation: int) -> ReplayBuffer:
        if self.directory is None:
            storage = LazyTensorStorage(size)
        else:
            path = self._storage_dir(generation)
            path.mkdir(parents=True, exist_ok=True)
            storage = LazyMemmapStorage(size, scratch_dir=path, existsok=True, auto_cleanup=False)
        return ReplayBuffer(storage=storage, writer=RoundRobinWriter(), batch_size=1)

    @property
    def max_size(self) -> int:
        """Current number of rows the storage holds (grows when ``capacity`` is ``None``)."""
        return self._rb.storage.max_size

    def __len__(self) -> int:
        return min(self._rows, self.max_size)

    def _cursor(self) -> int:
        """Storage row of the oldest entry once the ring is full (where the next write goes)."""
        return self._rows % self.max_size

    def _replace_buffer(self, size: int, entries: TensorDict | None) -> None:
        """Moves to a new storage generation of ``size`` rows holding ``entries`` (oldest first)."""
        old_generation = self._generation
        self._generation += 1
        self._rb = self._make_buffer(size, generation=self._generation)
        self._rows = 0
        if entries is not None and entries.shape[0]:
            self._rb.extend(entries)
            self._rows = entries.shape[0]
        self._flush()
        if self.directory is not None:
            shutil.rmtree(self._storage_dir(old_generation), ignore_errors=True)

    def _grow(self, needed: int) -> None:
        size = self.max_size
        while size < needed:
            size *= 2
        self._replace_buffer(size, self.chronological().clone() if len(self) else None)

    def _write(self, entries: TensorDict) -> tuple[int, int]:
        """Writes ``entries`` through the FIFO writer; returns and counts ``(written, evicted)``.

        ``entries_written - entries_evicted == len(self)`` always holds.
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
        return torch.nn.functional.normalize(key.detach().float().cpu(), dim=-1)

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
            written, evicted = self._write(entries)
            self._counters["committed"] += 1
        else:
            self._counters["rejected"] += 1
        self._counters["next_episode"] += 1
        buf.clear()
        self._flush()
        return CommitResult(episode=episode, accepted=accepted, written=written,
                            evicted=evicted, calibration=cal)

    @staticmethod
    def _episode_signal(buf: EpisodeBuffer, env_index: int, progress_signal: Any,
                        final_signal: Any) -> Any:
        """The episode's signal, ``num_decisions + 1`` values: given whole, or as recorded."""
        if progress_signal is not None:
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
        key = torch.as_tensor(key)
        actions = torch.as_tensor(actions)
        if key.ndim != 2:
            raise ValueError(f"SuccessMemory.extend: key must be [N, D], got {tuple(key.shape)}.")
        key = self._check_key(key)
        if actions.ndim != 3 or actions.shape[0] != key.shape[0] or actions.shape[2] != self.action_dim:
            raise ValueError(
                f"SuccessMemory.extend: actions must be [N={key.shape[0]}, H={self.horizon}, "
                f"A={self.action_dim}], got {tuple(actions.shape)}."
            )
        if actions.shape[1] != self.horizon:
            raise ValueError(
                f"SuccessMemory.extend: actions have horizon {actions.shape[1]}, the memory "
                f"stores chunks of horizon {self.horizon}."
            )
        self._check_finite("actions", actions)
        n = key.shape[0]
        if pad_mask is None:
            pad_mask = torch.zeros(n, self.horizon, dtype=torch.bool)
        elif tuple(pad_mask.shape) != (n, self.horizon):
            raise ValueError(
                f"SuccessMemory.extend: pad_mask must be [{n}, {self.horizon}], got "
                f"{tuple(pad_mask.shape)}."
            )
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
        self._write(entries)
        self._flush()

    def _data(self) -> TensorDict | None:
        if len(self) == 0:
            return None
        return self._rb.storage.get(slice(0, len(self)))

    def keys(self) -> Tensor:
        """``[N, D]`` unit-norm keys of the stored entries (a view of the storage)."""
        data = self._data()
        if data is None:
            return torch.empty(0, self.key_dim)
        return data.get("key").as_tensor() if hasattr(data.get("key"), "as_tensor") else data.get("key")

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
        }

    def _flush(self) -> None:
        """Persists storage metadata then (atomically) the memory's own metadata."""
        if self.directory is None:
            return
        if len(self):
            self._rb.storage.dumps(self._storage_dir(self._generation))
        atomic_write_json(self.directory / _META, self._meta())

    @staticmethod
    def _read_meta(directory: Path) -> dict[str, Any] | None:
        path = directory / _META
        if not path.exists():
            return None
        try:
            meta = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(
                f"SuccessMemory: {path} is not valid JSON ({err}); the directory holds no "
                "readable success memory."
            ) from None
        missing = [] if not isinstance(meta, dict) else [k for k in _REQUIRED_META if k not in meta]
        if not isinstance(meta, dict) or missing:
            raise ValueError(
                f"SuccessMemory: {path} is not a success memory's metadata (missing "
                f"{missing or list(_REQUIRED_META)})."
            )
        if meta["format_version"] not in (1, _FORMAT_VERSION):
            raise ValueError(
                f"SuccessMemory: {path} has format_version {meta['format_version']!r}; this "
                f"version of rts_torchrl reads 1 and {_FORMAT_VERSION}."
            )
        return meta

    def _restore(self, meta: dict[str, Any]) -> None:
        for name in ("key_dim", "horizon", "action_dim"):
            if meta[name] != getattr(self, name):
                raise ValueError(
                    f"SuccessMemory: the memory in {self.directory} has {name}={meta[name]}, "
                    f"but {name}={getattr(self, name)} was requested. Open it with matching "
                    "dimensions or choose another directory."
                )
        if meta["capacity"] != self.capacity:
            raise ValueError(
                f"SuccessMemory: the memory in {self.directory} was created with capacity="
                f"{meta['capacity']}, got capacity={self.capacity}."
            )
        self._generation = meta["generation"]
        self._counters.update(meta["counters"])
        self._tasks = dict(meta["tasks"])
        self._rb = self._make_buffer(meta["max_size"], generation=self._generation)
        length = meta["length"]
        if length:
            self._rb.storage.loads(self._storage_dir(self._generation))
            # the storage's own length may run ahead of memory.json after a kill between the
            # two writes; memory.json is what was committed, and it cannot exceed the storage
            if len(self._rb.storage) < length:
                raise ValueError(
                    f"SuccessMemory: {self._storage_dir(self._generation)} holds "
                    f"{len(self._rb.storage)} rows but {self.directory / _META} records {length}; "
                    "the storage is damaged."
                )
        if meta["format_version"] == 1:
            self._migrate_v1(meta)
            return
        if "rows" not in meta or "writer" not in meta or min(meta["rows"], meta["max_size"]) != length:
            raise ValueError(
                f"SuccessMemory: {self.directory / _META} is inconsistent (rows="
                f"{meta.get('rows')!r}, max_size={meta['max_size']}, length={length}); the "
                "metadata is damaged."
            )
        self._rb.writer.load_state_dict(meta["writer"])
        self._rows = meta["rows"]

    def _migrate_v1(self, meta: dict[str, Any]) -> None:
        """Format 1 kept TorchRL's private cursor: rewrite the entries oldest first (rows 0..)."""
        length = meta["length"]
        entries = None
        if length:
            data = self._rb.storage.get(slice(0, length))
            start = meta["cursor"] if length == meta["max_size"] else 0
            entries = data[(torch.arange(length) + start) % length].clone()
        self._replace_buffer(meta["max_size"], entries)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the memory: entries in FIFO order and counters."""
        return {"meta": self._meta(), "entries": self.chronological().clone()}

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
        self._counters.update(meta["counters"])
        if self.capacity is not None and entries.shape[0] > self.capacity:
            # a smaller memory keeps the newest entries, FIFO
            self._counters["evicted"] += entries.shape[0] - self.capacity
            entries = entries[entries.shape[0] - self.capacity :]
        self._tasks = dict(meta["tasks"])
        for buf in self.buffers:
            buf.clear()
        self._replace_buffer(max(self._start_size(), entries.shape[0]), entries)

    def __repr__(self) -> str:
        where = "RAM" if self.directory is None else str(self.directory)
        return (
            f"{type(self).__name__}(size={len(self)}, capacity={self.capacity}, key_dim="
            f"{self.key_dim}, horizon={self.horizon}, action_dim={self.action_dim}, storage={where})"
        )
