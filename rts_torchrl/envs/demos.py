"""Recording scripted demonstrations into a TorchRL memmap storage, and reading them back.

Layout of a dataset directory::

    DIR/manifest.json      task, shift, seeds, resolution, cameras, counts, episode index
    DIR/storage/           LazyMemmapStorage of steps (one row per control step)

A row holds ``observation`` (``image/<camera>`` uint8 ``[3, H, W]``, ``state``, and
``env_state`` — the object poses — when the env emits them), ``action``,
``stage`` and ``success`` after the step, ``done``, and the ``episode`` / ``step`` indices.
Episodes are written whole: the steps go into the storage first and the manifest (rewritten
atomically) is what makes them part of the dataset, so an interrupted run never leaves a
half-written episode; rows past the manifest's count are ignored on reading.

Reading never unpickles: :func:`load_memmap_tensors` maps the ``*.memmap`` files from the
JSON ``meta.json`` files itself (``TensorDict.load_memmap`` would load a planted
``other.pickle`` or a non-tensor entry with pickle), and refuses a storage directory that
holds anything else.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, RoundRobinWriter

from rts_torchrl._io import atomic_write_json
from rts_torchrl.envs.scripted import Demonstrator, as_policy

__all__ = [
    "Demonstrator",
    "record_demos",
    "DemoDataset",
    "load_memmap_tensors",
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
    observation = {
        "image": TensorDict({c: obs.get(("image", c)) for c in cameras}, batch_size=[steps]),
        "state": obs.get("state"),
    }
    if "env_state" in obs.keys():  # object poses: what a state-conditioned policy reads
        observation["env_state"] = obs.get("env_state")
    rows = TensorDict(
        {
            "observation": observation,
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


#: dtypes a demo storage may hold (what ``record_demos`` writes, and the other plain ones)
_DTYPES = {str(d): d for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64,
                               torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64,
                               torch.bool)}
_KEY = re.compile(r"[A-Za-z0-9_]+")
#: the non-entry fields of a plain TensorDict's meta.json
_META_FIELDS = {"shape", "device", "_type", "_class", "_format_version"}
_PLAIN = ("tensordict:TensorDict", "<class 'tensordict._td.TensorDict'>")


def load_memmap_tensors(directory: str | os.PathLike, *, owner: str = "load_memmap_tensors",
                        extra_files: tuple[str, ...] = ()) -> TensorDict:
    """Maps a TensorDict memmap directory (``TensorDict.memmap``, ``LazyMemmapStorage.dumps``)
    read-only, without unpickling anything.

    Only what a plain TensorDict of tensors writes is read: ``meta.json`` (JSON), one
    ``<key>.memmap`` file per tensor (dtype and shape from ``meta.json``, mapped with
    :meth:`~tensordict.MemoryMappedTensor.from_filename` in copy-on-write mode) and one
    sub-directory per nested TensorDict. A directory that holds anything else (an
    ``other.pickle``, a non-tensor or tensorclass entry, an unknown file, a file of the wrong
    size, a key that is not a plain name) is refused, naming the file.

    Args:
        directory: the memmap directory.

    Keyword Args:
        owner (str): who is reading (named in the errors).
        extra_files (tuple of str): other file names allowed (never read) at the top level,
            e.g. ``("storage_metadata.json",)`` beside a ``LazyMemmapStorage``'s tensors.

    Raises:
        ValueError: the directory holds something a plain memmap of tensors never has, or a
            tensor file does not match its metadata.

    Examples:
        >>> import tempfile
        >>> path = tempfile.mkdtemp()
        >>> _ = TensorDict({"a": torch.arange(3), "n": {"b": torch.ones(3, 2)}}, [3]).memmap(path)
        >>> td = load_memmap_tensors(path)
        >>> td["a"].tolist(), td["n", "b"].shape
        ([0, 1, 2], torch.Size([3, 2]))
    """
    return _load_tensors(Path(directory), owner, set(extra_files), depth=0)


def _refuse(owner: str, path: Path, why: str) -> None:
    raise ValueError(
        f"{owner}: refusing {path}: {why}. A demo storage holds only meta.json, <key>.memmap "
        f"files and nested directories (nothing is unpickled); remove what you did not write "
        f"or record the dataset again with `rts demos`."
    )


def _load_tensors(directory: Path, owner: str, extra: set[str], depth: int) -> TensorDict:
    if depth > 16:
        _refuse(owner, directory, "nested too deep")
    meta_path = directory / "meta.json"
    if not meta_path.is_file():
        _refuse(owner, directory, "no meta.json")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        _refuse(owner, meta_path, f"unreadable JSON ({type(err).__name__})")
    if not isinstance(meta, dict) or meta.get("_class", meta.get("_type")) not in _PLAIN:
        _refuse(owner, meta_path, "not the metadata of a plain TensorDict "
                f"(type {meta.get('_type') if isinstance(meta, dict) else meta!r})")
    shape = meta.get("shape")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        _refuse(owner, meta_path, f"bad batch shape {shape!r}")
    expected = {"meta.json"} | (extra if depth == 0 else set())
    leaves: dict[str, Any] = {}
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            if key not in _META_FIELDS:
                _refuse(owner, meta_path, f"unknown field {key!r}")
            continue
        if not _KEY.fullmatch(key):
            _refuse(owner, meta_path, f"key {key!r} is not a plain name")
        if "type" in entry:
            if entry["type"] != "TensorDict":
                _refuse(owner, meta_path, f"entry {key!r} is a {entry['type']!r}, not a tensor")
            expected.add(key)
            leaves[key] = _load_tensors(directory / key, owner, extra, depth + 1)
            continue
        dtype, dims = entry.get("dtype"), entry.get("shape")
        if dtype not in _DTYPES or entry.get("is_nested", False):
            _refuse(owner, meta_path, f"entry {key!r} has dtype {dtype!r} (valid: {sorted(_DTYPES)})")
        if not isinstance(dims, list) or not all(isinstance(d, int) and d >= 0 for d in dims):
            _refuse(owner, meta_path, f"entry {key!r} has a bad shape {dims!r}")
        file = directory / f"{key}.memmap"
        expected.add(file.name)
        nbytes = math.prod(dims) * _DTYPES[dtype].itemsize
        size = file.stat().st_size if file.is_file() else None
        if nbytes == 0 and size is None:
            leaves[key] = torch.empty(dims, dtype=_DTYPES[dtype])
            continue
        if size != nbytes:
            _refuse(owner, file, f"{'missing' if size is None else f'{size} bytes'}, its "
                                 f"metadata says {nbytes} bytes ({dtype} {dims})")
        leaves[key] = MemoryMappedTensor.from_filename(file, _DTYPES[dtype], dims, mode="r")
    unknown = sorted(p.name for p in directory.iterdir() if p.name not in expected)
    if unknown:
        _refuse(owner, directory / unknown[0], f"unexpected {'entries' if len(unknown) > 1 else 'entry'} "
                                               f"{unknown}")
    try:
        return TensorDict(leaves, batch_size=shape)
    except (RuntimeError, ValueError) as err:
        _refuse(owner, meta_path, f"entries do not match the batch shape {shape} ({err})")


def _check_manifest(manifest: Any, path: Path) -> None:
    owner = "DemoDataset"
    if not isinstance(manifest, dict):
        raise ValueError(f"{owner}: {path} is not a JSON object.")
    n, episodes = manifest.get("num_steps"), manifest.get("episodes")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"{owner}: {path}: num_steps must be an integer >= 0, got {n!r}.")
    if not isinstance(episodes, list) or manifest.get("num_episodes") != len(episodes):
        raise ValueError(f"{owner}: {path}: 'episodes' must list num_episodes episodes.")
    for i, e in enumerate(episodes):
        ok = isinstance(e, dict) and all(
            isinstance(e.get(k), int) and not isinstance(e.get(k), bool) for k in ("start", "length"))
        if not ok or e["start"] < 0 or e["length"] < 1 or e["start"] + e["length"] > n:
            raise ValueError(f"{owner}: {path}: episode {i} ({e!r}) does not lie in the "
                             f"{n} committed steps.")


class DemoDataset:
    """Reads a dataset written by :func:`record_demos` (only what the manifest commits).

    Nothing is unpickled: the storage is mapped by :func:`load_memmap_tensors`, which
    refuses files a demo storage never holds (a planted ``other.pickle``, say); other files
    beside ``manifest.json`` and ``storage/`` are never read (a warning names them).

    Args:
        path: the dataset directory.

    Raises:
        FileNotFoundError: ``path`` holds no ``manifest.json``.
        ValueError: a malformed manifest, or a storage that does not match it.

    Examples:
        >>> # dataset = DemoDataset("demos/transfer_cube"); dataset.episode(0)["action"].shape
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        manifest = self.path / _MANIFEST
        if not manifest.is_file():
            raise FileNotFoundError(
                f"DemoDataset: {self.path} holds no manifest.json (not a demo dataset); "
                "record one with `rts demos`.")
        try:
            self.manifest = json.loads(manifest.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"DemoDataset: {manifest} is not valid JSON ({err}).") from None
        _check_manifest(self.manifest, manifest)
        ignored = sorted(p.name for p in self.path.iterdir() if p.name not in (_MANIFEST, "storage")
                         and not (p.name.startswith(f".{_MANIFEST}.") and p.name.endswith(".tmp")))
        if ignored:
            warnings.warn(f"DemoDataset: ignoring {ignored} in {self.path} (never read).",
                          stacklevel=2)
        n = self.manifest["num_steps"]
        self._data = None
        if n:
            data = load_memmap_tensors(self.path / "storage", owner="DemoDataset",
                                       extra_files=("storage_metadata.json",))
            if data.batch_dims != 1 or data.shape[0] < n:
                raise ValueError(
                    f"DemoDataset: the manifest lists {n} steps but the storage holds "
                    f"{data.shape[0] if data.batch_dims else 0}."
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
        for name in ("seed", "shift_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**31:
                raise ValueError(f"DemosConfig.{name} must be an integer in [0, 2**31 - 1], got {value!r}.")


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
