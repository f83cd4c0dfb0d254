"""The schema of ``rts deploy`` / ``rts ablate`` / ``rts evaluate``: dataclasses validated on
construction.

These dataclasses are the only place the defaults are written: the CLI registers them with
Hydra's ConfigStore (``configs/deploy.yaml`` holds only the defaults list that picks the
``sampler`` and ``memory`` groups), and building one from Python or from a Hydra composition
runs the same ``__post_init__`` checks, so a bad name or value fails before anything runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = [
    "ARMS",
    "ESTIMATORS",
    "LOGGERS",
    "EnvConfig",
    "MemoryConfig",
    "RtSConfig",
    "GuardConfig",
    "VideoConfig",
    "LatencyConfig",
    "DeployConfig",
    "AblateConfig",
    "EvaluateConfig",
    "MAX_SEED",
    "SHIPPED_CHECKPOINTS",
    "IN_MEMORY_POLICY",
    "default_checkpoint",
    "resolve_checkpoint",
    "checkpoint_config",
    "check_execute",
    "check_seed",
    "check_output_path",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
#: what an arm may be: the frozen base sampler, or a steered policy
ARMS = ("base", "rts")
#: progress estimators a memory config may name
ESTIMATORS = ("stage", "success", "critic")
#: confidence rules ``rts.confidence`` may name
CONFIDENCE_RULES = ("evidence", "paper")
#: TorchRL loggers ``rts deploy`` can write through ('' = none)
LOGGERS = ("csv", "tensorboard", "wandb", "")
#: the largest seed a command takes: env batches seed ``seed, seed + 1, ...`` with NumPy,
#: whose seeds end at 2**32 - 1, so this leaves room for the batch and the attempts
MAX_SEED = 2**31 - 1
#: the reference policy shipped for each task (docs/policy.md): what ``checkpoint`` means
#: when a command leaves it out
SHIPPED_CHECKPOINTS = {"transfer_cube": "checkpoints/transfer_cube_ee_flow.pt",
                       "insertion": "checkpoints/insertion_ee_flow.pt"}
#: the ``checkpoint`` of a config whose policy is handed over as a module
#: (:func:`~rts_torchrl.deploy.evaluate.evaluate_policy`): no file is read or checked
IN_MEMORY_POLICY = "<in-memory policy>"


def _fail(owner: str, message: str) -> None:
    raise ValueError(f"{owner}: {message}")


def _check_range(owner: str, name: str, value, low=None, high=None, *, optional=False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(owner, f"{name} must be a number, got {value!r}.")
    if not math.isfinite(value):
        _fail(owner, f"{name} must be a finite number, got {value!r}.")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"in [{low}, {high}]" if low is not None and high is not None else (
            f">= {low}" if low is not None else f"<= {high}")
        _fail(owner, f"{name} must be {bounds}, got {value!r}.")


def _check_positive(owner: str, name: str, value, *, optional=False) -> None:
    if value is None and optional:
        return
    _check_range(owner, name, value)
    if not value > 0:
        _fail(owner, f"{name} must be > 0{' or null' if optional else ''}, got {value!r}.")


def check_seed(owner: str, name: str, value) -> None:
    """Raises a ``ValueError`` unless ``value`` is an integer seed in ``[0, MAX_SEED]``.

    Examples:
        >>> check_seed("rts deploy", "seed", 7)
        >>> check_seed("rts deploy", "seed", -1)
        Traceback (most recent call last):
        ...
        ValueError: rts deploy: seed must be an integer in [0, 2147483647], got -1.
    """
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        _fail(owner, f"{name} must be an integer in [0, {MAX_SEED}], got {value!r}.")


def check_output_path(owner: str, name: str, path, *, kind: str = "dir") -> None:
    """Raises a ``ValueError`` when nothing could be written at ``path``.

    ``path`` must be non-empty, no existing parent of it may be a file, and an existing
    ``path`` must be a directory (``kind="dir"``) or not a directory (``kind="file"``).
    Nothing is created.

    Examples:
        >>> check_output_path("rts deploy", "out_dir", "outputs/deploy")
        >>> check_output_path("rts deploy", "out_dir", "")
        Traceback (most recent call last):
        ...
        ValueError: rts deploy: out_dir must name a directory, got ''.
    """
    if kind not in ("dir", "file"):
        raise ValueError(f"check_output_path: kind must be 'dir' or 'file', got {kind!r}.")
    what = "a directory" if kind == "dir" else "a file"
    if path is None or not str(path).strip():
        _fail(owner, f"{name} must name {what}, got {path!r}.")
    out = Path(path)
    if out.exists():
        if kind == "dir" and not out.is_dir():
            _fail(owner, f"{name} {str(path)!r} lies under {str(out)!r}, which is a file; "
                         "pass a directory.")
        if kind == "file" and out.is_dir():
            _fail(owner, f"{name} {str(path)!r} is a directory; pass a file name.")
        return
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                _fail(owner, f"{name} {str(path)!r} lies under {str(parent)!r}, which is a file.")
            break


_CHECKPOINTS: dict[tuple, dict] = {}


def checkpoint_config(path, owner: str, *, name: str = "checkpoint",
                      fmt: str = "rts_torchrl.ReferenceVLA/1") -> dict[str, Any]:
    """The ``config`` entry of the weights-only checkpoint at ``path``, read without
    building the module (``torch.load(weights_only=True, mmap=True)``: no pickle, no copy of
    the weights); cached per file version.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is a directory, not weights-only loadable, or not a ``fmt``
            checkpoint with a ``config`` mapping.
    """
    p = resolve_checkpoint(str(path))
    if not p.exists():
        raise FileNotFoundError(f"{owner}: {name} {path} not found.")
    if p.is_dir():
        _fail(owner, f"{name} {str(path)!r} is a directory, not a checkpoint file.")
    stat = p.stat()
    key = (str(p.resolve()), stat.st_mtime_ns, stat.st_size, fmt)
    if key not in _CHECKPOINTS:
        import torch

        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
        except Exception as err:  # any unreadable file: one line, naming it
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            _fail(owner, f"{name} {str(path)!r} is not a loadable weights-only checkpoint "
                         f"({type(err).__name__}: {first[:160]}).")
        if not isinstance(ckpt, dict) or ckpt.get("format") != fmt or not isinstance(
                ckpt.get("config"), dict):
            _fail(owner, f"{name} {str(path)!r} is not a {fmt} checkpoint.")
        _CHECKPOINTS[key] = dict(ckpt["config"])
    return dict(_CHECKPOINTS[key])


def check_execute(owner: str, execute: int, chunk, source: str) -> None:
    """``execute`` chunk actions per decision fit a chunk of ``chunk`` (``None``: unknown) of
    the policy ``source`` names."""
    if isinstance(chunk, int) and not isinstance(chunk, bool) and execute > chunk:
        _fail(owner, f"execute={execute} exceeds the chunk size {chunk} of {source}; "
                     f"pass execute=1..{chunk}.")


def _check_checkpoint(owner: str, execute: int, checkpoint: str, task: str | None = None) -> None:
    """``execute`` fits the checkpoint's chunk, and a ReferenceVLA checkpoint that knows its
    instructions knows ``task``'s (a policy of another task fails at its first decision)."""
    from rts_torchrl.policies.loading import policy_chunk_size

    path = resolve_checkpoint(str(checkpoint))
    if path.is_dir():  # a LeRobot pretrained-policy directory
        chunk = policy_chunk_size(path)
        if chunk is None:
            _fail(owner, f"checkpoint {str(checkpoint)!r} is a directory without a LeRobot "
                         "config.json (horizon); pass a ReferenceVLA checkpoint file or a "
                         "LeRobot pretrained-policy directory.")
    else:
        config = checkpoint_config(checkpoint, owner)
        chunk = config.get("chunk_size")
        known = list(config.get("instructions") or ())
        if task is not None and known:
            from rts_torchrl.envs.tasks import get_task

            instruction = get_task(task).instruction
            if instruction not in known:
                shipped = SHIPPED_CHECKPOINTS.get(task)
                _fail(owner, f"checkpoint {str(checkpoint)!r} was trained for {known}, not for "
                             f"task {task!r} ({instruction!r}); pass a policy of that task"
                             + (f", e.g. checkpoint={shipped}." if shipped else "."))
    check_execute(owner, execute, chunk, str(checkpoint))


