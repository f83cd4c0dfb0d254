"""The learned progress critic: a VLAC-style pairwise critic, its progress estimator for the
success memory, its training data (scripted demos and failures), training and evaluation.

=======================  ================================================================
module                   what it holds
=======================  ================================================================
``model``                :class:`PairwiseProgressCritic` and its config
``progress``             :class:`CriticProgress`, the critic as a
                         :class:`~rts_torchrl.memory.ProgressEstimator`
``data``                 scripted failure episodes and their per-frame progress
``training``             :func:`train_progress_critic` (``TrainCriticConfig``)
``evaluation``           held-out rollouts, the critic as a success discriminator
``commands``             one config and one ``run_...(cfg) -> dict`` per command
=======================  ================================================================
"""

from rts_torchrl.critic.commands import (
    CriticFailuresConfig,
    EvalCriticConfig,
    run_critic_failures,
    run_eval_critic,
    run_train_critic,
)
from rts_torchrl.critic.model import PairwiseProgressCritic, PairwiseProgressCriticConfig
from rts_torchrl.critic.progress import CriticProgress
from rts_torchrl.critic.training import TrainCriticConfig, train_progress_critic

__all__ = [
    "PairwiseProgressCritic",
    "PairwiseProgressCriticConfig",
    "CriticProgress",
    "TrainCriticConfig",
    "train_progress_critic",
    "EvalCriticConfig",
    "CriticFailuresConfig",
    "run_train_critic",
    "run_eval_critic",
    "run_critic_failures",
]
