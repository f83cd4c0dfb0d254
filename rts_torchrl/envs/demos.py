"""Recording scripted demonstrations into a TorchRL memmap storage, and reading them back.

Layout of a dataset directory::

    DIR/manifest.json      task, shift, seeds, resolution, cameras, counts, episode index
    DIR/storage/           LazyMemmapStorage of steps (one row per control step)

A row holds ``observation`` (``image/<camera>`` uint8 ``[3, H, W]``, ``state``), ``action``,
``stage`` and ``success`` after the step, ``done``, and the ``episode`` / ``step`` indices.
Episodes are written whole: the steps go into the storage first and the manifest (rewritten
atomically) is what makes them part of the dataset, so an interrupted run never leaves a
half-written episode; rows past the manifest's count are ignored on reading.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, RoundRobinWriter

from rts_torchrl._io import atomic_write_json
from rts_torchrl.envs.scripted import Demonstrator, as_policy

__all__ = [
    "Demonstrator",
    "record_demos",
    "DemoDataset",
    "as_policy",
    "make_demonstrator",
    "DemosConfig",
    "run_demos",
]

_MANIFEST = "manifest.json"


def make_demonstrator(task: str, action_mode: str, **env_kwargs) -> Demonstrator:
    """The scripted :class:`~rts_torchrl.envs.scripted.Demonstrator` the registry names for
    ``task`` (:meth:`~rts_torchrl.envs.tasks.TaskSpec.make_demonstrator`): the EE waypoint
    script (``"ee"``) or the replay of its recorded joint trajectory (``"joint"``, which
    needs ``reset(td, seed=seed)``). ``env_kwargs`` (e.g. a layout ``shift``) reach the EE
    env used to record joint trajectories.

    Examples:
        >>> type(make_demonstrator("insertion", "ee")).__name__
        'ScriptedInsertion'
        >>> make_demonstrator("insertion", "velocity")
        Traceback (most recent call last):
        ...
        ValueError: make_demonstrator: task 'insertion': action_mode must be one of ['joint', 'ee'], got 'velocity'.
    """
    from rts_torchrl.envs.tasks import get_task

    try:
        return get_task(task).make_demonstrator(action_mode, **env_kwargs)
    except ValueError as err:
        raise ValueError(f"make_demonstrator: {err}") from None



def _episode_rows(rollout: TensorDictBase, episode: int, cameras) -> TensorDict:
    steps = rollout.shape[0]
    obs = rollout.get("observation")
    rows = TensorDict(
        {
            "observation": {
                "image": TensorDict({c: obs.get(("image", c)) for c in cameras}, batch_size=[steps]),
                "state": obs.get("state"),
            },
            "action": rollout.get("action").float(),
            "stage": rollout.get(("next", "stage"), torch.zeros(steps, 1, dtype=torch.int64)),
            "success": rollout.get(("next", "success")),
            "done": rollout.get(("next", "done")),
            "episode": torch.full((steps,), episode, dtype=torch.int64),
            "step": torch.arange(steps, dtype=torch.int64),
        },
        batch_size=[steps],
    )
    return rows


def record_demos(
    make_env: Callable[[], Any],
    demonstrator: Demonstrator,
    episodes: int,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    keep_failures: bool = False,
    overwrite: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    metadata: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Runs ``demonstrator`` in fresh seeded episodes and stores ``episodes`` of them.

    Attempt ``i`` seeds the env with ``env.set_seed(seed + i)``, resets it and calls
    ``demonstrator.reset(td, seed=seed + i)`` (the :class:`Demonstrator` protocol); with
    ``keep_failures=False``
    (default) only successful episodes are stored, and attempts continue until ``episodes``
    are stored or ``max_attempts`` (default ``2 * episodes``) is reached.

    Args:
        make_env: builds the environment (an :class:`AlohaBimanualEnv` or similar).
        demonstrator (Demonstrator): the scripted policy.
        episodes (int): number of episodes to store.
        out (path): dataset directory; must not exist (or be empty) unless ``overwrite``.

    Returns:
        the manifest written to ``out/manifest.json``.

    Raises:
        FileExistsError: when ``out`` holds a dataset and ``overwrite`` is ``False``.
    """
    from tqdm import tqdm

    out = Path(out)
    if episodes < 1:
        raise ValueError(f"record_demos: episodes must be >= 1, got {episodes}.")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"record_demos: {out} is not empty; pass overwrite=true to replace it."
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env()
    demonstrator = as_policy(demonstrator)
    max_attempts = max_attempts or 2 * episodes
    cameras = list(getattr(env, "cameras", ()))
    max_rows = episodes * int(getattr(env, "max_steps", 1000))
    storage = LazyMemmapStorage(max_rows, scratch_dir=out / "storage", existsok=True, auto_cleanup=False)
    buffer = ReplayBuffer(storage=storage, writer=RoundRobinWriter(), batch_size=1)
    manifest: dict[str, Any] = {
        "format_version": 1,
        "task": getattr(env, "task_name", None),
        "action_mode": getattr(env, "action_mode", None),
        "instruction": getattr(env, "instruction", None),
        "cameras": cameras,
        "image_size": list(getattr(env, "image_size", ())),
        "shift": [vars(s) for s in getattr(env, "shifts", ())],
        "seed": seed,
        "keep_failures": keep_failures,
        "episodes": [],
        "num_episodes": 0,
        "num_steps": 0,
        "attempts": 0,
        "successes": 0,
        **(metadata or {}),
    }
    atomic_write_json(out / _MANIFEST, manifest)
    bar = tqdm(total=episodes, disable=not progress, desc=f"demos {manifest['task']}")
    attempt = 0
    while manifest["num_episodes"] < episodes and attempt < max_attempts:
        env.set_seed(seed + attempt)
        td = env.reset()
        demonstrator.reset(td, seed=seed + attempt)
        rollout = env.rollout(int(getattr(env, "max_steps", 1000)), policy=demonstrator,
                              tensordict=td, auto_reset=False, break_when_any_done=True)
        success = bool(rollout.get(("next", "success")).any())
        manifest["attempts"] = attempt + 1
        manifest["successes"] += int(success)
        if success or keep_failures:
            rows = _episode_rows(rollout, manifest["num_episodes"], cameras)
            start = manifest["num_steps"]
            buffer.extend(rows)
            storage.dumps(out / "storage")
            manifest["episodes"].append(
                {"seed": seed + attempt, "start": start, "length": rows.shape[0], "success": success}
            )
            manifest["num_episodes"] += 1
            manifest["num_steps"] = start + rows.shape[0]
            bar.update()
        atomic_write_json(out / _MANIFEST, manifest)
        bar.set_postfix(success_rate=f"{manifest['successes'] / manifest['attempts']:.2f}")
        attempt += 1
    bar.close()
    return manifest