def default_checkpoint(owner: str, task: str, action_mode: str) -> str:
    """The shipped reference policy of ``task`` (a command that names no ``checkpoint``).

    Examples:
        >>> default_checkpoint("rts deploy", "insertion", "ee")
        'checkpoints/insertion_ee_flow.pt'
        >>> default_checkpoint("rts deploy", "insertion", "joint")
        Traceback (most recent call last):
        ...
        ValueError: rts deploy: no policy is shipped for task 'insertion' in action mode 'joint' (the shipped ones act in 'ee'); pass checkpoint=<your checkpoint>.
    """
    if task not in SHIPPED_CHECKPOINTS:
        _fail(owner, f"no policy is shipped for task {task!r} (shipped: {sorted(SHIPPED_CHECKPOINTS)}); "
                     "pass checkpoint=<your checkpoint>.")
    if action_mode != "ee":
        _fail(owner, f"no policy is shipped for task {task!r} in action mode {action_mode!r} "
                     "(the shipped ones act in 'ee'); pass checkpoint=<your checkpoint>.")
    return SHIPPED_CHECKPOINTS[task]


def resolve_checkpoint(path: str) -> Path:
    """``path`` as given when it exists (or is absolute), else relative to the repository."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    in_repo = REPO_ROOT / p
    return in_repo if in_repo.exists() else p


@dataclass
class EnvConfig:
    """The deployment environment.

    Attributes:
        task: a task of the registry (:data:`rts_torchrl.envs.TASKS`).
        action_mode: ``"ee"`` or ``"joint"``.
        shift: ``"default"`` (the task's default deployment shift), ``"none"`` or a mapping
            name -> magnitude such as ``{layout: 0.3}``.
        shift_seed: seed of the shift's random parts (e.g. the narrowed layout region).
        max_steps: control steps per episode.
        num_envs: environments of the batch; ``parallel`` runs them in ParallelEnv workers.
    """

    task: str = "transfer_cube"
    action_mode: str = "ee"
    shift: Any = "default"
    shift_seed: int = 0
    max_steps: int = 400
    num_envs: int = 1
    parallel: bool = False

    def __post_init__(self) -> None:
        from rts_torchrl.envs import get_task, resolve_shift

        owner = "env"
        get_task(self.task).check_action_mode(self.action_mode)  # both list the valid names
        resolve_shift(self.task, self.shift)  # raises listing the valid shifts
        _check_range(owner, "max_steps", self.max_steps, 1)
        _check_range(owner, "num_envs", self.num_envs, 1)
        check_seed(owner, "shift_seed", self.shift_seed)

    def resolved_shift(self) -> dict[str, float] | None:
        """The shift mapping (``"default"`` resolved by the task registry), or ``None``."""
        from rts_torchrl.envs import resolve_shift

        return resolve_shift(self.task, self.shift)


@dataclass
class MemoryConfig:
    """How the success memory is built (the ``memory`` config group holds variants).

    Attributes:
        capacity: entries kept (FIFO eviction); ``None`` is unlimited.
        interval: progress evaluation interval Delta, in decision steps.
        eta: completion threshold on the 0..1 score P.
        verify / truncate: keep only episodes with P >= eta / only their prefix up to the
            progress peak.
        estimator: ``stage`` (env stage signal), ``success`` (env success label) or
            ``critic`` (the learned progress critic at ``critic``).
        dir: persist (and continue) the memory in this directory.
        index: ``auto`` answers retrieval from an approximate (faiss IVF) index once the
            memory holds ``index_min_size`` entries, exactly below; ``exact`` always scans.
        index_min_size / index_nprobe: where the index takes over; IVF cells scanned per
            query.
        key_dim: size of a compact retrieval key (a fixed random projection of the pooled
            key, seeded by ``key_seed``); ``None`` keeps the full key.
        float16_search: the exact search of a large memory first scans a float16 copy of the
            keys and reranks in float32 (the same candidates to float rounding, half the bytes
            read; :class:`~rts_torchrl.memory.Float16KeyCodes`); ``false`` always scans
            float32.
    """

    capacity: int | None = None
    interval: int = 1
    eta: float = 0.95
    verify: bool = True
    truncate: bool = True
    estimator: str = "stage"
    critic: str | None = None
    dir: str | None = None
    index: str = "auto"
    index_min_size: int = 100_000
    index_nprobe: int = 32
    key_dim: int | None = None
    key_seed: int = 0
    float16_search: bool = True

    def __post_init__(self) -> None:
        owner = "memory"
        if not isinstance(self.float16_search, bool):
            _fail(owner, f"float16_search must be true or false, got {self.float16_search!r}.")
        if self.index not in ("auto", "exact"):
            _fail(owner, f"index must be 'auto' or 'exact', got {self.index!r}.")
        _check_range(owner, "index_min_size", self.index_min_size, 0)
        _check_range(owner, "index_nprobe", self.index_nprobe, 1)
        _check_range(owner, "key_dim", self.key_dim, 1, optional=True)
        _check_range(owner, "capacity", self.capacity, 0, optional=True)
        _check_range(owner, "interval", self.interval, 1)
        _check_range(owner, "eta", self.eta, 0.0, 1.0)
        if self.estimator not in ESTIMATORS:
            _fail(owner, f"unknown estimator {self.estimator!r}; valid: {list(ESTIMATORS)}.")
        if self.estimator == "critic":
            if not self.critic:
                _fail(owner, "estimator=critic needs memory.critic=<checkpoint>.")
            checkpoint_config(self.critic, owner, name="critic checkpoint",
                              fmt="rts_torchrl.PairwiseProgressCritic/1")
        if self.dir is not None:
            if Path(self.dir).exists() and not Path(self.dir).is_dir():
                _fail(owner, f"dir {self.dir!r} exists and is not a directory.")
            check_output_path(owner, "dir", self.dir)


@dataclass
class GuardConfig:
    """The guard against harm and lock-in (:class:`~rts_torchrl.envs.SteeringGuard`).

    Attributes:
        enabled: run the guard (``false`` for the paper's ablations).
        explore: share of unsteered (exploration) episodes while steering.
        backoff_share: share of steered probe episodes while backed off.
        min_episodes: episodes of each kind before the sequential test.
        backoff_at / resume_at: back off when P(steered worse than unsteered) exceeds
            ``backoff_at``; steer again when it falls below ``resume_at``.
    """

    enabled: bool = True
    explore: float = 0.1
    backoff_share: float = 0.2
    min_episodes: int = 4
    backoff_at: float = 0.9
    resume_at: float = 0.5

    def __post_init__(self) -> None:
        owner = "guard"
        for name in ("explore", "backoff_share", "backoff_at", "resume_at"):
            _check_range(owner, name, getattr(self, name), 0.0, 1.0)
        _check_range(owner, "min_episodes", self.min_episodes, 1)
        if self.resume_at > self.backoff_at:
            _fail(owner, f"resume_at ({self.resume_at}) must not exceed backoff_at ({self.backoff_at}).")


@dataclass
class RtSConfig:
    """Retrieval, filtering, aggregation and guidance settings (the paper's symbols).

    Attributes:
        k: retrieval size K. tau: aggregation temperature. use_dtw / kappa: the DTW
            consistency filter and its MAD multiplier.
        t_min, alpha, beta, gamma: the confidence schedule; ``fixed_t0`` a constant t0.
        gamma_sim: a fixed similarity gate; ``None`` calibrates it online from the memory
            (``gate_quantile``, every ``recalibrate_every`` accepted episodes).
        s_scale: a fixed similarity scale; ``None`` calibrates it.
        confidence: ``"evidence"`` (:class:`~rts_torchrl.modules.EvidenceGuidance`: strength
            from the distinct successful episodes behind the prior — none below
            ``min_episodes``, full from ``full_episodes`` — times the candidates' agreement,
            full below a spread of ``spread_low``, none above ``spread_high``) or ``"paper"``
            (the paper's rule alone, for its ablations).
        policy_agreement: keep only priors close to the frozen policy's own mean action
            (:class:`~rts_torchrl.modules.PolicyAgreementGate`, flow and DDIM samplers): full strength
            up to an RMS distance of ``agreement_low``, none from ``agreement_high``
            (normalised action space), and only where steering saves an Euler step.
            ``false`` for the paper's pipeline. ``agreement_filter`` also drops each
            retrieved candidate farther than ``agreement_high`` from that mean action before
            DTW and aggregation (:class:`~rts_torchrl.modules.PolicyAgreementFilter`).
            ``agreement_scale``: ``"fixed"`` (``agreement_low`` / ``agreement_high``, the
            shipped flow policy's measured scale) or ``"online"`` (``agreement_low`` becomes
            the median distance of the policy's own unsteered chunks from its mean action
            over the deployment's first decisions and on, ``agreement_high`` keeps its ratio
            to it; no prior before 20 decisions). ``online`` opens the gate for policies
            with a wider spread (the diffusion ones here) but is stricter than ``fixed`` on
            the shipped flow policy (docs/guide.md), so it is not the default.
        same_task: retrieve only the entries of ``env.task`` (a memory that several tasks
            write to, e.g. a fleet's with ``scope=task``); ``false`` retrieves from every
            entry.
        background_search: run the memory search on a background thread during the frozen
            policy's first network evaluation (with ``policy_agreement`` or
            ``agreement_filter``; without ``agreement_filter`` the whole prior goes with it:
            retrieval, DTW, guidance, aggregation): ``null`` where it pays (the cores hold
            twice torch's threads, e.g. ``OMP_NUM_THREADS=1`` on two, and the memory is
            large), ``true`` always, ``false`` never. Where the search runs changes no
            candidate and no chunk, only the latency.
        base_steps_during_search: while that background search runs, take the base
            sampler's Euler steps from the noise (flow policies, the prior-guided flow
            sampler, a memory that searches its approximate index), kept by a decision that
            ends without a prior and dropped by one that steers; ``false`` waits for the
            search. No chunk changes, only the latency.
    """

    k: int = 10
    tau: float = 0.05
    use_dtw: bool = True
    kappa: float = 2.0
    t_min: float = 0.3
    alpha: float = 1.0
    beta: float = 0.05
    gamma: float = 2.0
    fixed_t0: float | None = None
    gamma_sim: float | None = None
    s_scale: float | None = None
    gate_quantile: float = 0.25
    recalibrate_every: int = 5
    confidence: str = "evidence"
    min_episodes: int = 3
    full_episodes: int = 6
    spread_low: float = 0.15
    spread_high: float = 0.25
    policy_agreement: bool = True
    agreement_low: float = 0.15
    agreement_high: float = 0.30
    agreement_filter: bool = False
    agreement_scale: str = "fixed"
    same_task: bool = False
    background_search: bool | None = None
    base_steps_during_search: bool = True

    def __post_init__(self) -> None:
        owner = "rts"
        if self.background_search is not None and not isinstance(self.background_search, bool):
            _fail(owner, f"background_search must be true, false or null, got "
                         f"{self.background_search!r}.")
        if not isinstance(self.base_steps_during_search, bool):
            _fail(owner, f"base_steps_during_search must be true or false, got "
                         f"{self.base_steps_during_search!r}.")
        if self.confidence not in CONFIDENCE_RULES:
            _fail(owner, f"confidence must be one of {list(CONFIDENCE_RULES)}, got {self.confidence!r}.")
        _check_range(owner, "min_episodes", self.min_episodes, 1)
        if self.full_episodes < self.min_episodes:
            _fail(owner, f"full_episodes ({self.full_episodes}) must be >= min_episodes "
                         f"({self.min_episodes}).")
        if not 0 <= self.spread_low < self.spread_high:
            _fail(owner, f"need 0 <= spread_low < spread_high, got {self.spread_low} and "
                         f"{self.spread_high}.")
        if self.agreement_scale not in ("fixed", "online"):
            _fail(owner, f"agreement_scale must be 'fixed' or 'online', got {self.agreement_scale!r}.")
        if not 0 <= self.agreement_low < self.agreement_high:
            _fail(owner, f"need 0 <= agreement_low < agreement_high, got {self.agreement_low} "
                         f"and {self.agreement_high}.")

        _check_range(owner, "k", self.k, 1)
        _check_positive(owner, "tau", self.tau)
        _check_range(owner, "kappa", self.kappa, 0.0)
        _check_range(owner, "t_min", self.t_min, 0.0, 1.0)
        _check_range(owner, "alpha", self.alpha)
        _check_range(owner, "beta", self.beta)
        _check_range(owner, "gamma", self.gamma)
        _check_range(owner, "fixed_t0", self.fixed_t0, 0.0, 1.0, optional=True)
        _check_range(owner, "gamma_sim", self.gamma_sim, -1.0, 1.0, optional=True)
        _check_positive(owner, "s_scale", self.s_scale, optional=True)
        _check_range(owner, "gate_quantile", self.gate_quantile, 0.0, 1.0)
        _check_range(owner, "recalibrate_every", self.recalibrate_every, 1)


@dataclass
class VideoConfig:
    """MP4 videos of chosen episodes of ``rts deploy`` (:class:`~rts_torchrl.envs.EpisodeVideo`
    on each arm's env, frames at the control rate), written under ``out_dir/videos``.

    Attributes:
        episodes: pairing indices (the episode's ordinal in its environment, ``env_episode``
            of ``episodes.csv``) recorded in every arm; negative indices count from the end
            (``[0, 10, -1]``: the first, the 11th and the last). Empty (the default): no videos.
        camera: the camera filmed (any of :data:`rts_torchrl.envs.CAMERAS`).
        size: ``[H, W]`` of the video frames.
        side_by_side: also write, per recorded episode, one MP4 with the base arm and the
            RtS arm of the same initial state next to each other (each decision's ``t0`` and
            whether it was steered burned into the RtS half).

    Examples:
        >>> VideoConfig(episodes=[0, -1]).camera
        'angle'
        >>> VideoConfig(camera="fisheye")
        Traceback (most recent call last):
        ...
        ValueError: video: unknown camera 'fisheye'; valid cameras: ['top', 'left_wrist', 'right_wrist', 'angle', 'front_close'].
    """

    episodes: list[int] = field(default_factory=list)
    camera: str = "angle"
    size: list[int] = field(default_factory=lambda: [240, 320])
    side_by_side: bool = True

    def __post_init__(self) -> None:
        from rts_torchrl.envs import CAMERAS

        owner = "video"
        self.episodes, self.size = list(self.episodes), list(self.size)
        for k in self.episodes:
            if isinstance(k, bool) or not isinstance(k, int):
                _fail(owner, f"episodes must be integers (negative: from the end), got {self.episodes!r}.")
        if self.camera not in CAMERAS:
            _fail(owner, f"unknown camera {self.camera!r}; valid cameras: {list(CAMERAS)}.")
        if len(self.size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 8
                                      for v in self.size):
            _fail(owner, f"size must be [H, W] with both >= 8, got {self.size!r}.")


@dataclass
class LatencyConfig:
    """The comparable decision latency of ``rts deploy``
    (:func:`~rts_torchrl.deploy.latency.measure_arm_latency`).

    The arms run one after the other, so their in-episode latencies are taken under
    different machine load. After the RtS arm's last episode, ``decisions`` of its decisions
    (a uniform sample over the deployment) are replayed through the frozen base sampler and
    the RtS policy with its final memory, interleaved call by call in one process; the
    median paired ratio RtS / base is ``summary.latency_ratio`` and ``results.json`` →
    ``latency`` says how it was measured.

    Attributes:
        decisions: decisions replayed; ``0`` turns the replay off (then only the in-episode
            latencies are reported, marked as not comparable).
        repeats: timed calls per replayed decision and path (the median is kept).

    Examples:
        >>> LatencyConfig().decisions, LatencyConfig(decisions=0).decisions
        (20, 0)
        >>> LatencyConfig(decisions=-1)
        Traceback (most recent call last):
        ...
        ValueError: latency: decisions must be an integer >= 0 (0 turns the replay off), got -1.
    """

    decisions: int = 20
    repeats: int = 3

    def __post_init__(self) -> None:
        owner = "latency"
        if isinstance(self.decisions, bool) or not isinstance(self.decisions, int) or \
                self.decisions < 0:
            _fail(owner, "decisions must be an integer >= 0 (0 turns the replay off), got "
                         f"{self.decisions!r}.")
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) or self.repeats < 1:
            _fail(owner, f"repeats must be an integer >= 1, got {self.repeats!r}.")


def _check_sampler(owner: str, name: str | None, what: str = "sampler") -> None:
    from rts_torchrl.modules.samplers import SAMPLERS

    if name is not None and name not in SAMPLERS:
        _fail(owner, f"unknown {what} {name!r}; valid samplers: {sorted(SAMPLERS)}.")


@dataclass
class DeployConfig:
    """Everything ``rts deploy`` runs.

    Examples:
        >>> cfg = DeployConfig(episodes=4)
        >>> cfg.env.task, cfg.env.resolved_shift(), cfg.sampler["name"]
        ('transfer_cube', {'layout': 0.3}, 'prior_guided_flow')
        >>> DeployConfig(episodes=0)
        Traceback (most recent call last):
        ...
        ValueError: rts deploy: episodes must be >= 1, got 0.
    """

    #: the frozen policy; ``None``: the task's shipped one (:data:`SHIPPED_CHECKPOINTS`)
    checkpoint: str | None = None
    episodes: int = 60
    seed: int = 10_000
    execute: int = 10
    arms: list[str] = field(default_factory=lambda: list(ARMS))
    sampler: dict[str, Any] = field(default_factory=lambda: {"name": "prior_guided_flow"})
    base_sampler: str | None = None  #: defaults to the policy kind's base sampler
    env: EnvConfig = field(default_factory=EnvConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    rts: RtSConfig = field(default_factory=RtSConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    logger: str = "csv"
    video: VideoConfig = field(default_factory=VideoConfig)
    #: the comparable latency measurement (:class:`LatencyConfig`; ``latency.decisions=0``: off)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    report: bool = True  #: write ``report.html`` (:func:`~rts_torchrl.deploy.report.write_report`)
    progress: bool = True
    out_dir: str = "outputs/deploy"
    #: each episode's sampler noise from ``(seed, env, episode)`` (``DecisionNoise``): the
    #: arms share random numbers decision by decision, so an unsteered RtS episode is the
    #: base arm's episode; ``false`` draws one stream per arm (before 2026-12)
    paired_noise: bool = True

    _owner = "rts deploy"

    def __post_init__(self) -> None:
        owner = self._owner
        for name, cls in (("env", EnvConfig), ("memory", MemoryConfig), ("rts", RtSConfig),
                          ("guard", GuardConfig), ("video", VideoConfig),
                          ("latency", LatencyConfig)):
            value = getattr(self, name)
            if isinstance(value, Mapping):
                setattr(self, name, _build(cls, value, f"{owner}: {name}"))
        if self.checkpoint is None:
            self.checkpoint = default_checkpoint(owner, self.env.task, self.env.action_mode)
        self.arms = list(self.arms)
        self.sampler = dict(self.sampler)
        _check_range(owner, "episodes", self.episodes, 1)
        _check_range(owner, "execute", self.execute, 1)
        check_seed(owner, "seed", self.seed)
        _check_sampler(owner, self.sampler.get("name"))
        _check_sampler(owner, self.base_sampler, "base_sampler")
        bad = sorted(set(self.arms) - set(ARMS))
        if bad or not self.arms or len(set(self.arms)) != len(self.arms):
            _fail(owner, f"arms must be a non-empty subset of {list(ARMS)} without repeats, "
                         f"got {self.arms}.")
        if self.logger not in LOGGERS:
            _fail(owner, f"logger must be one of {list(LOGGERS)}, got {self.logger!r}.")
        if not isinstance(self.video, VideoConfig):
            _fail(owner, f"video takes settings such as video.episodes=[0,-1], got {self.video!r}.")
        if not isinstance(self.latency, LatencyConfig):
            _fail(owner, "latency takes settings such as latency.decisions=20, got "
                         f"{self.latency!r}.")
        if self.video.episodes:
            from rts_torchrl.envs import resolve_episodes

            n = -(-int(self.episodes) // max(1, int(self.env.num_envs)))  # episodes per env
            resolve_episodes(self.video.episodes, n, f"{owner}: video.episodes")
        if self.checkpoint != IN_MEMORY_POLICY:
            _check_checkpoint(owner, self.execute, self.checkpoint, self.env.task)
        check_output_path(owner, "out_dir", self.out_dir)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]):
        """Builds a config from a plain mapping; unknown settings fail with the valid ones."""
        return _build(cls, raw, cls._owner)


@dataclass
class AblateConfig(DeployConfig):
    """``rts ablate``: the deployment settings every variant starts from, plus the studies.

    Attributes:
        study: studies to run (default: all of :data:`rts_torchrl.deploy.ablation.STUDIES`);
            a grid of :data:`rts_torchrl.deploy.grid.GRIDS` (``shifts``) runs base vs RtS at
            every grid point instead (``variant`` then picks points).
        variant: run only these variants of the studies (default: all).
        seeds: deployment seeds (each a different sequence of layouts).
        name: name of the tables (default: the studies joined by ``_``).
        cached_only: run nothing; tables from the runs already cached under ``out_dir``.
    """

    episodes: int = 40
    out_dir: str = "outputs/ablate"
    study: list[str] = field(default_factory=list)
    variant: list[str] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [10_000, 20_000, 30_000])
    name: str | None = None
    cached_only: bool = False

    _owner = "rts ablate"

    def __post_init__(self) -> None:
        from rts_torchrl.deploy.ablation import STUDIES
        from rts_torchrl.deploy.grid import GRIDS

        super().__post_init__()
        self.study, self.variant, self.seeds = list(self.study), list(self.variant), list(self.seeds)
        owner = self._owner
        if self.video.episodes:
            _fail(owner, "records no videos (video.episodes is for rts deploy); drop "
                         f"video.episodes={self.video.episodes}.")
        valid = sorted({*STUDIES, *GRIDS})
        bad = sorted(set(self.study) - set(valid))
        if bad:
            _fail(owner, f"unknown studies {bad}; valid studies: {valid}.")
        if not self.seeds:
            _fail(owner, "seeds needs at least one seed, e.g. seeds=[10000,20000].")
        for seed in self.seeds:
            check_seed(owner, "each of seeds", seed)
        if len(set(self.seeds)) != len(self.seeds):
            _fail(owner, f"seeds must be distinct, got {self.seeds}.")
        table = {**STUDIES, **GRIDS}
        names = {n for study in (self.study or STUDIES) for n, _ in table[study]}
        unknown = sorted(set(self.variant) - names)
        if unknown:
            _fail(owner, f"unknown variants {unknown} in studies {self.study or sorted(STUDIES)}; "
                         f"valid variants: {sorted(names)}.")
        if self.name is not None and (not self.name or any(c in self.name for c in "/\\\0")
                                      or self.name in (".", "..")):
            _fail(owner, f"name must be a plain file-name part (no '/'), got {self.name!r}.")

    def deploy_config(self) -> dict[str, Any]:
        """The deployment part of this config, as a mapping for :func:`run_ablation`."""
        from dataclasses import asdict

        names = {f.name for f in fields(DeployConfig)}
        return {k: v for k, v in asdict(self).items() if k in names}


@dataclass
class EvaluateConfig:
    """``rts evaluate``: success rate of a checkpoint with its base sampler.

    Episodes run through the same runner and seeding as ``rts deploy``: ``seed=S`` sees the
    initial states of ``rts deploy seed=S``'s base arm.
    """

    #: the policy; ``None``: the task's shipped one (:data:`SHIPPED_CHECKPOINTS`)
    checkpoint: str | None = None
    episodes: int = 50
    seed: int = 10_000
    execute: int = 10
    env: EnvConfig = field(default_factory=lambda: EnvConfig(shift="none"))
    out: str | None = None  #: write the per-episode results as JSON
    progress: bool = True

    def __post_init__(self) -> None:
        owner = "rts evaluate"
        if isinstance(self.env, Mapping):
            self.env = _build(EnvConfig, self.env, f"{owner}: env")
        if self.checkpoint is None:
            self.checkpoint = default_checkpoint(owner, self.env.task, self.env.action_mode)
        _check_range(owner, "episodes", self.episodes, 1)
        _check_range(owner, "execute", self.execute, 1)
        check_seed(owner, "seed", self.seed)
        _check_checkpoint(owner, self.execute, self.checkpoint, self.env.task)
        if self.out is not None:
            check_output_path(owner, "out", self.out, kind="file")


def _build(cls, raw: Mapping[str, Any], owner: str):
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - valid)
    if unknown:
        raise ValueError(f"{owner}: unknown settings {unknown}; valid: {sorted(valid)}.")
    return cls(**dict(raw))
