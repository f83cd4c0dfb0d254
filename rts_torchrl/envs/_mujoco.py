"""Headless rendering set-up: MuJoCo picks its GL backend at import time."""

from __future__ import annotations

import os


def ensure_headless_gl() -> None:
    """Selects EGL rendering when nothing is configured and there is no display."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def require_aloha():
    """Imports gym-aloha's assets and task classes, or says how to install them."""
    ensure_headless_gl()
    try:
        import gym_aloha  # noqa: F401
        from dm_control import mujoco  # noqa: F401
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "The ALOHA environments need gym-aloha and dm-control: "
            "pip install -c constraints.txt -e ."
        ) from err
