"""Held-out rollouts of the frozen policy, and the progress critic as a success discriminator.

:func:`record_rollouts` runs a frozen :class:`~rts_torchrl.policies.ReferenceVLA` with its base
sampler (as ``rts evaluate`` does: same env, same per-seed noise) and keeps the frames
at every decision step plus the environment's success label. :func:`discriminator_scores`
calibrates each recorded episode with a progress estimator (the paper's accumulation and
progress peak), and :func:`discriminator_metrics` / :func:`precision_recall_curve` compare the
accepted episodes (``P >= eta``) against the true success labels.

A recording is one ``rollouts.pt`` file (a plain dict that ``torch.load(weights_only=True)``
reads)::

    {"format": "rts_torchrl.CriticRollouts/1",
     "cameras": [...], "frames": {camera: uint8 [N, 3, H, W]},
     "offsets": int64 [E + 1],      # episode e owns frames offsets[e]:offsets[e + 1]
     "stages": int64 [N],           # env stage observed with each frame
     "seeds": int64 [E], "success": bool [E], "max_stage": int64 [E], "steps": int64 [E],
     "meta": {...}}

Frame ``n`` of an episode is the observation after ``n`` decisions (frame 0: after reset), so an
episode of ``T`` decisions has ``T + 1`` frames, the signal length
:func:`~rts_torchrl.memory.calibrate_episode` expects.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rts_torchrl._io import atomic_write_json

__all__ = [
    "ROLLOUTS_FORMAT",
    "record_rollouts",
    "load_rollouts",
    "rollout_frames",
    "discriminator_scores",
    "discriminator_metrics",
    "precision_recall_curve",
]

ROLLOUTS_FORMAT = "rts_torchrl.CriticRollouts/1"


class _FrameRecorder:
    """Wraps an env and keeps the requested camera frames of every reset / step."""

    def __init__(self, env, cameras: Sequence[str]) -> None:
        self._env = env
        self._cameras = tuple(cameras)
        self.frames: list[dict[str, Tensor]] = []
        self.stages: list[int] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def _keep(self, obs) -> None:
        self.frames.append({c: obs.get(("observation", "image", c)).clone() for c in self._cameras})
        self.stages.append(int(obs.get("stage")))

    def set_seed(self, seed: int):
        return self._env.set_seed(seed)

    def reset(self, *args, **kwargs):
        td = self._env.reset(*args, **kwargs)
        self.frames, self.stages = [], []
        self._keep(td)
        return td

    def step(self, tensordict):
        out = self._env.step(tensordict)
        self._keep(out.get("next"))
        return out


def record_rollouts(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    seeds: Sequence[int],
    task: str = "transfer_cube",
    action_mode: str = "ee",
    cameras: Sequence[str] = ("top",),
    execute: int = 10,
    shift: Any = None,
    progress: bool = True,
    run_episode: Callable | None = None,
) -> dict[str, Any]:
    """Runs the frozen policy (base sampler) on ``seeds`` and records frames + success labels.

    The episode loop is ``run_episode(env, policy, seed, execute=execute)`` (returning an
    object with ``success``, ``max_stage`` and ``steps``) on an env wrapper that keeps the
    frames, so the actions are those of ``rts evaluate`` for the same seeds.

    Args:
        checkpoint: a :class:`~rts_torchrl.policies.ReferenceVLA` checkpoint.
        out: directory; ``out/rollouts.pt`` and ``out/rollouts.json`` (summary) are written.

    Keyword Args:
        seeds (sequence of int): one episode per seed (layout seed and sampler-noise seed).
        task (str, optional): ALOHA task. Defaults to ``"transfer_cube"``.
        action_mode (str, optional): ``"ee"`` or ``"joint"``. Defaults to ``"ee"``.
        cameras (sequence of str, optional): cameras to record; the policy's cameras are
            always rendered. Defaults to ``("top",)``.
        execute (int, optional): actions executed per decision. Defaults to ``10``.
        shift (optional): deployment shift, anything
            :func:`~rts_torchrl.envs.resolve_shift` takes (``{"layout": 0.3}``,
            ``"default"``, ...). Defaults to none.
        progress (bool, optional): show a tqdm bar. Defaults to ``True``.
        run_episode (callable, optional): the episode loop. Defaults to the deployment's
            (see the TODO below).

    Returns:
        the summary written to ``out/rollouts.json``.
    """
    from tqdm import tqdm

    from rts_torchrl.envs import AlohaBimanualEnv, resolve_shift
    from rts_torchrl.memory import SuccessMemory
    from rts_torchrl.modules import RetrievalKeyEncoder, RetrieveThenSteerPolicy
    from rts_torchrl.policies.reference import ReferenceVLA

    if run_episode is None:
        # TODO(issue 9): the lead ports this call site to the collector-based runner
        # (rts_torchrl.envs.runner); until then the deployment's per-episode loop runs it.
        from rts_torchrl.deploy.episodes import run_episode

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("record_rollouts: seeds must name at least one episode.")
    policy = ReferenceVLA.load(checkpoint)
    cfg = policy.config
    shift = resolve_shift(task, shift)
    render = tuple(dict.fromkeys((*cfg.cameras, *cameras)))
    env = AlohaBimanualEnv(task, action_mode=action_mode, cameras=render,
                           image_size=cfg.image_size, actions_per_step=execute, shift=shift)
    recorder = _FrameRecorder(env, cameras)
    key_dim = RetrievalKeyEncoder.key_dim(policy.token_shape)
    base = RetrieveThenSteerPolicy(policy, SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim),
                                   sampler="flow_euler" if cfg.kind == "flow" else "ddim")
    frames: dict[str, list[Tensor]] = {c: [] for c in cameras}
    stages: list[int] = []
    offsets, success, max_stage, steps = [0], [], [], []
    start = time.time()
    with torch.no_grad():
        for seed in tqdm(seeds, disable=not progress, desc=f"rollouts {shift or 'nominal'}"):
            result = run_episode(recorder, base, seed, execute=execute)
            for c in cameras:
                frames[c].extend(f[c] for f in recorder.frames)
            stages.extend(recorder.stages)
            offsets.append(offsets[-1] + len(recorder.frames))
            success.append(result.success)
            max_stage.append(result.max_stage)
            steps.append(result.steps)
    env.close()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"checkpoint": str(checkpoint), "task": task, "action_mode": action_mode,
            "execute": execute, "shift": shift, "image_size": list(cfg.image_size),
            "minutes": (time.time() - start) / 60}
    record = {
        "format": ROLLOUTS_FORMAT,
        "cameras": list(cameras),
        "frames": {c: torch.stack(v) for c, v in frames.items()},
        "offsets": torch.tensor(offsets, dtype=torch.int64),
        "stages": torch.tensor(stages, dtype=torch.int64),
        "seeds": torch.tensor(seeds, dtype=torch.int64),
        "success": torch.tensor(success, dtype=torch.bool),
        "max_stage": torch.tensor(max_stage, dtype=torch.int64),
        "steps": torch.tensor(steps, dtype=torch.int64),
        "meta": meta,
    }
    tmp = out / "rollouts.pt.tmp"
    torch.save(record, tmp)
    os.replace(tmp, out / "rollouts.pt")
    summary = {**meta, "episodes": len(seeds), "seeds": [seeds[0], seeds[-1]],
               "successes": int(sum(success)), "success_rate": sum(success) / len(seeds),
               "frames": offsets[-1], "cameras": list(cameras)}
    atomic_write_json(out / "rollouts.json", summary)
    return summary


def load_rollouts(path: str | os.PathLike) -> dict[str, Any]:
    """Reads a recording written by :func:`record_rollouts` (a directory or its ``rollouts.pt``).

    Raises:
        ValueError: if the file is not a recording of this format.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "rollouts.pt"
    if not path.exists():
        raise FileNotFoundError(f"load_rollouts: {path} does not exist; record it with record_rollouts.")
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"load_rollouts: {path} is not a weights-only file ({type(err).__name__}: {err}).") from None
    if not isinstance(record, dict) or record.get("format") != ROLLOUTS_FORMAT:
        raise ValueError(f"load_rollouts: {path} is not a {ROLLOUTS_FORMAT} recording.")
    return record