class DemoDataset:
    """Reads a dataset written by :func:`record_demos` (only what the manifest commits).

    Args:
        path: the dataset directory.

    Examples:
        >>> # dataset = DemoDataset("demos/transfer_cube"); dataset.episode(0)["action"].shape
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        manifest = self.path / _MANIFEST
        if not manifest.exists():
            raise FileNotFoundError(f"DemoDataset: {self.path} holds no manifest.json; record it with `rts demos`.")
        self.manifest = json.loads(manifest.read_text())
        n = self.manifest["num_steps"]
        self._data = None
        if n:
            data = TensorDict.load_memmap(self.path / "storage")
            if data.shape[0] < n:
                raise ValueError(
                    f"DemoDataset: the manifest lists {n} steps but the storage holds {data.shape[0]}."
                )
            self._data = data[:n]

    def __len__(self) -> int:
        return self.manifest["num_steps"]

    @property
    def num_episodes(self) -> int:
        return self.manifest["num_episodes"]

    @property
    def steps(self) -> TensorDict:
        """All committed steps ``[N]``."""
        if self._data is None:
            return TensorDict({}, batch_size=[0])
        return self._data

    def episode(self, index: int) -> TensorDict:
        """The steps of episode ``index``."""
        info = self.manifest["episodes"][index]
        return self.steps[info["start"] : info["start"] + info["length"]]


def _as_list(value, name: str, cast=str) -> list:
    """A list from a list or a ``"a,b"`` string (``"96x128"`` for integers)."""
    if isinstance(value, str):
        value = [v for v in value.replace("x", ",").split(",") if v.strip()] if cast is int else \
            [v.strip() for v in value.split(",") if v.strip()]
    try:
        return [cast(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"DemosConfig.{name}: expected a list of {cast.__name__}, got {value!r}.") from None


@dataclass
class DemosConfig:
    """``rts demos``: record scripted demonstrations of a task (see :func:`run_demos`).

    ``__post_init__`` validates every field and raises a ``ValueError`` naming it.
    ``cameras`` also takes ``"top,left_wrist"`` and ``image_size`` ``"96x128"``; ``shift`` is
    anything :func:`~rts_torchrl.envs.shifts.resolve_shift` takes (``"none"``, ``"default"``,
    ``{layout: 0.3}``, ``"layout=0.3"``), seeded with ``shift_seed``.

    Examples:
        >>> DemosConfig(task="insertion", cameras="top,left_wrist", image_size="64x96").image_size
        [64, 96]
        >>> DemosConfig(episodes=0)
        Traceback (most recent call last):
        ...
        ValueError: DemosConfig.episodes must be >= 1, got 0.
    """

    task: str = "transfer_cube"
    episodes: int = 50
    out: str = "demos/transfer_cube"
    action_mode: str = "ee"
    cameras: list[str] = field(default_factory=lambda: ["top", "left_wrist", "right_wrist"])
    image_size: list[int] = field(default_factory=lambda: [96, 128])
    max_steps: int = 400
    shift: Any = "none"
    shift_seed: int = 0
    seed: int = 0
    keep_failures: bool = False
    overwrite: bool = False

    def __post_init__(self) -> None:
        from rts_torchrl.envs.aloha import CAMERAS
        from rts_torchrl.envs.shifts import resolve_shift
        from rts_torchrl.envs.tasks import get_task

        try:
            spec = get_task(self.task)
        except ValueError as err:
            raise ValueError(f"DemosConfig.task: {err}") from None
        if self.action_mode not in spec.action_modes:
            raise ValueError(
                f"DemosConfig.action_mode must be one of {list(spec.action_modes)}, got {self.action_mode!r}."
            )
        for name in ("episodes", "max_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DemosConfig.{name} must be >= 1, got {getattr(self, name)!r}.")
        if not str(self.out):
            raise ValueError("DemosConfig.out must name the dataset directory, got ''.")
        self.cameras = _as_list(self.cameras, "cameras")
        bad = [c for c in self.cameras if c not in CAMERAS]
        if not self.cameras or bad:
            raise ValueError(
                f"DemosConfig.cameras must name one or more of {list(CAMERAS)}, got {self.cameras!r}."
            )
        self.image_size = _as_list(self.image_size, "image_size", int)
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"DemosConfig.image_size must be [H, W] >= 8, got {self.image_size!r}.")
        try:
            resolve_shift(self.task, self.shift)
        except (TypeError, ValueError) as err:
            raise ValueError(f"DemosConfig.shift: {err}") from None
        self.episodes, self.max_steps = int(self.episodes), int(self.max_steps)
        self.seed, self.shift_seed = int(self.seed), int(self.shift_seed)


def run_demos(cfg: DemosConfig, *, progress: bool = True) -> dict[str, Any]:
    """``rts demos``: records ``cfg.episodes`` demonstrations of the task's scripted
    demonstrator (:func:`make_demonstrator`) with :func:`record_demos`.

    Returns:
        the dataset's manifest.

    Raises:
        FileExistsError: ``cfg.out`` holds a dataset and ``cfg.overwrite`` is false.
    """
    from rts_torchrl.envs.aloha import AlohaBimanualEnv
    from rts_torchrl.envs.shifts import make_shifts

    if not isinstance(cfg, DemosConfig):
        raise TypeError(f"run_demos: expected a DemosConfig, got {type(cfg).__name__}.")
    shift = make_shifts(cfg.task, cfg.shift, seed=cfg.shift_seed)

    def make_env():
        return AlohaBimanualEnv(cfg.task, action_mode=cfg.action_mode, cameras=tuple(cfg.cameras),
                                image_size=tuple(cfg.image_size), max_steps=cfg.max_steps,
                                shift=shift)

    demonstrator = make_demonstrator(cfg.task, cfg.action_mode, shift=shift, max_steps=cfg.max_steps)
    return record_demos(make_env, demonstrator, cfg.episodes, cfg.out, seed=cfg.seed,
                        keep_failures=cfg.keep_failures, overwrite=cfg.overwrite, progress=progress)
