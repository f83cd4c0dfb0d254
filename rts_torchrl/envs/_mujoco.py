"""Headless rendering set-up, done lazily, right before the renderer's first import.

Our envs render through dm_control (``dm_control.mujoco.Camera``), which picks its GL
backend from ``MUJOCO_GL`` when ``dm_control.mujoco`` is first imported. Nothing here runs
at import time: :func:`ensure_headless_gl` is called when an environment, its physics or
the demonstrators' kinematics are built, before dm_control / gym-aloha /
gymnasium-robotics are imported, and sets ``MUJOCO_GL=egl`` only when the user set no
backend and there is no display. (TorchRL itself imports the ``mujoco`` bindings when
``torchrl.envs`` is imported, which fixes ``mujoco.GLContext``, not dm_control's renderer.)
"""

from __future__ import annotations

import os

__all__ = ["ensure_headless_gl", "require_aloha"]


def ensure_headless_gl() -> None:
    """Selects EGL rendering when ``MUJOCO_GL`` is unset and there is no ``DISPLAY``.

    Call it before the first import of ``dm_control.mujoco`` (which reads ``MUJOCO_GL``
    once); a backend chosen by the user (or a display) is left alone.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def require_aloha():
    """Imports gym-aloha's assets and task classes (headless GL first), or says how to install them."""
    ensure_headless_gl()
    try:
        import gym_aloha  # noqa: F401
        from dm_control import mujoco  # noqa: F401
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "The ALOHA environments need gym-aloha and dm-control: "
            "pip install -c constraints.txt -e ."
        ) from err