def rollout_frames(record: dict[str, Any], episode: int) -> list[dict[str, Tensor]]:
    """The frames of one recorded episode as a list of ``{camera: uint8 [3, H, W]}``."""
    lo, hi = int(record["offsets"][episode]), int(record["offsets"][episode + 1])
    return [{c: record["frames"][c][n] for c in record["cameras"]} for n in range(lo, hi)]


def discriminator_scores(
    record: dict[str, Any], estimator, *, interval: int = 1, eta: float = 0.95
) -> dict[str, Tensor]:
    """Completion score ``P`` and acceptance of every recorded episode under ``estimator``.

    Each episode goes through :func:`~rts_torchrl.memory.calibrate_episode` with its frames
    (``T + 1`` of them for ``T`` decisions) at interval ``interval``.

    Returns:
        ``{"score": float [E], "accepted": bool [E], "success": bool [E], "peak_step": int64 [E]}``.
    """
    from rts_torchrl.memory import calibrate_episode

    scores, accepted, peaks = [], [], []
    for e in range(record["success"].numel()):
        frames = rollout_frames(record, e)
        cal = calibrate_episode(frames, len(frames) - 1, estimator=estimator,
                                interval=interval, eta=eta)
        scores.append(cal.score)
        accepted.append(cal.accepted)
        peaks.append(cal.peak_step)
    return {"score": torch.tensor(scores), "accepted": torch.tensor(accepted, dtype=torch.bool),
            "success": record["success"].clone(), "peak_step": torch.tensor(peaks)}


