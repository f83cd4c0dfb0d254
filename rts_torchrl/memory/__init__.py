"""Online success memory and progress calibration."""

from rts_torchrl.memory.calibration import calibrate_similarity
from rts_torchrl.memory.float16_keys import Float16KeyCodes
from rts_torchrl.memory.index import ApproximateKeyIndex
from rts_torchrl.memory.progress import (
    EnvStageProgress,
    KalmanProgressSmoother,
    ProgressCalibration,
    ProgressEstimator,
    calibrate_episode,
    evaluation_steps,
)
from rts_torchrl.memory.success_memory import (
    AppendResult,
    CommitResult,
    EpisodeBuffer,
    SuccessMemory,
)

__all__ = [
    "SuccessMemory",
    "ApproximateKeyIndex",
    "Float16KeyCodes",
    "EpisodeBuffer",
    "CommitResult",
    "AppendResult",
    "ProgressEstimator",
    "EnvStageProgress",
    "KalmanProgressSmoother",
    "ProgressCalibration",
    "calibrate_episode",
    "evaluation_steps",
    "calibrate_similarity",
]
