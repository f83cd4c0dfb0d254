"""Moved to :mod:`rts_torchrl.critic` (the critic is a progress estimator, not a policy)."""

# TODO(issue 9): remove once callers moved (benchmarks/eval_critic.py)
from rts_torchrl.critic import CriticProgress, PairwiseProgressCritic, PairwiseProgressCriticConfig  # noqa: F401
