"""The ``rts deploy`` job: frozen base vs Retrieve-then-Steer on the same seeded episodes.

Schema in :mod:`~rts_torchrl.deploy.config`, builders in :mod:`~rts_torchrl.deploy.build`,
the episode loop in :func:`rts_torchrl.envs.run_episodes`, statistics in
:mod:`~rts_torchrl.deploy.summary`, figures in :mod:`~rts_torchrl.deploy.plots`; this module
runs the arms and writes the outputs.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from rts_torchrl.deploy.build import (
    env_cameras,
    key_dim_of,
    make_env,
    make_guard,
    make_memory,
    make_policy,
)
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint
from rts_torchrl.deploy.plots import plot_cumulative_success
from rts_torchrl.deploy.summary import summarize
from rts_torchrl.envs.episodes import DecisionNoise, EpisodeRecord, EpisodeStatistics
from rts_torchrl.modules.actor import ChunkExecutionActor, OnlineSimilarityCalibration

__all__ = ["run_arm", "run_deployment", "episodes_per_env", "config_json", "new_run_id",
           "open_episodes_csv", "remove_stale_results"]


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
            memory=None, rename=None, transforms=(), cameras=None, keep=None,
            rollout_keys=None, video_dir=None) -> tuple[list[EpisodeRecord], dict]:
    """Runs one arm for ``cfg.episodes`` episodes; returns the records and arm info.

    The base arm never touches a memory (its policy holds an empty one, so it is exactly the
    base sampler); the RtS arm builds ``cfg.memory`` (or continues ``memory``) and writes to
    it through a :class:`~rts_torchrl.envs.SuccessMemoryWriter` on the env. ``rename``
    (``{key name: new key}``) renames the actor's keys (``ChunkExecutionActor.set_keys``); the
    writer and the episode statistics read the renamed keys. ``transforms`` go on the env
    after the arm's own (e.g. :class:`~rts_torchrl.envs.EpisodeFrames`); ``cameras`` are
    rendered besides those the policy and the memory need. ``keep`` names the actor's
    ``tensor_keys`` fields kept in the collected steps (default
    :attr:`ChunkExecutionActor.KEEP`); with ``rollout_keys``, ``info["rollouts"]`` holds
    those entries of every recorded episode's steps (see :func:`run_episodes`). With
    ``video_dir`` and ``cfg.video.episodes``, an :class:`~rts_torchrl.envs.EpisodeVideo`
    writes those episodes as ``{video_dir}/{arm}_env{b}_ep{k:04d}.mp4`` at the control rate
    (``info["videos"]``: their sidecars).

    With ``cfg.latency.decisions > 0``, the RtS arm keeps a uniform sample of the inputs its
    actor decided on (:class:`~rts_torchrl.deploy.latency.DecisionSample`) and, after its
    last episode, replays them through the frozen base sampler and its own policy (final
    memory and gates), interleaved call by call: ``info["latency"]``
    (:func:`~rts_torchrl.deploy.latency.measure_arm_latency`), the latency that compares.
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

    owned = memory is None or arm == "base"  # a memory built here is closed here
    if arm == "base":
        # an empty memory: the policy is exactly the base sampler and never touches one
        memory = SuccessMemory(key_dim_of(frozen, cfg.memory.key_dim), frozen.chunk_size,
                               frozen.action_dim, num_envs=num_envs)
    elif memory is None:
        memory = make_memory(cfg, frozen, num_envs)
    actor = ChunkExecutionActor(make_policy(cfg, frozen, memory, arm), cfg.execute, keep=keep)
    if rename:
        actor.set_keys(**rename)
    keys = actor.tensor_keys  # the transforms read what the actor writes, renames included
    stats = EpisodeStatistics(num_stages=get_task(cfg.env.task).num_stages, arm=arm,
                              actions_per_step=cfg.execute, on_episode=on_episode)
    stats.set_keys(has_prior=keys.has_prior, t0=keys.t0, latency=keys.latency)
    if cfg.paired_noise:
        noise = DecisionNoise((frozen.chunk_size, frozen.action_dim), seed=cfg.seed)
        transforms = [noise.set_keys(noise=keys.noise), *transforms]
    video, filmed = None, None
    if video_dir is not None and cfg.video.episodes:
        from rts_torchrl.envs import EpisodeVideo, control_hz, resolve_episodes

        filmed = resolve_episodes(cfg.video.episodes, episodes_per_env(cfg.episodes, num_envs),
                                  "video.episodes")
        video = EpisodeVideo(video_dir, episodes=filmed, fps=control_hz(), prefix=arm)
        video.set_keys(has_prior=keys.has_prior, t0=keys.t0)
    extra = tuple(cameras or ())
    if arm == "base":
        env = make_env(cfg, frozen, transforms=[video, *transforms],
                       cameras=_union(env_cameras(frozen), extra), video_episodes=filmed)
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
        guard = make_guard(cfg)
        if guard is not None:
            info["guard"] = {"history": guard.history}
        env = make_env(cfg, frozen, transforms=[writer, guard, video, *transforms],
                       cameras=_union(env_cameras(frozen, memory), extra), video_episodes=filmed)
    sample = None
    if arm != "base" and cfg.latency.decisions > 0:
        from rts_torchrl.deploy.latency import DecisionSample

        policy_keys = actor.policy.tensor_keys
        sample = DecisionSample(cfg.latency.decisions, seed=cfg.seed,
                                keys=[*actor.policy.in_keys, policy_keys.noise, policy_keys.steer])
        hook = sample.attach(actor)  # before the actor's latency timer: not in latency_s
    start = time.perf_counter()
    try:
        run = run_episodes(env, actor, episodes_per_env=episodes_per_env(cfg.episodes, num_envs),
                           seed=cfg.seed, statistics=stats, keep=rollout_keys)
        info["wall_s"] = time.perf_counter() - start
        if rollout_keys is not None:
            info["rollouts"] = run.rollouts
        if video is not None:
            info["videos"] = [v.to_json() for v in video.videos]
        if arm != "base":
            info["memory"] = memory.stats()
            if "guard" in info:
                info["guard"].update(counts=guard.counts(), backed_off=guard.backed_off)
        if sample is not None:
            from rts_torchrl.deploy.latency import measure_arm_latency

            hook.remove()
            latency = measure_arm_latency(cfg, frozen, actor.policy, sample, rename=rename)
            if latency is not None:
                info["latency"] = latency
    finally:  # also on Ctrl-C or an error: the env closed, the memory's lock released now
        env.close()
        if owned:
            memory.close()
    return run.records, info


