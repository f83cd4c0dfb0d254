"""Environments: ALOHA bimanual tasks on dm_control/MuJoCo, the task registry, deployment
shifts, scripted demonstrators and demo datasets.

Importing this package changes nothing in the process environment: the headless GL backend
(``MUJOCO_GL=egl`` when nothing is set and there is no display) is chosen when the first
environment or physics is built.
"""

from rts_torchrl.envs.aloha import CAMERAS, INSTRUCTIONS, AlohaBimanualEnv, control_hz
from rts_torchrl.envs.demos import (
    DemoDataset,
    DemosConfig,
    make_demonstrator,
    record_demos,
    run_demos,
)
from rts_torchrl.envs.episodes import (
    DecisionNoise,
    EpisodeFrames,
    EpisodeRecord,
    EpisodeStatistics,
)
from rts_torchrl.envs.fetch import ScriptedFetchPickAndPlace, make_fetch_env
from rts_torchrl.envs.runner import DemonstratorActor, EpisodeRun, run_episodes
from rts_torchrl.envs.scripted import Demonstrator, as_policy
from rts_torchrl.envs.shifts import (
    SHIFT_RANGES,
    DeploymentShift,
    make_shifts,
    parse_shifts,
    resolve_shift,
)
from rts_torchrl.envs.tasks import ACTION_MODES, TASKS, TaskSpec, get_task, register_task
from rts_torchrl.envs.transforms import SuccessMemoryWriter
from rts_torchrl.envs.video import (
    EpisodeVideo,
    Mp4Writer,
    VideoRecord,
    read_mp4,
    resolve_episodes,
    write_mp4,
)

__all__ = [
    "AlohaBimanualEnv",
    "TASKS",
    "ACTION_MODES",
    "TaskSpec",
    "get_task",
    "register_task",
    "CAMERAS",
    "INSTRUCTIONS",
    "control_hz",
    "DeploymentShift",
    "SHIFT_RANGES",
    "parse_shifts",
    "resolve_shift",
    "make_shifts",
    "Demonstrator",
    "as_policy",
    "make_demonstrator",
    "record_demos",
    "DemosConfig",
    "run_demos",
    "DemoDataset",
    "make_fetch_env",
    "ScriptedFetchPickAndPlace",
    "SuccessMemoryWriter",
    "run_episodes",
    "DecisionNoise",
    "EpisodeRun",
    "DemonstratorActor",
    "EpisodeRecord",
    "EpisodeStatistics",
    "EpisodeFrames",
    "EpisodeVideo",
    "VideoRecord",
    "Mp4Writer",
    "write_mp4",
    "read_mp4",
    "resolve_episodes",
]
