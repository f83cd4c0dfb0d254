"""Held-out rollouts of the frozen policy, and the progress critic as a success discriminator.

:func:`record_rollouts` runs a frozen :class:`~rts_torchrl.policies.ReferenceVLA` with its base
sampler (the episodes of ``rts evaluate`` for the same seed: same runner, same seeding) and keeps the frames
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
     "episodes": int64 [E],         # episode index within the seeded run (meta["seed"])
     "success": bool [E], "max_stage": int64 [E], "steps": int64 [E],
     "meta": {...}}

Frame ``n`` of an episode is the observation after ``n`` decisions (frame 0: after reset), so an
episode of ``T`` decisions has ``T + 1`` frames, the signal length
:func:`~rts_torchrl.memory.calibrate_episode` expects.
"""

from __future__ import annotations

import io
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rts_torchrl._io import atomic_write_bytes, atomic_write_json

__all__ = [
    "ROLLOUTS_FORMAT",
    "record_rollouts",
    "load_rollouts",
    "rollout_frames",
    "discriminator_scores",
    "discriminator_metrics",
    "precision_recall_curve",
]

ROLLOUTS_FORMAT = "rts_torchrl.CriticRollouts/2"


def record_rollouts(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    seed: int,
    episodes: int,
    task: str = "transfer_cube",
    action_mode: str = "ee",
    cameras: Sequence[str] = ("top",),
    execute: int = 10,
    shift: Any = None,
    max_steps: int = 400,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the frozen policy (base sampler) for ``episodes`` episodes and records frames +
    success labels.

    The episodes are those of ``rts evaluate seed=SEED`` (and of ``rts deploy``'s base arm):
    the same runner and seeding; an :class:`~rts_torchrl.envs.EpisodeFrames` transform on the
    env keeps the frames.

    Args:
        checkpoint: a :class:`~rts_torchrl.policies.ReferenceVLA` checkpoint.
        out: directory; ``out/rollouts.pt`` and ``out/rollouts.json`` (summary) are written.

    Keyword Args:
        seed (int): the env / sampler-noise seed of the run.
        episodes (int): episodes to record.
        task (str, optional): ALOHA task. Defaults to ``"transfer_cube"``.
        action_mode (str, optional): ``"ee"`` or ``"joint"``. Defaults to ``"ee"``.
        cameras (sequence of str, optional): cameras to record; the policy's cameras are
            always rendered. Defaults to ``("top",)``.
        execute (int, optional): actions executed per decision. Defaults to ``10``.
        shift (optional): deployment shift, anything
            :func:`~rts_torchrl.envs.resolve_shift` takes (``{"layout": 0.3}``,
            ``"default"``, ...). Defaults to none.
        max_steps (int, optional): control steps per episode. Defaults to ``400``.
        progress (bool, optional): show a tqdm bar. Defaults to ``True``.

    Returns:
        the summary written to ``out/rollouts.json``.
    """
    from torchrl.envs import TransformedEnv
    from tqdm import tqdm

    from rts_torchrl.envs import AlohaBimanualEnv, EpisodeFrames, resolve_shift, run_episodes
    from rts_torchrl.memory import SuccessMemory
    from rts_torchrl.modules import (
        ChunkExecutionActor,
        RetrievalKeyEncoder,
        RetrieveThenSteerPolicy,
    )
    from rts_torchrl.policies.reference import ReferenceVLA

    if int(episodes) < 1:
        raise ValueError(f"record_rollouts: episodes must be >= 1, got {episodes!r}.")
    policy = ReferenceVLA.load(checkpoint)
    cfg = policy.config
    shift = resolve_shift(task, shift)
    render = tuple(dict.fromkeys((*cfg.cameras, *cameras)))
    capture = EpisodeFrames(cameras)
    env = TransformedEnv(
        AlohaBimanualEnv(task, action_mode=action_mode, cameras=render, image_size=cfg.image_size,
                         max_steps=max_steps, actions_per_step=execute, shift=shift),
        capture)
    # the base arm of rts deploy: an empty memory, the policy kind's base sampler, the
    # sampler noise seeded with the run's seed
    memory = SuccessMemory(RetrievalKeyEncoder.key_dim(policy.token_shape), cfg.chunk_size,
                           cfg.action_dim)
    base = RetrieveThenSteerPolicy(policy, memory,
                                   sampler="flow_euler" if cfg.kind == "flow" else "ddim",
                                   generator=torch.Generator().manual_seed(int(seed)))
    start = time.time()
    bar = tqdm(total=int(episodes), disable=not progress, desc=f"rollouts {shift or 'nominal'}")
    with torch.no_grad():
        records = run_episodes(env, ChunkExecutionActor(base, execute), episodes_per_env=int(episodes),
                               seed=int(seed), num_stages=env.base_env.num_stages,
                               on_episode=lambda rec: bar.update()).records
    bar.close()
    env.close()
    # EpisodeFrames keeps every finished episode; the records are the first `episodes`
    by_order = capture.episodes[: len(records)]
    offsets = [0]
    for ep in by_order:
        offsets.append(offsets[-1] + ep["stages"].numel())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"checkpoint": str(checkpoint), "task": task, "action_mode": action_mode,
            "execute": execute, "shift": shift, "seed": int(seed),
            "image_size": list(cfg.image_size), "minutes": (time.time() - start) / 60}
    record = {
        "format": ROLLOUTS_FORMAT,
        "cameras": list(cameras),
        "frames": {c: torch.cat([ep["frames"][c] for ep in by_order]) for c in cameras},
        "offsets": torch.tensor(offsets, dtype=torch.int64),
        "stages": torch.cat([ep["stages"] for ep in by_order]),
        "episodes": torch.tensor([r.env_episode for r in records], dtype=torch.int64),
        "success": torch.tensor([r.success for r in records], dtype=torch.bool),
        "max_stage": torch.tensor([r.max_stage for r in records], dtype=torch.int64),
        "steps": torch.tensor([r.control_steps for r in records], dtype=torch.int64),
        "meta": meta,
    }
    buffer = io.BytesIO()
    torch.save(record, buffer)
    atomic_write_bytes(out / "rollouts.pt", buffer.getvalue())
    successes = int(record["success"].sum())
    summary = {**meta, "episodes": len(records), "successes": successes,
               "success_rate": successes / len(records), "frames": offsets[-1],
               "cameras": list(cameras)}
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
