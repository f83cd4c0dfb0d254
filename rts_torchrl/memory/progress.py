"""Progress estimators and the interval-based progress calibration of an episode.

An estimator turns the signal observed at the evaluation times
:math:`\\mathcal{T}^\\Delta = \\{0, \\Delta, 2\\Delta, \\ldots\\} \\cup \\{T\\}` into the signed
interval changes :math:`c_m \\in [-100, 100]`; :func:`calibrate_episode` accumulates them
(:func:`~rts_torchrl.functional.accumulate_progress`), finds the completion score
:math:`P` and the peak :math:`\\tau^\\star`, and decides acceptance against :math:`\\eta`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict.utils import NestedKey
from torch import Tensor

from rts_torchrl.functional import accumulate_progress, progress_peak

__all__ = [
    "ProgressEstimator",
    "EnvStageProgress",
    "KalmanProgressSmoother",
    "ProgressCalibration",
    "evaluation_steps",
    "calibrate_episode",
]


@runtime_checkable
class ProgressEstimator(Protocol):
    """What the success memory needs from a progress estimator.

    ``signal_key`` is the entry of the environment's tensordict the estimator reads (the
    stage, the success label, a camera frame): :class:`~rts_torchrl.envs.SuccessMemoryWriter`
    reads it there by default. ``deltas(signal)`` receives the signal at the ``M + 1``
    evaluation times (a tensor, or a sequence of frames for a learned critic) and returns the
    ``M`` signed progress changes :math:`c_m = \\Phi(o_{\\tau_{m-1}}, o_{\\tau_m})` on the
    ``[-100, 100]`` scale.

    An estimator may also define ``check_signal(value)``, raising ``ValueError`` for a value
    it cannot score (e.g. a stage outside ``[0, num_stages]``): the memory calls it on every
    recorded signal, so a bad value stops at the door instead of being clamped silently.
    """

    signal_key: NestedKey

    def deltas(self, signal: Any) -> Tensor: ...


class EnvStageProgress:
    """Oracle progress from the environment's stage (or success) signal.

    The stage :math:`s \\in [0, S]` maps to progress :math:`p = 100 s / S`; the interval
    changes are chosen so that the paper's accumulation reproduces :math:`p`:
    :math:`c_m = 100 (p_m - v_{m-1}) / (100 - v_{m-1})`, clamped to ``[-100, 100]`` (so a
    drop larger than the remaining room is only partly followed, e.g. stages 0, 3, 0 of 4
    give 0, 75, 50) and ``0`` once :math:`v_{m-1} = 100`. Score and peak are exact.
    A boolean success signal is a stage signal with ``num_stages=1``
    (``EnvStageProgress(1, signal_key="success")``).

    Args:
        num_stages (int, optional): the stage that means "task complete". Defaults to ``4``
            (the ALOHA tasks' reward scale).

    Keyword Args:
        signal_key (NestedKey, optional): the environment entry holding the stage (or the
            success label). Defaults to ``"stage"``.

    Examples:
        >>> import torch
        >>> from rts_torchrl.functional import accumulate_progress
        >>> est = EnvStageProgress(num_stages=4)
        >>> c = est.deltas(torch.tensor([0, 1, 3, 4, 2]))
        >>> accumulate_progress(c)
        tensor([  0.,  25.,  75., 100., 100.])
        >>> est.signal_key, EnvStageProgress(1, signal_key="success").signal_key
        ('stage', 'success')
        >>> est.check_signal(torch.tensor(7))
        Traceback (most recent call last):
        ...
        ValueError: EnvStageProgress: stage 7.0 is outside [0, 4] (num_stages=4); ...
    """

    def __init__(self, num_stages: int = 4, *, signal_key: NestedKey = "stage") -> None:
        if num_stages < 1:
            raise ValueError(f"EnvStageProgress: num_stages must be >= 1, got {num_stages}.")
        if not isinstance(signal_key, (str, tuple)) or not signal_key:
            raise TypeError(
                f"EnvStageProgress: signal_key must be a non-empty str or tuple of str, got "
                f"{signal_key!r}."
            )
        self.num_stages = num_stages
        self.signal_key = signal_key

    def check_signal(self, signal: Any) -> None:
        """Raises ``ValueError`` unless every stage in ``signal`` is finite and in ``[0, num_stages]``."""
        stage = torch.as_tensor(signal).detach().to(torch.float64)
        if not torch.isfinite(stage).all():
            raise ValueError("EnvStageProgress: the stage signal contains NaN or Inf.")
        if stage.numel():
            low, high = float(stage.min()), float(stage.max())
            if low < 0 or high > self.num_stages:
                bad = low if low < 0 else high
                raise ValueError(
                    f"EnvStageProgress: stage {bad} is outside [0, {self.num_stages}] (num_stages="
                    f"{self.num_stages}); build the estimator with the task's number of stages."
                )

    def deltas(self, signal: Tensor) -> Tensor:
        stage = torch.as_tensor(signal).to(torch.get_default_dtype())
        if stage.ndim != 1 or stage.numel() < 1:
            raise ValueError(
                f"EnvStageProgress: expected a 1-D stage signal, got shape {tuple(stage.shape)}."
            )
        p = (100.0 * stage / self.num_stages).clamp(0.0, 100.0)
        # Progress "so far" is the running value produced by the accumulation; a drop in
        # stage after completion cannot undo completion (1 - c/100 would be 0 * ...).
        v_prev = torch.zeros(())
        out = []
        for m in range(1, p.numel()):
            room = 100.0 - v_prev
            if room <= 0:
                c = torch.zeros(())
            else:
                c = (100.0 * (p[m] - v_prev) / room).clamp(-100.0, 100.0)
            out.append(c)
            v_prev = v_prev + room * c / 100.0
        return torch.stack(out) if out else p.new_zeros(0)


class KalmanProgressSmoother:
    """Smooths another estimator's accumulated progress with a 1-D constant-velocity Kalman filter.

    Built on :class:`filterpy.kalman.KalmanFilter`: the state is ``(v, dv)``; the measured
    ``v_m`` of the wrapped estimator are filtered and turned back into interval changes.

    Args:
        estimator (ProgressEstimator): the estimator whose output is smoothed.

    Keyword Args:
        measurement_noise (float, optional): variance of a progress reading. Defaults to ``25``.
        process_noise (float, optional): variance of the progress rate change. Defaults to ``4``.

    Examples:
        >>> import torch
        >>> smooth = KalmanProgressSmoother(EnvStageProgress(4))
        >>> c = smooth.deltas(torch.tensor([0, 1, 2, 3, 4, 4]))
        >>> c.shape
        torch.Size([5])
        >>> smooth.signal_key  # it reads what the wrapped estimator reads
        'stage'
    """

    def __init__(
        self,
        estimator: ProgressEstimator,
        *,
        measurement_noise: float = 25.0,
        process_noise: float = 4.0,
    ) -> None:
        if measurement_noise <= 0 or process_noise <= 0:
            raise ValueError("KalmanProgressSmoother: noise variances must be > 0.")
        self.estimator = estimator
        self.measurement_noise = measurement_noise
        self.process_noise = process_noise

    @property
    def signal_key(self) -> NestedKey:
        """The signal key of the wrapped estimator."""
        return self.estimator.signal_key

    def check_signal(self, signal: Any) -> None:
        """The wrapped estimator's ``check_signal`` (if it has one)."""
        check = getattr(self.estimator, "check_signal", None)
        if check is not None:
            check(signal)

    def deltas(self, signal: Any) -> Tensor:
        import numpy as np
        from filterpy.kalman import KalmanFilter

        raw = accumulate_progress(self.estimator.deltas(signal))
        q = self.process_noise
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.zeros((2, 1))
        kf.F = np.array([[1.0, 1.0], [0.0, 1.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.P = kf.P * 10.0
        kf.R = kf.R * self.measurement_noise
        kf.Q = np.array([[0.25 * q, 0.5 * q], [0.5 * q, q]])
        smoothed = [0.0]
        for z in raw[1:].tolist():
            kf.predict()
            kf.update(z)
            smoothed.append(float(np.clip(kf.x[0, 0], 0.0, 100.0)))
        v = torch.tensor(smoothed, dtype=raw.dtype)
        room = (100.0 - v[:-1]).clamp_min(1e-9)
        return (100.0 * (v[1:] - v[:-1]) / room).clamp(-100.0, 100.0)


def evaluation_steps(num_steps: int, interval: int) -> Tensor:
    """Evaluation times :math:`\\{0, \\Delta, 2\\Delta, \\ldots, \\lfloor T/\\Delta \\rfloor\\Delta\\} \\cup \\{T\\}`.

    Examples:
        >>> evaluation_steps(7, 3)
        tensor([0, 3, 6, 7])
        >>> evaluation_steps(6, 3)
        tensor([0, 3, 6])
    """
    if interval < 1:
        raise ValueError(f"evaluation_steps: interval must be >= 1, got {interval}.")
    if num_steps < 0:
        raise ValueError(f"evaluation_steps: num_steps must be >= 0, got {num_steps}.")
    steps = torch.arange(0, num_steps + 1, interval)
    if steps[-1] != num_steps:
        steps = torch.cat([steps, torch.tensor([num_steps])])
    return steps


@dataclass
class ProgressCalibration:
    """Outcome of :func:`calibrate_episode` for one episode."""

    steps: Tensor  #: evaluation times (decision steps)
    progress: Tensor  #: accumulated progress v at those times (0..100)
    score: float  #: completion score P (0..1)
    peak_step: int  #: tau*, the decision step of the progress peak
    accepted: bool  #: P >= eta


def calibrate_episode(
    signal: Any,
    num_steps: int,
    *,
    estimator: ProgressEstimator,
    interval: int = 1,
    eta: float = 0.95,
) -> ProgressCalibration:
    """Runs the interval-based progress calibration of one finished episode.

    Args:
        signal: per-decision-step signal of length ``num_steps + 1`` (tensor, or a sequence
            the estimator understands); only the evaluation times are passed on.
        num_steps (int): number of decisions ``T`` in the episode.

    Keyword Args:
        estimator (ProgressEstimator): turns the evaluated signal into interval changes.
        interval (int, optional): :math:`\\Delta` in decision steps. Defaults to ``1``.
        eta (float, optional): success threshold on ``P`` in ``(0, 1]``. Defaults to ``0.95``.

    Examples:
        >>> import torch
        >>> cal = calibrate_episode(torch.tensor([0, 1, 2, 4, 4, 3]), 5,
        ...                         estimator=EnvStageProgress(4), interval=2)
        >>> cal.steps.tolist(), cal.score, cal.peak_step, cal.accepted
        ([0, 2, 4, 5], 1.0, 4, True)
    """
    if not 0.0 < eta <= 1.0:
        raise ValueError(f"calibrate_episode: eta must be in (0, 1], got {eta!r}.")
    if len(signal) != num_steps + 1:
        raise ValueError(
            f"calibrate_episode: the progress signal must hold num_steps + 1 = {num_steps + 1} "
            f"values (one per decision plus the final observation), got {len(signal)}."
        )
    steps = evaluation_steps(num_steps, interval)
    if isinstance(signal, Tensor):
        evaluated = signal[steps]
    else:
        evaluated = [signal[i] for i in steps.tolist()]
    v = accumulate_progress(torch.as_tensor(estimator.deltas(evaluated)))
    if v.numel() != steps.numel():
        raise ValueError(
            f"calibrate_episode: the estimator returned {v.numel() - 1} changes for "
            f"{steps.numel() - 1} intervals."
        )
    score, index = progress_peak(v)
    return ProgressCalibration(
        steps=steps,
        progress=v,
        score=float(score),
        peak_step=int(steps[index]),
        accepted=bool(score >= eta - 1e-9),
    )
