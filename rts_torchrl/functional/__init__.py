"""Pure, batched tensor math of Retrieve-then-Steer: no TensorDict, no state.

Every function keeps the dtype and device of its inputs and honours masks.
"""

from rts_torchrl.functional.aggregation import gripper_vote, softmax_weights
from rts_torchrl.functional.dtw import dtw, dtw_keep_mask, inconsistency_scores, pairwise_dtw
from rts_torchrl.functional.evidence import flow_mean_action, prior_disagreement
from rts_torchrl.functional.guidance import guidance_t0, prior_init, retrieval_confidence
from rts_torchrl.functional.progress import accumulate_progress, progress_peak, vlac_pair_labels
from rts_torchrl.functional.retrieval import cosine_topk, project_keys, projection_matrix
from rts_torchrl.functional.so3 import so3_exp, so3_log, so3_weighted_mean

__all__ = [
    "accumulate_progress",
    "progress_peak",
    "vlac_pair_labels",
    "cosine_topk",
    "projection_matrix",
    "project_keys",
    "dtw",
    "pairwise_dtw",
    "inconsistency_scores",
    "dtw_keep_mask",
    "softmax_weights",
    "so3_exp",
    "so3_log",
    "so3_weighted_mean",
    "gripper_vote",
    "retrieval_confidence",
    "guidance_t0",
    "prior_init",
    "flow_mean_action",
    "prior_disagreement",
]