def discriminator_metrics(predicted: Tensor, actual: Tensor) -> dict[str, float]:
    """Accuracy, precision, recall and F1 of boolean predictions against boolean labels.

    Precision is ``nan`` when nothing is predicted positive, recall ``nan`` without positives.

    Examples:
        >>> import torch
        >>> m = discriminator_metrics(torch.tensor([True, True, False, False]),
        ...                           torch.tensor([True, False, True, False]))
        >>> m["accuracy"], m["precision"], m["recall"], m["f1"]
        (0.5, 0.5, 0.5, 0.5)
    """
    predicted, actual = torch.as_tensor(predicted, dtype=torch.bool), torch.as_tensor(actual, dtype=torch.bool)
    if predicted.shape != actual.shape:
        raise ValueError(
            f"discriminator_metrics: predictions {tuple(predicted.shape)} and labels "
            f"{tuple(actual.shape)} differ in shape."
        )
    tp = int((predicted & actual).sum())
    fp = int((predicted & ~actual).sum())
    fn = int((~predicted & actual).sum())
    tn = int((~predicted & ~actual).sum())
    n = max(1, predicted.numel())
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
    return {"accuracy": (tp + tn) / n, "precision": precision, "recall": recall, "f1": f1,
            "tp": tp, "fp": fp, "fn": fn, "tn": tn}


def precision_recall_curve(scores: Tensor, actual: Tensor) -> dict[str, Tensor]:
    """Precision and recall of ``score >= eta`` for every distinct score taken as ``eta``.

    Returns ``{"eta", "precision", "recall"}`` sorted by decreasing ``eta`` (precision is
    ``1`` where nothing is accepted, the usual convention).

    Examples:
        >>> import torch
        >>> c = precision_recall_curve(torch.tensor([0.75, 0.5, 0.25]), torch.tensor([True, False, True]))
        >>> c["eta"].tolist(), c["precision"].tolist(), c["recall"].tolist()
        ([0.75, 0.5, 0.25], [1.0, 0.5, 0.6666666865348816], [0.5, 0.5, 1.0])
    """
    scores = torch.as_tensor(scores, dtype=torch.float32)
    actual = torch.as_tensor(actual, dtype=torch.bool)
    etas = torch.unique(scores).flip(0)
    accepted = scores.unsqueeze(0) >= etas.unsqueeze(1)  # [K, E]
    tp = (accepted & actual).sum(1).float()
    npred = accepted.sum(1).float()
    precision = torch.where(npred > 0, tp / npred.clamp_min(1), torch.ones_like(tp))
    recall = tp / actual.sum().clamp_min(1)
    return {"eta": etas, "precision": precision, "recall": recall}
