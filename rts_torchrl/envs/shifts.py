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

import numpy as np

__all__ = ["DeploymentShift", "SHIFT_RANGES", "parse_shifts", "shift_arguments"]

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
        quat = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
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

    Examples:
        >>> shift_arguments(["layout=0.3", "camera=0.1"])
        {'layout': 0.3, 'camera': 0.1}
        >>> shift_arguments(None) is None
        True
        >>> shift_arguments(["layout"])
        Traceback (most recent call last):
        ...
        SystemExit: rts: --shift takes NAME=MAGNITUDE, got 'layout'.
    """
    shifts = {}
    for item in items or []:
        name, _, value = item.partition("=")
        if not value:
            raise SystemExit(f"rts: --shift takes NAME=MAGNITUDE, got {item!r}.")
        shifts[name] = float(value)
    return shifts or None
