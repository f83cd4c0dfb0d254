"""TensorDict modules of Retrieve-then-Steer."""

from rts_torchrl.modules.actor import ChunkExecutionActor, OnlineSimilarityCalibration
from rts_torchrl.modules.aggregator import ActionLayout, EliteAggregator
from rts_torchrl.modules.dtw_filter import DTWConsistencyFilter
from rts_torchrl.modules.evidence import (
    EvidenceGuidance,
    PolicyAgreementFilter,
    PolicyAgreementGate,
)
from rts_torchrl.modules.guidance import AdaptiveGuidance
from rts_torchrl.modules.key_encoder import RetrievalKeyEncoder
from rts_torchrl.modules.policy import RetrieveThenSteerPolicy
from rts_torchrl.modules.retriever import SuccessRetriever
from rts_torchrl.modules.samplers import (
    SAMPLERS,
    BestOfNSampler,
    DDIMSampler,
    DDPMSampler,
    DirectReplay,
    EulerRun,
    FlowEulerSampler,
    OutputInterpolation,
    PriorGuidedDDIMSampler,
    PriorGuidedDDPMSampler,
    PriorGuidedFlowSampler,
    Sampler,
    make_sampler,
)

__all__ = [
    "RetrievalKeyEncoder",
    "SuccessRetriever",
    "DTWConsistencyFilter",
    "ActionLayout",
    "EliteAggregator",
    "AdaptiveGuidance",
    "EvidenceGuidance",
    "PolicyAgreementGate",
    "PolicyAgreementFilter",
    "RetrieveThenSteerPolicy",
    "ChunkExecutionActor",
    "OnlineSimilarityCalibration",
    "Sampler",
    "EulerRun",
    "FlowEulerSampler",
    "PriorGuidedFlowSampler",
    "DDPMSampler",
    "PriorGuidedDDPMSampler",
    "DDIMSampler",
    "PriorGuidedDDIMSampler",
    "DirectReplay",
    "OutputInterpolation",
    "BestOfNSampler",
    "SAMPLERS",
    "make_sampler",
]
