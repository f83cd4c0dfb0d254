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
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, RoundRobinWriter

__all__ = ["Demonstrator", "record_demos", "DemoDataset", "as_policy", "make_demonstrator"]

_MANIFEST = "manifest.json"


class Demonstrator(Protocol):
    """A scripted policy: ``reset(td)`` at each episode start, then ``td = demo(td)`` writes ``"action"``."""

    def reset(self, tensordict: TensorDictBase) -> None: ...

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase: ...


class _ActionPolicy:
    """Adapts a demonstrator returning an action tensor to a TorchRL policy (td -> td)."""

    def __init__(self, demonstrator) -> None:
        self.demonstrator = demonstrator

    def begin(self, seed: int) -> None:
        if hasattr(self.demonstrator, "begin"):
            self.demonstrator.begin(seed)

    def reset(self, tensordict: TensorDictBase) -> None:
        self.demonstrator.reset(tensordict)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.demonstrator(tensordict)
        if isinstance(out, TensorDictBase):
            return out
        tensordict.set("action", out)
        return tensordict


class _JointReplayOfEE:
    """Joint-space demonstrator: runs the EE script for the episode's seed, replays its joints."""

    def __init__(self, task: str, env_kwargs: dict | None = None) -> None:
        self.task = task
        self.env_kwargs = env_kwargs or {}
        self._seed = 0

    def begin(self, seed: int) -> None:
        self._seed = int(seed)

    def reset(self, tensordict: TensorDictBase) -> None:
        from rts_torchrl.envs.scripted import JointReplay, record_joint_trajectory

        trajectory = record_joint_trajectory(self.task, self._seed, **self.env_kwargs)
        self.replay = JointReplay(trajectory)
        self.replay.reset(tensordict)

    def __call__(self, tensordict: TensorDictBase):
        return self.replay(tensordict)


def make_demonstrator(task: str, action_mode: str, **env_kwargs):
    """The scripted demonstrator of ``task``: the EE waypoint script (``"ee"``) or the replay
    of its recorded joint trajectory (``"joint"``). ``env_kwargs`` (e.g. a layout ``shift``)
    reach the EE env used to record joint trajectories."""
    from rts_torchrl.envs.scripted import SCRIPTED_POLICIES

    if task not in SCRIPTED_POLICIES:
        raise ValueError(f"make_demonstrator: no demonstrator for {task!r}; valid: {sorted(SCRIPTED_POLICIES)}.")
    if action_mode == "ee":
        return SCRIPTED_POLICIES[task]()
    if action_mode == "joint":
        return _JointReplayOfEE(task, env_kwargs)
    raise ValueError(f"make_demonstrator: action_mode must be 'ee' or 'joint', got {action_mode!r}.")


def as_policy(demonstrator) -> _ActionPolicy:
    """Wraps a demonstrator so that ``env.rollout(policy=...)`` can run it."""
    return demonstrator if isinstance(demonstrator, _ActionPolicy) else _ActionPolicy(demonstrator)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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

    Episode ``i`` of the attempt sequence uses seed ``seed + i``; with ``keep_failures=False``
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
                f"record_demos: {out} is not empty; pass --overwrite to replace it."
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
    _write_json(out / _MANIFEST, manifest)
    bar = tqdm(total=episodes, disable=not progress, desc=f"demos {manifest['task']}")
    attempt = 0
    while manifest["num_episodes"] < episodes and attempt < max_attempts:
        env.set_seed(seed + attempt)
        demonstrator.begin(seed + attempt)
        td = env.reset()
        demonstrator.reset(td)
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
        _write_json(out / _MANIFEST, manifest)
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
