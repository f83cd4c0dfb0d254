"""The ``rts deploy`` job: frozen base vs Retrieve-then-Steer on the same seeded episodes.

Schema in :mod:`~rts_torchrl.deploy.config`, builders in :mod:`~rts_torchrl.deploy.build`,
the episode loop in :func:`rts_torchrl.envs.run_episodes`, statistics in
:mod:`~rts_torchrl.deploy.summary`, figures in :mod:`~rts_torchrl.deploy.plots`; this module
runs the arms and writes the outputs.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from rts_torchrl.deploy.build import env_cameras, key_dim_of, make_env, make_memory, make_policy
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint
from rts_torchrl.deploy.plots import plot_cumulative_success
from rts_torchrl.deploy.summary import summarize
from rts_torchrl.envs.episodes import EpisodeRecord, EpisodeStatistics
from rts_torchrl.modules.actor import ChunkExecutionActor, OnlineSimilarityCalibration

__all__ = ["run_arm", "run_deployment", "episodes_per_env", "config_json"]


def episodes_per_env(episodes: int, num_envs: int) -> int:
    """Episodes each environment runs so that the batch runs at least ``episodes``."""
    return -(-int(episodes) // max(1, int(num_envs)))


def _scalar_logger(logger, arm: str):
    """Per-episode scalars through a TorchRL logger."""
    successes: list[bool] = []

    def log(rec: EpisodeRecord) -> None:
        successes.append(rec.success)
        step = rec.episode
        for name, value in (("success", float(rec.success)),
                            ("cumulative_success", sum(successes) / len(successes)),
                            ("max_stage", float(rec.max_stage)),
                            ("memory_size", float(rec.memory_size)),
                            ("prior_fraction", rec.prior_fraction), ("mean_t0", rec.mean_t0),
                            ("latency_ms", 1e3 * rec.latency_s)):
            logger.log_scalar(f"{arm}/{name}", value, step=step)

    return log


def run_arm(cfg: DeployConfig, frozen, arm: str, *, bar=None, logger=None, csv_writer=None,
            memory=None, rename=None, transforms=(), cameras=None) -> tuple[list[EpisodeRecord], dict]:
    """Runs one arm for ``cfg.episodes`` episodes; returns the records and arm info.

    The base arm never touches a memory (its policy holds an empty one, so it is exactly the
    base sampler); the RtS arm builds ``cfg.memory`` (or continues ``memory``) and writes to
    it through a :class:`~rts_torchrl.envs.SuccessMemoryWriter` on the env. ``rename``
    (``{key name: new key}``) renames the actor's keys (``ChunkExecutionActor.set_keys``); the
    writer and the episode statistics read the renamed keys. ``transforms`` go on the env
    after the arm's own (e.g. :class:`~rts_torchrl.envs.EpisodeFrames`); ``cameras`` are
    rendered besides those the policy and the memory need.
    """
    from rts_torchrl.envs import SuccessMemoryWriter, get_task, run_episodes
    from rts_torchrl.memory import SuccessMemory

    num_envs = cfg.env.num_envs
    info: dict[str, Any] = {}
    callbacks = []
    if logger is not None:
        callbacks.append(_scalar_logger(logger, arm))
    if csv_writer is not None:
        callbacks.append(csv_writer)
    if bar is not None:
        wins: list[bool] = []

        def show(rec: EpisodeRecord) -> None:
            wins.append(rec.success)
            bar.update()
            bar.set_postfix({arm: f"{sum(wins) / len(wins):.2f}", "memory": rec.memory_size})

        callbacks.append(show)

    def on_episode(rec: EpisodeRecord) -> None:
        for fn in callbacks:
            fn(rec)

    if arm == "base":
        # an empty memory: the policy is exactly the base sampler and never touches one
        memory = SuccessMemory(key_dim_of(frozen), frozen.chunk_size, frozen.action_dim,
                               num_envs=num_envs)
    elif memory is None:
        memory = make_memory(cfg, frozen, num_envs)
    actor = ChunkExecutionActor(make_policy(cfg, frozen, memory, arm), cfg.execute)
    if rename:
        actor.set_keys(**rename)
    keys = actor.tensor_keys  # the transforms read what the actor writes, renames included
    stats = EpisodeStatistics(num_stages=get_task(cfg.env.task).num_stages, arm=arm,
                              actions_per_step=cfg.execute, on_episode=on_episode)
    stats.set_keys(has_prior=keys.has_prior, t0=keys.t0, latency=keys.latency)
    video = None
    if cfg.video and logger is not None:
        from torchrl.record import VideoRecorder

        video = VideoRecorder(logger, tag=f"{arm}_episode", skip=1, dump_on_done=True,
                              in_keys=[("observation", "image", frozen.config.cameras[0])])
    extra = tuple(cameras or ())
    if arm == "base":
        env = make_env(cfg, frozen, transforms=[video, *transforms],
                       cameras=_union(env_cameras(frozen), extra))
    else:
        info["memory_start"] = len(memory)
        gate = None
        if cfg.rts.gamma_sim is None:
            gate = OnlineSimilarityCalibration(actor.policy, every=cfg.rts.recalibrate_every,
                                               gate_quantile=cfg.rts.gate_quantile,
                                               s_scale=cfg.rts.s_scale)
            info["gate_history"] = gate.history

        def on_commit(b: int, result) -> None:
            stats.note_commit(b, written=result.written, score=result.score,
                              memory_size=len(memory))
            if gate is not None:
                gate(b, result)

        writer = SuccessMemoryWriter(memory, task=cfg.env.task, on_commit=on_commit)
        writer.set_keys(key=keys.key, action=keys.action)
        env = make_env(cfg, frozen, transforms=[writer, video, *transforms],
                       cameras=_union(env_cameras(frozen, memory), extra))
    start = time.perf_counter()
    run = run_episodes(env, actor, episodes_per_env=episodes_per_env(cfg.episodes, num_envs),
                       seed=cfg.seed, statistics=stats)
    info["wall_s"] = time.perf_counter() - start
    if arm != "base":
        info["memory"] = memory.stats()
    env.close()
    return run.records, info


def _union(*groups) -> tuple[str, ...]:
    return tuple(dict.fromkeys(c for g in groups for c in g))


def config_json(cfg) -> Any:
    """A config dataclass as plain JSON data."""
    return json.loads(json.dumps(asdict(cfg), default=str))


def run_deployment(cfg: DeployConfig) -> dict[str, Any]:
    """Runs every arm of ``cfg`` and writes ``results.json``, ``episodes.csv`` and the plot."""
    from tqdm import tqdm

    from rts_torchrl._io import atomic_write_json
    from rts_torchrl.policies import ReferenceVLA, parameter_hash

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frozen = ReferenceVLA.load(str(resolve_checkpoint(cfg.checkpoint)))
    frozen_hash = parameter_hash(frozen)
    logger = None
    if cfg.logger == "csv":
        from torchrl.record.loggers import CSVLogger

        # videos as tensors (.pt): MP4 would need torchcodec, which is not installed here
        logger = CSVLogger("deploy", log_dir=str(out / "logs"), video_format="pt")
    elif cfg.logger:
        from torchrl.record.loggers import get_logger

        logger = get_logger(cfg.logger, logger_name=str(out / "logs"), experiment_name="deploy")
    total = episodes_per_env(cfg.episodes, cfg.env.num_envs) * cfg.env.num_envs * len(cfg.arms)
    bar = tqdm(total=total, disable=not cfg.progress, desc="rts deploy")
    columns = [f.name for f in fields(EpisodeRecord) if f.name != "initial_state"]
    records: dict[str, list[EpisodeRecord]] = {}
    infos: dict[str, Any] = {}
    with open(out / "episodes.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()

        def write_row(rec: EpisodeRecord) -> None:
            writer.writerow(rec.row())
            fh.flush()

        for arm in cfg.arms:
            records[arm], infos[arm] = run_arm(cfg, frozen, arm, bar=bar, logger=logger,
                                               csv_writer=write_row)
    bar.close()
    shift = cfg.env.resolved_shift()
    result = {
        "config": config_json(cfg),
        "shift": shift,
        "summary": summarize(records, seed=cfg.seed),
        "arms": infos,
        "policy_unchanged": parameter_hash(frozen) == frozen_hash,
    }
    atomic_write_json(out / "results.json", result)
    plot_cumulative_success(records, out / "cumulative_success.png",
                            title=f"{cfg.env.task}, shift {shift}")
    result["records"] = records
    return result