def _union(*groups) -> tuple[str, ...]:
    return tuple(dict.fromkeys(c for g in groups for c in g))


def config_json(cfg) -> Any:
    """A config dataclass as plain JSON data."""
    return json.loads(json.dumps(asdict(cfg), default=str))


def new_run_id() -> str:
    """A run id, ``YYYYmmdd-HHMMSS-PID-XXXX`` (the ``run_id`` column of ``episodes.csv``;
    ``XXXX`` is random, so two runs of one process in the same second differ)."""
    import secrets

    return f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{secrets.token_hex(2)}"


def open_episodes_csv(path: str | os.PathLike, columns: list[str]):
    """Opens ``episodes.csv`` for appending rows of ``["run_id", *columns]``.

    A rerun into the same directory appends: the rows of earlier runs stay, told apart by
    their ``run_id``. A row cut short by a kill (no final newline) is dropped first; a file
    with other columns (written by another version) is moved aside to
    ``episodes.<mtime>.csv`` with a warning, never overwritten.

    Returns:
        ``(file, csv.DictWriter)``; close the file when done.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "episodes.csv"
        >>> for run in ("a", "b"):
        ...     fh, w = open_episodes_csv(p, ["x"])
        ...     _ = w.writerow({"run_id": run, "x": 1}); fh.close()
        >>> p.read_text().split()
        ['run_id,x', 'a,1', 'b,1']
    """
    import warnings

    path = Path(path)
    fieldnames = ["run_id", *columns]
    header = ",".join(fieldnames)
    if path.exists() and path.stat().st_size:
        with open(path, "rb+") as fh:
            data = fh.read()
            first = data.split(b"\n", 1)[0].decode(errors="replace").strip()
            if first == header and not data.endswith(b"\n"):
                fh.truncate(data.rfind(b"\n") + 1)  # the row a kill cut short
        if first != header:
            aside = path.with_name(f"{path.stem}.{int(path.stat().st_mtime)}{path.suffix}")
            os.replace(path, aside)
            warnings.warn(f"{path} has other columns (another version wrote it): moved to "
                          f"{aside}.", stacklevel=2)
    new = not path.exists() or not path.stat().st_size
    fh = open(path, "a", newline="")
    writer = csv.DictWriter(fh, fieldnames=fieldnames)
    if new:
        writer.writeheader()
        fh.flush()
    return fh, writer


