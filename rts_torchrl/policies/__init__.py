"""Frozen generative policies and adapters."""

from rts_torchrl.policies.base import GenerativePolicy, freeze, parameter_hash
from rts_torchrl.policies.reference import ReferenceVLA, ReferenceVLAConfig
from rts_torchrl.policies.torchrl_adapters import DiffusionActorAdapter, FlowMatchingPolicyAdapter

__all__ = [
    "GenerativePolicy",
    "freeze",
    "parameter_hash",
    "FlowMatchingPolicyAdapter",
    "DiffusionActorAdapter",
    "ReferenceVLA",
    "ReferenceVLAConfig",
]
