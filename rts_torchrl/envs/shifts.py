"""Deployment shifts: fixed, reproducible changes of the local setting, absent from training.

A shift is a name, a magnitude and a seed. The seed fixes every random choice the shift
makes (camera offset direction, bias signs, the local region, the colours), so a whole
deployment sees one and the same shifted world.

=================  ==================  ===================================================
name               magnitude range     effect
=================  ==================  ===================================================
``camera``         (0, 1]              top camera moved by up to 5 cm x magnitude and turned
                                       by up to 10 deg x magnitude
``actuation_bias`` (0, 0.3]            constant offset added to every command: radians per
                                       arm joint (joint mode) or metres per axis (end-effector)
``layout``         (0, 1]              objects sampled from a local region covering
                                       ``magnitude`` of the training range per axis
``lighting``       (0, 1]              light intensity scaled by 1 +/- magnitude/2 and table /
                                       object colours blended toward random colours
=================  ==================  ===================================================
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rts_torchrl.functional.so3 import quat_from_rotvec

__all__ = [
    "DeploymentShift",
    "SHIFT_RANGES",
    "parse_shifts",
    "shift_arguments",
    "resolve_shift",
    "make_shifts",
]

#: valid magnitude range ``(low, high]`` of each shift
SHIFT_RANGES: dict[str, tuple[float, float]] = {
    "camera": (0.0, 1.0),
    "actuation_bias": (0.0, 0.3),
    "layout": (0.0, 1.0),
    "lighting": (0.0, 1.0),
}


@dataclass(frozen=True)
class DeploymentShift:
    """One deployment shift.

    Args:
        name (str): one of :data:`SHIFT_RANGES`.
        magnitude (float): strength, within the shift's range.
        seed (int, optional): fixes the shift's random choices. Defaults to ``0``.

    Examples:
        >>> DeploymentShift("layout", 0.2)
        DeploymentShift(name='layout', magnitude=0.2, seed=0)
        >>> DeploymentShift("fog", 0.5)
        Traceback (most recent call last):
        ...
        ValueError: unknown deployment shift 'fog'; valid shifts are ['actuation_bias', 'camera', 'layout', 'lighting'].
        >>> DeploymentShift("layout", 2.0)
        Traceback (most recent call last):
        ...
        ValueError: deployment shift 'layout' takes a magnitude in (0.0, 1.0], got 2.0.
    """

    name: str
    magnitude: float
    seed: int = 0

    def __post_init__(self) -> None:
        if self.name not in SHIFT_RANGES:
            raise ValueError(
                f"unknown deployment shift {self.name!r}; valid shifts are {sorted(SHIFT_RANGES)}."
            )
        low, high = SHIFT_RANGES[self.name]
        if not low < float(self.magnitude) <= high:
            raise ValueError(
                f"deployment shift {self.name!r} takes a magnitude in ({low}, {high}], "
                f"got {self.magnitude!r}."
            )

    def rng(self, salt: int = 0) -> np.random.RandomState:
        """The shift's own random stream (independent of the episode seeds)."""
        return np.random.RandomState([self.seed, SHIFT_KEYS[self.name], salt])

    # ------------------------------------------------------------ the effects
    def camera_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """``(translation [3] in metres, rotation quaternion [4] (w, x, y, z))``."""
        rng = self.rng()
        direction = rng.normal(size=3)
        translation = 0.05 * self.magnitude * direction / np.linalg.norm(direction)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(10.0 * self.magnitude)
        quat = quat_from_rotvec(torch.as_tensor(angle * axis, dtype=torch.float64)).numpy()
        return translation, quat

    def bias(self, size: int) -> np.ndarray:
        """Constant command offset of ``size`` entries, each +/- magnitude."""
        signs = self.rng().choice([-1.0, 1.0], size=size)
        return self.magnitude * signs

    def region(self, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A sub-box covering ``magnitude`` of ``[low, high]`` per axis, placed by the seed."""
        low, high = np.asarray(low, float), np.asarray(high, float)
        width = (high - low) * self.magnitude
        start = low + self.rng().uniform(size=low.shape) * (high - low - width)
        return start, start + width

    def light_scale(self) -> float:
        return float(1.0 + self.rng().uniform(-0.5, 0.5) * self.magnitude)

    def colour_blend(self, rgba: np.ndarray) -> np.ndarray:
        """Blends RGB channels of ``rgba [N, 4]`` toward random colours by ``magnitude``."""
        rgba = np.array(rgba, dtype=float, copy=True)
        target = self.rng(1).uniform(size=(rgba.shape[0], 3))
        rgba[:, :3] = (1 - self.magnitude) * rgba[:, :3] + self.magnitude * target
        return rgba


SHIFT_KEYS = {name: i for i, name in enumerate(sorted(SHIFT_RANGES))}


def parse_shifts(spec) -> tuple[DeploymentShift, ...]:
    """Builds shifts from config: ``None``, a :class:`DeploymentShift`, a mapping
    ``{name: magnitude}`` or ``{"name": ..., "magnitude": ..., "seed": ...}``, or a list of those.

    Examples:
        >>> parse_shifts({"layout": 0.2, "camera": 0.5})
        (DeploymentShift(name='layout', magnitude=0.2, seed=0), DeploymentShift(name='camera', magnitude=0.5, seed=0))
        >>> parse_shifts(None)
        ()
    """
    if spec is None:
        return ()
    if isinstance(spec, DeploymentShift):
        return (spec,)
    if isinstance(spec, Mapping):
        if "name" in spec:
            return (DeploymentShift(spec["name"], spec["magnitude"], int(spec.get("seed", 0))),)
        return tuple(DeploymentShift(str(k), float(v)) for k, v in spec.items())
    if isinstance(spec, Iterable) and not isinstance(spec, str):
        out: list[DeploymentShift] = []
        for item in spec:
            out.extend(parse_shifts(item))
        names = [s.name for s in out]
        if len(set(names)) != len(names):
            raise ValueError(f"parse_shifts: each shift may appear once, got {names}.")
        return tuple(out)
    raise TypeError(
        f"parse_shifts: expected None, a DeploymentShift, a mapping or a list, got {type(spec).__name__}."
    )


def shift_arguments(items: Iterable[str] | None) -> dict[str, float] | None:
    """``["layout=0.3", "camera=0.1"]`` (repeated ``--shift`` options) to ``{name: magnitude}``.

    Raises:
        ValueError: an item is not ``NAME=MAGNITUDE`` or the magnitude is not a number.

    Examples:
        >>> shift_arguments(["layout=0.3", "camera=0.1"])
        {'layout': 0.3, 'camera': 0.1}
        >>> shift_arguments(None) is None
        True
        >>> shift_arguments(["layout"])
        Traceback (most recent call last):
        ...
        ValueError: shift_arguments: a shift is NAME=MAGNITUDE (e.g. layout=0.3), got 'layout'.
    """
    shifts = {}
    for item in items or []:
        name, _, value = str(item).partition("=")
        try:
            shifts[name.strip()] = float(value)
        except ValueError:
            raise ValueError(
                f"shift_arguments: a shift is NAME=MAGNITUDE (e.g. layout=0.3), got {item!r}."
            ) from None
    return shifts or None


_NOMINAL = ("none", "nominal", "")


def resolve_shift(task: str, shift: Any) -> dict[str, float] | None:
    """The ``{name: magnitude}`` mapping a config's ``shift`` means for ``task``, or ``None``.

    The one place where ``shift: default`` / ``shift: none`` is interpreted.

    Args:
        task (str): a registered task (see :func:`~rts_torchrl.envs.tasks.get_task`).
        shift: ``None``, ``"none"`` or ``"nominal"`` (no shift); ``"default"`` (the task's
            :attr:`~rts_torchrl.envs.tasks.TaskSpec.default_shift`); a mapping
            ``{name: magnitude}``; or a string ``"name=magnitude[,name=magnitude]"``.

    Raises:
        ValueError: an unknown task, word, shift name or a magnitude out of range.

    Examples:
        >>> resolve_shift("transfer_cube", "default")
        {'layout': 0.3}
        >>> resolve_shift("insertion", "none") is None, resolve_shift("insertion", None) is None
        (True, True)
        >>> resolve_shift("insertion", {"camera": 0.1}), resolve_shift("insertion", "layout=0.2,camera=0.1")
        ({'camera': 0.1}, {'layout': 0.2, 'camera': 0.1})
        >>> resolve_shift("insertion", "fog")
        Traceback (most recent call last):
        ...
        ValueError: resolve_shift: shift must be 'default', 'none', 'nominal', a mapping {name: magnitude} or 'name=magnitude,...', got 'fog'.
    """
    from rts_torchrl.envs.tasks import get_task

    spec = get_task(task)
    if shift is None:
        return None
    if isinstance(shift, str):
        word = shift.strip().lower()
        if word in _NOMINAL:
            return None
        if word == "default":
            shift = dict(spec.default_shift)
        elif "=" in word:
            shift = shift_arguments([s for s in shift.split(",") if s.strip()])
        else:
            raise ValueError(
                "resolve_shift: shift must be 'default', 'none', 'nominal', a mapping "
                f"{{name: magnitude}} or 'name=magnitude,...', got {shift!r}."
            )
    if not isinstance(shift, Mapping):
        raise TypeError(
            "resolve_shift: shift must be None, a string or a mapping {name: magnitude}, got "
            f"{type(shift).__name__}."
        )
    resolved = {}
    for name, magnitude in shift.items():
        try:
            magnitude = float(magnitude)
        except (TypeError, ValueError):
            raise ValueError(
                f"resolve_shift: the magnitude of shift {name!r} must be a number, got {magnitude!r}."
            ) from None
        resolved[str(name)] = DeploymentShift(str(name), magnitude).magnitude  # validates
    return resolved or None


def make_shifts(task: str, shift: Any, *, seed: int = 0) -> tuple[DeploymentShift, ...]:
    """The seeded :class:`DeploymentShift` tuple of ``shift`` (see :func:`resolve_shift`) for
    ``task``: what :class:`~rts_torchrl.envs.AlohaBimanualEnv` takes as ``shift``.

    Examples:
        >>> make_shifts("transfer_cube", "default", seed=3)
        (DeploymentShift(name='layout', magnitude=0.3, seed=3),)
        >>> make_shifts("transfer_cube", "none")
        ()
    """
    return tuple(DeploymentShift(name, magnitude, int(seed))
                 for name, magnitude in (resolve_shift(task, shift) or {}).items())