def remove_stale_results(out: Path, names=("results.json", "cumulative_success.png",
                                          "report.html")) -> None:
    """Removes the results of an earlier run in ``out`` (each unlink is atomic, then the
    directory is fsynced), so that a run killed before it finishes leaves no ``results.json``
    describing another run."""
    from rts_torchrl._io import fsync_dir

    for name in names:
        (Path(out) / name).unlink(missing_ok=True)
    fsync_dir(out)


def run_deployment(cfg: DeployConfig) -> dict[str, Any]:
    """Runs every arm of ``cfg`` and writes ``results.json``, ``episodes.csv``, the plot, the
    videos asked for (``cfg.video``, under ``videos/``) and ``report.html`` (``cfg.report``).

    ``results.json`` → ``latency`` is the RtS arm's replayed timing (``cfg.latency``; see
    :func:`run_arm`) and ``summary.latency_ratio`` its paired ratio RtS / base; the per-arm
    ``summary.<arm>.in_episode_latency_ms`` are the latencies the episodes saw, taken one arm
    after the other (not comparable between arms).

    Every run has a ``run_id`` (:func:`new_run_id`). ``episodes.csv`` is appended to, one row
    per episode as it ends, tagged with the run id (:func:`open_episodes_csv`); the
    ``results.json`` and the plot of an earlier run are removed before the first episode
    (:func:`remove_stale_results`), and the new ones are written (atomically) only when
    every arm has finished. So ``results.json``, when present, describes exactly the rows of
    its ``run_id``, and a run killed midway leaves its rows and no results.
    """
    from tqdm import tqdm

    from rts_torchrl._io import atomic_write_json
    from rts_torchrl.policies import load_policy, parameter_hash

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run_id = new_run_id()
    remove_stale_results(out)
    frozen = load_policy(resolve_checkpoint(cfg.checkpoint))
    frozen_hash = parameter_hash(frozen)
    logger = None
    if cfg.logger == "csv":
        from torchrl.record.loggers import CSVLogger

        # scalars only: videos are MP4 files of EpisodeVideo (the CSV logger's MP4 needs
        # torchcodec, which does not pair with our torch pin)
        logger = CSVLogger("deploy", log_dir=str(out / "logs"), video_format="pt")
    elif cfg.logger:
        from torchrl.record.loggers import get_logger

        logger = get_logger(cfg.logger, logger_name=str(out / "logs"), experiment_name="deploy")
    total = episodes_per_env(cfg.episodes, cfg.env.num_envs) * cfg.env.num_envs * len(cfg.arms)
    bar = tqdm(total=total, disable=not cfg.progress, desc="rts deploy")
    columns = [f.name for f in fields(EpisodeRecord) if f.name != "initial_state"]
    records: dict[str, list[EpisodeRecord]] = {}
    infos: dict[str, Any] = {}
    video_dir = out / "videos" if cfg.video.episodes else None
    fh, writer = open_episodes_csv(out / "episodes.csv", columns)
    with fh:
        def write_row(rec: EpisodeRecord) -> None:
            writer.writerow({"run_id": run_id, **rec.row()})
            fh.flush()

        for arm in cfg.arms:
            records[arm], infos[arm] = run_arm(cfg, frozen, arm, bar=bar, logger=logger,
                                               csv_writer=write_row, video_dir=video_dir)
    bar.close()
    shift = cfg.env.resolved_shift()
    # the one comparable latency measurement (the RtS arm's replay); absent when turned off
    latency = infos.get("rts", {}).pop("latency", None)
    result = {
        "run_id": run_id,
        "config": config_json(cfg),
        "shift": shift,
        "summary": summarize(records, seed=cfg.seed, latency=latency),
        "arms": infos,
        "policy_unchanged": parameter_hash(frozen) == frozen_hash,
    }
    if latency is not None:
        result["latency"] = latency
    if video_dir is not None:
        from rts_torchrl.deploy.videos import pair_videos

        result["videos"] = pair_videos(infos, video_dir, relative_to=out,
                                       compose=cfg.video.side_by_side)
    plot_cumulative_success(records, out / "cumulative_success.png",
                            title=f"{cfg.env.task}, shift {shift}")
    atomic_write_json(out / "results.json", result)
    if cfg.report:
        from rts_torchrl.deploy.report import write_report

        result["report"] = str(write_report(out))
    result["records"] = records
    return result
