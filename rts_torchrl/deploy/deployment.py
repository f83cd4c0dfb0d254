"""The ``rts deploy`` job: frozen base vs Retrieve-then-Steer on the same seeded episodes."""

from __future__ import annotations

import csv
import json
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torchrl.collectors import bootstrap_estimate, paired_comparison

from rts_torchrl.deploy.actor import ChunkExecutionActor, OnlineSimilarityCalibration
from rts_torchrl.deploy.runner import EpisodeRecord, collect_episodes, episodes_per_env

__all__ = [
    "DeployConfig",
    "EnvConfig",
    "RtSConfig",
    "MemoryConfig",
    "ARMS",
    "ESTIMATORS",
    "validate_config",
    "run_deployment",
    "summarize",
    "summary_table",
    "plot_cumulative_success",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
#: the env entry each progress estimator a memory config may name reads: the stage or
#: success signal, or the frames of the critic's cameras (at the memory's evaluation times)
SIGNAL_KEYS = {"stage": "stage", "success": "success", "critic": ("observation", "image")}
#: progress estimators a memory config may name
ESTIMATORS = tuple(SIGNAL_KEYS)
#: what an arm may be: the frozen base sampler, or a steered policy
ARMS = ("base", "rts")


@dataclass
class EnvConfig:
    """The deployment environment (see ``configs/deploy.yaml``)."""

    task: str = "transfer_cube"
    action_mode: str = "ee"
    shift: Any = "default"  #: "default", "none"/None, or a mapping name -> magnitude
    shift_seed: int = 0
    max_steps: int = 400
    num_envs: int = 1
    parallel: bool = False


@dataclass
class MemoryConfig:
    """How the success memory is built."""

    capacity: int | None = None
    interval: int = 1
    eta: float = 0.95
    verify: bool = True
    truncate: bool = True
    estimator: str = "stage"
    critic: str | None = None  #: critic checkpoint for ``estimator=critic``
    dir: str | None = None  #: persist (and continue) the memory there


@dataclass
class RtSConfig:
    """Retrieval, filtering, aggregation and guidance settings."""

    k: int = 10
    tau: float = 0.05
    use_dtw: bool = True
    kappa: float = 2.0
    t_min: float = 0.3
    alpha: float = 1.0
    beta: float = 0.05
    gamma: float = 2.0
    fixed_t0: float | None = None
    gamma_sim: float | None = None  #: a fixed gate; ``None`` calibrates online
    s_scale: float | None = None  #: a fixed similarity scale; ``None`` calibrates
    gate_quantile: float = 0.25
    recalibrate_every: int = 5


@dataclass
class DeployConfig:
    """Everything ``rts deploy`` runs (composed by Hydra from ``configs/deploy.yaml``)."""

    checkpoint: str = "checkpoints/transfer_cube_ee_flow.pt"
    episodes: int = 60
    seed: int = 10_000
    execute: int = 10
    arms: tuple[str, ...] = ARMS
    sampler: dict = field(default_factory=lambda: {"name": "prior_guided_flow"})
    base_sampler: str | None = None  #: defaults to the policy kind's base sampler
    env: EnvConfig = field(default_factory=EnvConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    rts: RtSConfig = field(default_factory=RtSConfig)
    logger: str = "csv"
    video: bool = False
    progress: bool = True
    out_dir: str = "outputs/deploy"

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> DeployConfig:
        """Builds a config from a (Hydra) mapping; unknown settings fail with the valid ones."""
        raw = dict(raw)
        nested = {"env": EnvConfig, "memory": MemoryConfig, "rts": RtSConfig}
        kwargs = {}
        valid = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - valid)
        if unknown:
            raise ValueError(f"rts deploy: unknown settings {unknown}; valid: {sorted(valid)}.")
        for name, value in raw.items():
            if name in nested:
                sub = nested[name]
                sub_valid = {f.name for f in fields(sub)}
                bad = sorted(set(value or {}) - sub_valid)
                if bad:
                    raise ValueError(
                        f"rts deploy: unknown {name} settings {bad}; valid: {sorted(sub_valid)}."
                    )
                value = sub(**(value or {}))
            elif name == "arms":
                value = tuple(value)
            kwargs[name] = value
        return cls(**kwargs)


def _resolve_checkpoint(path: str) -> Path:
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    in_repo = REPO_ROOT / p
    return in_repo if in_repo.exists() else p


def resolve_shift(env: EnvConfig):
    """The shift mapping of ``env.shift`` (``"default"`` is the task's default shift)."""
    from rts_torchrl.deploy.evaluate import DEFAULT_SHIFTS

    shift = env.shift
    if shift in (None, "none", "nominal"):
        return None
    if shift == "default":
        return dict(DEFAULT_SHIFTS[env.task])
    if isinstance(shift, str):
        raise ValueError(
            f"rts deploy: env.shift must be 'default', 'none' or a mapping like "
            f"{{layout: 0.3}}, got {shift!r}."
        )
    return dict(shift)


def make_shifts(env: EnvConfig):
    """The :class:`~rts_torchrl.envs.DeploymentShift` tuple of ``env`` (seeded by ``shift_seed``)."""
    from rts_torchrl.envs import DeploymentShift, parse_shifts

    return tuple(DeploymentShift(s.name, s.magnitude, int(env.shift_seed))
                 for s in parse_shifts(resolve_shift(env)))


def validate_config(cfg: DeployConfig) -> None:
    """Fails before anything runs on a bad name or value, listing the valid ones."""
    from rts_torchrl.envs import TASKS
    from rts_torchrl.modules.samplers import SAMPLERS

    if cfg.env.task not in TASKS:
        raise ValueError(f"rts deploy: unknown task {cfg.env.task!r}; valid tasks: {sorted(TASKS)}.")
    name = cfg.sampler.get("name")
    for sampler in (name, cfg.base_sampler):
        if sampler is not None and sampler not in SAMPLERS:
            raise ValueError(f"rts deploy: unknown sampler {sampler!r}; valid samplers: {sorted(SAMPLERS)}.")
    make_shifts(cfg.env)  # raises on unknown shifts, listing the valid ones
    bad_arms = sorted(set(cfg.arms) - set(ARMS))
    if bad_arms or not cfg.arms:
        raise ValueError(f"rts deploy: arms must be a non-empty subset of {list(ARMS)}, got {list(cfg.arms)}.")
    if cfg.memory.estimator not in ESTIMATORS:
        raise ValueError(
            f"rts deploy: unknown memory.estimator {cfg.memory.estimator!r}; valid: {list(ESTIMATORS)}."
        )
    if cfg.memory.estimator == "critic" and not cfg.memory.critic:
        raise ValueError("rts deploy: memory.estimator=critic needs memory.critic=<checkpoint>.")
    if cfg.episodes < 1:
        raise ValueError(f"rts deploy: episodes must be >= 1, got {cfg.episodes}.")
    if cfg.env.num_envs < 1:
        raise ValueError(f"rts deploy: env.num_envs must be >= 1, got {cfg.env.num_envs}.")
    if cfg.video and not cfg.logger:
        raise ValueError("rts deploy: video=true writes through a logger; set logger=csv (or another).")
    if cfg.logger not in ("csv", "tensorboard", "wandb", ""):
        raise ValueError(f"rts deploy: logger must be csv, tensorboard, wandb or '', got {cfg.logger!r}.")
    ckpt = _resolve_checkpoint(cfg.checkpoint)
    if not ckpt.exists():
        raise FileNotFoundError(f"rts deploy: checkpoint {cfg.checkpoint} not found.")


# --------------------------------------------------------------------------- building
def reference_key_dim(config) -> int:
    """Retrieval-key size of a :class:`ReferenceVLA`: views x pooled grid x channels."""
    gh, gw = config.token_grid
    return len(config.cameras) * ((gh + 1) // 2) * ((gw + 1) // 2) * config.channels


def _estimator(cfg: MemoryConfig):
    from rts_torchrl.memory import EnvStageProgress

    if cfg.estimator == "stage":
        return EnvStageProgress(4)
    if cfg.estimator == "success":
        return EnvStageProgress(1)
    from rts_torchrl.policies.critic import CriticProgress

    return CriticProgress.from_checkpoint(str(_resolve_checkpoint(cfg.critic)))


def env_cameras(policy, memory=None) -> tuple[str, ...]:
    """Cameras the env renders: the policy's, plus those of the memory's critic, if any."""
    from rts_torchrl.policies.critic import CriticProgress

    cams = list(policy.config.cameras)
    if memory is not None and isinstance(memory.estimator, CriticProgress):
        cams += [c for c in memory.estimator.critic.config.cameras if c not in cams]
    return tuple(cams)


def make_memory(cfg: DeployConfig, policy, num_envs: int):
    """The success memory ``cfg.memory`` describes (its estimator built once)."""
    from rts_torchrl.memory import SuccessMemory

    return SuccessMemory(
        reference_key_dim(policy.config), policy.chunk_size, policy.action_dim,
        capacity=cfg.memory.capacity, directory=cfg.memory.dir, num_envs=num_envs,
        estimator=_estimator(cfg.memory), interval=cfg.memory.interval, eta=cfg.memory.eta,
        verify=cfg.memory.verify, truncate=cfg.memory.truncate,
    )


def make_env(cfg: DeployConfig, policy, writer=None, video_logger=None, video_tag: str = "episode"):
    """The (batched) deployment env; ``writer`` goes on the batch, in this process.

    With ``video_logger``, TorchRL's :class:`~torchrl.record.VideoRecorder` writes one video
    of the policy's first camera per finished episode through that logger.
    """
    from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv

    from rts_torchrl.envs import AlohaBimanualEnv

    pcfg = policy.config
    shift = make_shifts(cfg.env)
    cameras = env_cameras(policy, None if writer is None else writer.memory)

    def make_one():
        return AlohaBimanualEnv(cfg.env.task, action_mode=cfg.env.action_mode,
                                cameras=cameras, image_size=pcfg.image_size,
                                max_steps=cfg.env.max_steps, actions_per_step=cfg.execute,
                                shift=shift)

    if cfg.env.num_envs == 1:
        env = make_one()
    elif cfg.env.parallel:
        env = ParallelEnv(cfg.env.num_envs, make_one, mp_start_method="fork")
    else:
        env = SerialEnv(cfg.env.num_envs, make_one)
    transforms = [] if writer is None else [writer]
    if video_logger is not None:
        from torchrl.record import VideoRecorder

        transforms.append(VideoRecorder(video_logger, tag=video_tag, skip=1, dump_on_done=True,
                                        in_keys=[("observation", "image", pcfg.cameras[0])]))
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def layout_of(cfg: DeployConfig):
    """The action layout of the env's action mode (rotations and grippers of both arms)."""
    from rts_torchrl.modules import ActionLayout

    if cfg.env.action_mode == "ee":
        # per arm: xyz (euclidean), axis-angle (rotation), gripper (continuous, 0..1)
        return ActionLayout(14, rotations=[3, 10], grippers=[6, 13], gripper_low=0.0,
                            gripper_high=1.0)
    return ActionLayout(14, grippers=[6, 13], gripper_low=0.0, gripper_high=1.0)


def make_policy(cfg: DeployConfig, frozen, memory, arm: str, seed: int):
    from rts_torchrl.modules import AdaptiveGuidance, RetrieveThenSteerPolicy

    gen = torch.Generator().manual_seed(int(seed))
    if arm == "base":
        name = cfg.base_sampler or ("flow_euler" if frozen.kind == "flow" else "ddim")
        return RetrieveThenSteerPolicy(frozen, memory, sampler=name, generator=gen)
    r = cfg.rts
    sampler_kwargs = {k: v for k, v in cfg.sampler.items() if k != "name"}
    from rts_torchrl.modules.samplers import make_sampler

    sampler = make_sampler(cfg.sampler["name"], kind=frozen.kind, **sampler_kwargs)
    gamma_sim = -1.0 if r.gamma_sim is None else float(r.gamma_sim)
    guidance = AdaptiveGuidance(s_ref=gamma_sim, s_scale=r.s_scale or 5e-4, alpha=r.alpha,
                                beta=r.beta, gamma=r.gamma, t_min=r.t_min, fixed_t0=r.fixed_t0)
    return RetrieveThenSteerPolicy(
        frozen, memory, layout=layout_of(cfg), sampler=sampler, k=r.k,
        gamma_sim=gamma_sim, tau=r.tau, use_dtw=r.use_dtw, kappa=r.kappa, guidance=guidance,
        generator=gen,
    )


# --------------------------------------------------------------------------- running
def run_arm(cfg: DeployConfig, frozen, arm: str, *, bar=None, logger=None, csv_writer=None,
            memory=None) -> tuple[list[EpisodeRecord], dict]:
    """Runs one arm for ``cfg.episodes`` episodes; returns the records and arm info."""
    from rts_torchrl.envs import SuccessMemoryWriter
    from rts_torchrl.memory import SuccessMemory

    num_envs = cfg.env.num_envs
    commits: dict[int, deque] = {b: deque() for b in range(num_envs)}
    info: dict[str, Any] = {}
    if arm == "base":
        memory = SuccessMemory(reference_key_dim(frozen.config), frozen.chunk_size,
                               frozen.action_dim, num_envs=num_envs)
        policy = make_policy(cfg, frozen, memory, arm, cfg.seed)
        env = make_env(cfg, frozen, video_logger=logger if cfg.video else None,
                       video_tag=f"{arm}_episode")
    else:
        if memory is None:
            memory = make_memory(cfg, frozen, num_envs)
        info["memory_start"] = len(memory)
        policy = make_policy(cfg, frozen, memory, arm, cfg.seed)
        gate = None
        if cfg.rts.gamma_sim is None:
            gate = OnlineSimilarityCalibration(policy, every=cfg.rts.recalibrate_every,
                                               gate_quantile=cfg.rts.gate_quantile,
                                               s_scale=cfg.rts.s_scale)
            info["gate_history"] = gate.history

        written = [memory.stats()["entries_written"]]

        def on_commit(b, cal):
            now = memory.stats()["entries_written"]
            commits[b].append((cal, now > written[0], len(memory)))
            written[0] = now
            if gate is not None:
                gate(b, cal)

        writer = SuccessMemoryWriter(memory, signal_key=SIGNAL_KEYS[cfg.memory.estimator], task=cfg.env.task,
                                     on_commit=on_commit)
        env = make_env(cfg, frozen, writer, video_logger=logger if cfg.video else None,
                       video_tag=f"{arm}_episode")
    actor = ChunkExecutionActor(policy, cfg.execute)
    successes: list[bool] = []

    def on_episode(rec: EpisodeRecord) -> None:
        successes.append(rec.success)
        if csv_writer is not None:
            csv_writer(rec)
        if logger is not None:
            step = rec.episode
            logger.log_scalar(f"{arm}/success", float(rec.success), step=step)
            logger.log_scalar(f"{arm}/cumulative_success", sum(successes) / len(successes), step=step)
            logger.log_scalar(f"{arm}/max_stage", float(rec.max_stage), step=step)
            logger.log_scalar(f"{arm}/memory_size", float(rec.memory_size), step=step)
            logger.log_scalar(f"{arm}/prior_fraction", rec.prior_fraction, step=step)
            logger.log_scalar(f"{arm}/mean_t0", rec.mean_t0, step=step)
            logger.log_scalar(f"{arm}/latency_ms", 1e3 * rec.latency_s, step=step)
        if bar is not None:
            bar.update()
            bar.set_postfix({arm: f"{sum(successes) / len(successes):.2f}",
                             "memory": rec.memory_size})

    start = time.perf_counter()
    records = collect_episodes(
        env, actor, episodes_per_env=episodes_per_env(cfg.episodes, num_envs), arm=arm,
        seed=cfg.seed, commits=commits, on_episode=on_episode,
    )
    info["wall_s"] = time.perf_counter() - start
    if arm != "base":
        info["memory"] = memory.stats()
    env.close()
    return records, info


def summarize(records: dict[str, list[EpisodeRecord]], seed: int = 0) -> dict[str, Any]:
    """Success with bootstrap CIs per arm, and the paired RtS - base difference."""
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, Any] = {}
    for arm, recs in records.items():
        succ = torch.tensor([float(r.success) for r in recs])
        est = bootstrap_estimate(succ, statistic="mean", generator=gen)
        out[arm] = {
            "episodes": len(recs),
            "success_rate": float(est["estimate"]),
            "success_ci": [float(est["ci_low"]), float(est["ci_high"])],
            "mean_max_stage": sum(r.max_stage for r in recs) / len(recs),
            "latency_ms": 1e3 * sum(r.latency_s for r in recs) / len(recs),
            "prior_fraction": sum(r.prior_fraction for r in recs) / len(recs),
            "mean_t0": sum(r.mean_t0 for r in recs) / len(recs),
        }
    if "base" in records and "rts" in records:
        pair_b = {(r.env, r.env_episode): r for r in records["base"]}
        pairs = [(r, pair_b[(r.env, r.env_episode)]) for r in records["rts"]
                 if (r.env, r.env_episode) in pair_b]
        rts = torch.tensor([float(a.success) for a, _ in pairs])
        base = torch.tensor([float(b.success) for _, b in pairs])
        cmp = paired_comparison(rts, base, generator=gen)
        out["paired"] = {
            "pairs": len(pairs),
            "difference": float(cmp["estimate"]),
            "ci": [float(cmp["ci_low"]), float(cmp["ci_high"])],
            "probability_of_improvement": float(cmp["probability_of_improvement"]),
            "same_initial_states": all(a.initial_state == b.initial_state for a, b in pairs),
        }
        out["latency_ratio"] = out["rts"]["latency_ms"] / out["base"]["latency_ms"]
    return out


def summary_table(summary: dict[str, Any]) -> str:
    rows = []
    for arm in ARMS:
        if arm in summary:
            s = summary[arm]
            lo, hi = s["success_ci"]
            rows.append((f"{arm} success", f"{s['success_rate']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]"
                         f"  ({s['episodes']} episodes)"))
    if "paired" in summary:
        p = summary["paired"]
        lo, hi = p["ci"]
        rows.append(("paired diff (RtS - base)", f"{p['difference']:+.3f}  95% CI [{lo:+.3f}, {hi:+.3f}]"
                     f"  ({p['pairs']} pairs)"))
        rows.append(("P(improvement)", f"{p['probability_of_improvement']:.3f}"))
    for arm in ARMS:
        if arm in summary:
            rows.append((f"{arm} decision latency", f"{summary[arm]['latency_ms']:.1f} ms"))
    if "latency_ratio" in summary:
        rows.append(("latency RtS / base", f"{summary['latency_ratio']:.2f}x"))
    if "rts" in summary:
        rows.append(("RtS decisions with a prior", f"{summary['rts']['prior_fraction']:.3f}"))
        rows.append(("RtS mean t0", f"{summary['rts']['mean_t0']:.3f}"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


def plot_cumulative_success(records: dict[str, list[EpisodeRecord]], path: Path, title: str = "") -> None:
    """Cumulative success rate vs episode index, one line per arm (the paper's Fig. 1 style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    labels = {"base": "frozen base", "rts": "Retrieve-then-Steer"}
    for arm, recs in records.items():
        succ = torch.tensor([float(r.success) for r in recs])
        cum = succ.cumsum(0) / torch.arange(1, len(recs) + 1)
        ax.plot(range(1, len(recs) + 1), cum.tolist(), label=labels.get(arm, arm))
    ax.set_xlabel("episode")
    ax.set_ylabel("cumulative success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_deployment(cfg: DeployConfig) -> dict[str, Any]:
    """Runs every arm of ``cfg`` and writes ``results.json``, ``episodes.csv`` and the plot."""
    from tqdm import tqdm

    from rts_torchrl.policies import ReferenceVLA, parameter_hash

    validate_config(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frozen = ReferenceVLA.load(str(_resolve_checkpoint(cfg.checkpoint)))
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
    csv_path = out / "episodes.csv"
    columns = [f.name for f in fields(EpisodeRecord) if f.name != "initial_state"]
    records: dict[str, list[EpisodeRecord]] = {}
    infos: dict[str, Any] = {}
    with open(csv_path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()

        def write_row(rec: EpisodeRecord) -> None:
            writer.writerow(rec.row())
            fh.flush()

        for arm in cfg.arms:
            records[arm], infos[arm] = run_arm(cfg, frozen, arm, bar=bar, logger=logger,
                                               csv_writer=write_row)
    bar.close()
    summary = summarize(records, seed=cfg.seed)
    result = {
        "config": _jsonable(cfg),
        "shift": resolve_shift(cfg.env),
        "summary": summary,
        "arms": infos,
        "policy_unchanged": parameter_hash(frozen) == frozen_hash,
    }
    (out / "results.json").write_text(json.dumps(result, indent=2))
    plot_cumulative_success(records, out / "cumulative_success.png",
                            title=f"{cfg.env.task}, shift {resolve_shift(cfg.env)}")
    result["records"] = records
    return result


def _jsonable(cfg) -> Any:
    from dataclasses import asdict

    return json.loads(json.dumps(asdict(cfg), default=str))
