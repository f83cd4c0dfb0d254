"""Environments: ALOHA bimanual tasks on dm_control/MuJoCo, deployment shifts."""

from rts_torchrl.envs._mujoco import ensure_headless_gl

ensure_headless_gl()

from rts_torchrl.envs.aloha import CAMERAS, INSTRUCTIONS, TASKS, AlohaBimanualEnv  # noqa: E402
from rts_torchrl.envs.demos import DemoDataset, record_demos  # noqa: E402
from rts_torchrl.envs.fetch import ScriptedFetchPickAndPlace, make_fetch_env  # noqa: E402
from rts_torchrl.envs.shifts import SHIFT_RANGES, DeploymentShift, parse_shifts  # noqa: E402
from rts_torchrl.envs.transforms import SuccessMemoryWriter  # noqa: E402

__all__ = [
    "AlohaBimanualEnv",
    "TASKS",
    "CAMERAS",
    "INSTRUCTIONS",
    "DeploymentShift",
    "SHIFT_RANGES",
    "parse_shifts",
    "record_demos",
    "DemoDataset",
    "make_fetch_env",
    "ScriptedFetchPickAndPlace",
    "SuccessMemoryWriter",
]
