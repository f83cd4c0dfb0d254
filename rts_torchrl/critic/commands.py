"""The critic's commands as plain functions of one validated config each.

``rts train-critic`` / ``rts eval-critic`` / ``rts critic-failures`` build
:class:`TrainCriticConfig` / :class:`EvalCriticConfig` / :class:`CriticFailuresConfig` from
``key=value`` overrides and call :func:`run_train_critic` / :func:`run_eval_critic` /
:func:`run_critic_failures`, which return a plain dict (the CLI prints it). Nothing here
parses arguments or exits: bad values raise ``ValueError`` naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rts_torchrl._io import atomic_write_json
from rts_torchrl.critic.training import TrainCriticConfig, train_progress_critic

__all__ = [
    "TrainCriticConfig",
    "EvalCriticConfig",
    "CriticFailuresConfig",
    "run_train_critic",
    "run_eval_critic",
    "run_critic_failures",
]


def _check_min(owner: str, name: str, value, low) -> None:
    if value < low:
        raise ValueError(f"{owner}.{name} must be >= {low}, got {value!r}.")


@dataclass
class EvalCriticConfig:
    """``rts eval-critic``: the critic as a success discriminator on recorded rollouts.

    When ``rollouts`` holds no recording yet, ``policy`` (a frozen-policy checkpoint) is run
    on seeds ``seed .. seed + episodes - 1`` (with ``shift``, anything
    :func:`~rts_torchrl.envs.resolve_shift` takes, for ``task``) to record one there first.

    Examples:
        >>> EvalCriticConfig(rollouts="outputs/critic_rollouts/nominal").interval
        1
        >>> EvalCriticConfig(rollouts="r", eta=1.5)
        Traceback (most recent call last):
        ...
        ValueError: EvalCriticConfig.eta must be in (0, 1], got 1.5.
    """

    critic: str = "checkpoints/transfer_cube_critic.pt"
    rollouts: str = ""
    policy: str | None = None
    task: str = "transfer_cube"
    seed: int = 20_000
    episodes: int = 50
    shift: Any = "none"
    interval: int = 1
    eta: float = 0.95
    out: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        from rts_torchrl.envs import resolve_shift

        owner = "EvalCriticConfig"
        if not self.rollouts:
            raise ValueError(f"{owner}.rollouts must name the recording directory, got ''.")
        if not self.critic:
            raise ValueError(f"{owner}.critic must name the critic checkpoint, got ''.")
        _check_min(owner, "episodes", int(self.episodes), 1)
        _check_min(owner, "interval", int(self.interval), 1)
        if not 0.0 < float(self.eta) <= 1.0:
            raise ValueError(f"{owner}.eta must be in (0, 1], got {self.eta!r}.")
        try:
            resolve_shift(self.task, self.shift)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{owner}.shift / task: {err}") from None


@dataclass
class CriticFailuresConfig:
    """``rts critic-failures``: record scripted failure episodes (the critic's counter-examples,
    see :func:`~rts_torchrl.critic.data.record_failure_demos`).

    Examples:
        >>> CriticFailuresConfig(out="demos/failures").episodes
        40
        >>> CriticFailuresConfig(out="")
        Traceback (most recent call last):
        ...
        ValueError: CriticFailuresConfig.out must name the dataset directory, got ''.
    """

    out: str = ""
    episodes: int = 40
    seed: int = 1000
    max_steps: int = 330
    wander: bool = False
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        owner = "CriticFailuresConfig"
        if not self.out:
            raise ValueError(f"{owner}.out must name the dataset directory, got ''.")
        _check_min(owner, "episodes", int(self.episodes), 1)
        _check_min(owner, "max_steps", int(self.max_steps), 1)


def run_train_critic(cfg: TrainCriticConfig, *, progress: bool = True) -> dict[str, Any]:
    """``rts train-critic``: :func:`~rts_torchrl.critic.training.train_progress_critic`.

    Returns:
        the training summary (also written beside the checkpoint, ``cfg.out`` with ``.json``).
    """
    if not isinstance(cfg, TrainCriticConfig):
        raise TypeError(f"run_train_critic: expected a TrainCriticConfig, got {type(cfg).__name__}.")
    return train_progress_critic(cfg, progress=progress)


def run_eval_critic(cfg: EvalCriticConfig) -> dict[str, Any]:
    """``rts eval-critic``: scores every recorded episode with the critic and compares the
    accepted ones (``P >= eta``) with the true success labels.

    A missing recording is made first with
    :func:`~rts_torchrl.critic.evaluation.record_rollouts`.

    Returns:
        ``{"metrics", "score", "success", "interval", "eta", "critic", "rollouts"}``, also
        written to ``cfg.out`` (JSON) when given.

    Raises:
        ValueError: no recording in ``cfg.rollouts`` and no ``cfg.policy`` to make one, or a
            malformed recording / checkpoint.
    """
    from rts_torchrl.critic.evaluation import (
        discriminator_metrics,
        discriminator_scores,
        load_rollouts,
        record_rollouts,
    )
    from rts_torchrl.critic.model import PairwiseProgressCritic
    from rts_torchrl.critic.progress import CriticProgress

    if not isinstance(cfg, EvalCriticConfig):
        raise TypeError(f"run_eval_critic: expected an EvalCriticConfig, got {type(cfg).__name__}.")
    rollouts = Path(cfg.rollouts)
    if not (rollouts / "rollouts.pt").exists() and not rollouts.is_file():
        if cfg.policy is None:
            raise ValueError(
                f"EvalCriticConfig.rollouts: {rollouts} holds no recording; pass policy=CHECKPOINT "
                "to record held-out rollouts of the frozen policy there first."
            )
        critic = PairwiseProgressCritic.load(cfg.critic)
        record_rollouts(cfg.policy, rollouts, seed=cfg.seed, episodes=cfg.episodes,
                        task=cfg.task, cameras=critic.config.cameras, shift=cfg.shift,
                        progress=cfg.progress)
    estimator = CriticProgress.from_checkpoint(cfg.critic)
    record = load_rollouts(rollouts)
    res = discriminator_scores(record, estimator, interval=cfg.interval, eta=cfg.eta)
    result = {"metrics": discriminator_metrics(res["accepted"], res["success"]),
              "score": res["score"].tolist(), "success": res["success"].tolist(),
              "interval": cfg.interval, "eta": cfg.eta, "critic": cfg.critic,
              "rollouts": str(rollouts)}
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.out, result)
    return result


def run_critic_failures(cfg: CriticFailuresConfig) -> dict[str, Any]:
    """``rts critic-failures``: records the scripted failure episodes.

    Returns:
        the dataset's manifest.

    Raises:
        FileExistsError: ``cfg.out`` holds a dataset and ``cfg.overwrite`` is false.
    """
    from rts_torchrl.critic.data import record_failure_demos

    if not isinstance(cfg, CriticFailuresConfig):
        raise TypeError(f"run_critic_failures: expected a CriticFailuresConfig, got {type(cfg).__name__}.")
    return record_failure_demos(cfg.out, cfg.episodes, seed=cfg.seed, max_steps=cfg.max_steps,
                                wander=cfg.wander, overwrite=cfg.overwrite, progress=cfg.progress)
