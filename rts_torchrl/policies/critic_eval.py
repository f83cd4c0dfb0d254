"""Moved to :mod:`rts_torchrl.critic.evaluation`."""

# TODO(issue 9): remove once callers moved (benchmarks/eval_critic.py)
from rts_torchrl.critic.evaluation import *  # noqa: F401,F403
