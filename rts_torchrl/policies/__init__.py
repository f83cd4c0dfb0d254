"""Frozen generative policies and adapters, and the reference policy's training.

The LeRobot adapters (the optional ``lerobot`` extra) are exported lazily: importing this
package never imports LeRobot. The progress critic lives in :mod:`rts_torchrl.critic`.
"""

from importlib import import_module

from rts_torchrl.policies.base import GenerativePolicy, freeze, parameter_hash
from rts_torchrl.policies.loading import load_policy, policy_chunk_size
from rts_torchrl.policies.reference import ReferenceVLA, ReferenceVLAConfig
from rts_torchrl.policies.torchrl_adapters import DiffusionActorAdapter, FlowMatchingPolicyAdapter

__all__ = [
    "GenerativePolicy",
    "freeze",
    "parameter_hash",
    "load_policy",
    "policy_chunk_size",
    "FlowMatchingPolicyAdapter",
    "DiffusionActorAdapter",
    "ReferenceVLA",
    "ReferenceVLAConfig",
    "LeRobotFlowAdapter",
    "LeRobotDiffusionAdapter",
    "import_lerobot",
    "torchvision_placeholder",
]

_LAZY = {
    "LeRobotFlowAdapter": "rts_torchrl.policies.lerobot_adapters",
    "LeRobotDiffusionAdapter": "rts_torchrl.policies.lerobot_adapters",
    "import_lerobot": "rts_torchrl.policies._lerobot_import",
    "torchvision_placeholder": "rts_torchrl.policies._lerobot_import",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
