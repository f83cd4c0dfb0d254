"""Bad numbers stop at the door of the modules and of RetrieveThenSteerPolicy (issue 11,
item 5): the exact error of each check, and that a rejected decision writes nothing."""

import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import (
    ActionLayout,
    AdaptiveGuidance,
    DTWConsistencyFilter,
    EliteAggregator,
    RetrievalKeyEncoder,
    RetrieveThenSteerPolicy,
    SuccessRetriever,
)
from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig
from tests.modules.test_policy import OBS, A, H, decide, flow_policy

NAN, INF = float("nan"), float("inf")


def raises(fn, message, error=ValueError):
    with pytest.raises(error) as info:
        fn()
    assert str(info.value) == message


def candidates(k=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict({
        ("rts", "cand_actions"): torch.randn(1, k, H, A, generator=gen),
        ("rts", "sims"): torch.linspace(0.9, 0.8, k).unsqueeze(0),
        ("rts", "cand_mask"): torch.ones(1, k, dtype=torch.bool),
        ("rts", "dtw_r"): torch.zeros(1, k),
        ("rts", "has_prior"): torch.tensor([True]),
    }, batch_size=[1])


class TestStages:
    def test_aggregator_reads_every_candidate(self):
        td = candidates()
        td["rts", "cand_mask"][0, 3] = False
        td["rts", "cand_actions"][0, 3, 1, 0] = NAN  # not kept, but 0 * NaN = NaN
        raises(lambda: EliteAggregator(ActionLayout(A))(td),
               "EliteAggregator: cand_actions must be finite, got 1 NaN and 0 Inf among its 24 "
               "values (first at index (0, 3, 1, 0)). Candidates come from the success "
               "memory: a damaged one can serve such rows.")

    def test_aggregator_sims_and_parameters(self):
        td = candidates()
        td["rts", "sims"][0, 1] = NAN
        raises(lambda: EliteAggregator(ActionLayout(A))(td),
               "softmax_weights: sims must be finite where mask is True, got 1 NaN and 0 Inf "
               "among its 4 values (first at index (0, 1)).")
        raises(lambda: EliteAggregator(ActionLayout(A), tau=NAN),
               "EliteAggregator: tau must be a finite number in (0, inf), got nan.")
        raises(lambda: EliteAggregator(ActionLayout(A), contested=2.0),
               "EliteAggregator: contested must be a finite number in [0, 1], got 2.0.")
        raises(lambda: ActionLayout(A, grippers=[1], gripper_low=NAN),
               "ActionLayout: gripper_low must be a finite number, got nan.")

    def test_guidance(self):
        td = candidates()
        td["rts", "sims"][0, 2] = NAN
        raises(lambda: AdaptiveGuidance(s_ref=0.9)(td),
               "AdaptiveGuidance: sims at ('rts', 'sims') must be finite where cand_mask is "
               "True, got 1 NaN and 0 Inf among its 4 values (first at index (0, 2)).")
        td = candidates()
        td["rts", "dtw_r"][0, 0] = INF
        raises(lambda: AdaptiveGuidance(s_ref=0.9)(td),
               "AdaptiveGuidance: dtw_r at ('rts', 'dtw_r') must be finite where cand_mask is "
               "True, got 0 NaN and 1 Inf among its 4 values (first at index (0, 0)).")
        td["rts", "cand_mask"][0, 0] = False  # a dropped candidate's score is not read
        assert AdaptiveGuidance(s_ref=0.9)(td)["rts", "t0"].isfinite().all()
        raises(lambda: AdaptiveGuidance(s_ref=NAN), "AdaptiveGuidance: s_ref must be a finite "
               "number, got nan.")
        raises(lambda: AdaptiveGuidance(s_ref=0.9, gamma=INF),
               "AdaptiveGuidance: gamma must be a finite number, got inf.")
        raises(lambda: AdaptiveGuidance(s_ref=0.9, c_max=-1.0),
               "AdaptiveGuidance: c_max must be a finite number in [0, inf), got -1.0.")
        raises(lambda: AdaptiveGuidance(s_ref=0.9, fixed_t0=NAN),
               "AdaptiveGuidance: fixed_t0 must be a finite number in [0, 1], got nan.")

    def test_dtw_filter(self):
        td = candidates()
        td["rts", "cand_actions"][0, 1, 0, 1] = NAN
        raises(lambda: DTWConsistencyFilter()(td),
               "pairwise_dtw: chunks must be finite where mask is True, got 1 NaN and 0 Inf "
               "among its 24 values (first at index (0, 1, 0, 1)).")
        raises(lambda: DTWConsistencyFilter(kappa=NAN),
               "DTWConsistencyFilter: kappa must be a finite number in [0, inf), got nan.")

    def test_retriever(self):
        memory = SuccessMemory(OBS, H, A)
        memory.extend(torch.eye(OBS)[:2], torch.zeros(2, H, A))
        query = torch.tensor([[1.0, NAN, 0.0, 0.0, 0.0]])
        raises(lambda: SuccessRetriever(memory, k=2)(TensorDict({("rts", "key"): query}, [1])),
               "SuccessRetriever: the query key at ('rts', 'key') must be finite, got 1 NaN and 0 "
               "Inf among its 5 values (first at index (0, 1)).")


def flow_rts(memory_rows=3):
    _, policy = flow_policy()
    memory = SuccessMemory(OBS, H, A)
    if memory_rows:
        memory.extend(torch.randn(memory_rows, OBS), torch.rand(memory_rows, H, A) - 0.5,
                      episode=torch.arange(memory_rows))
    return RetrieveThenSteerPolicy(policy, memory, k=3)


class TestPolicy:
    @pytest.mark.parametrize("rows", [0, 3], ids=["empty-memory", "memory"])
    def test_nan_observation_writes_nothing(self, rows):
        rts = flow_rts(rows)
        obs = torch.randn(2, OBS)
        obs[1, 3] = NAN
        td = TensorDict({"observation": obs, ("rts", "noise"): torch.randn(2, H, A)}, [2])
        before = set(td.keys(True, True))
        raises(lambda: rts(td),
               "RetrieveThenSteerPolicy: the observation entry 'observation' must be finite, got "
               "1 NaN and 0 Inf among its 10 values (first at index (1, 3)). Check the "
               "environment's sensors/reset, or drop the step.")
        assert set(td.keys(True, True)) == before
        unbatched = TensorDict(observation=obs[1], batch_size=[])
        raises(lambda: rts(unbatched),
               "RetrieveThenSteerPolicy: the observation entry 'observation' must be finite, got "
               "1 NaN and 0 Inf among its 5 values (first at index (0, 3)). Check the "
               "environment's sensors/reset, or drop the step.")
        assert set(unbatched.keys()) == {"observation"}
        raises(lambda: rts.retrieval_key(unbatched),
               "RetrieveThenSteerPolicy: the observation entry 'observation' must be finite, got "
               "1 NaN and 0 Inf among its 5 values (first at index (0, 3)). Check the "
               "environment's sensors/reset, or drop the step.")

    def test_nan_noise(self):
        noise = torch.randn(1, H, A)
        noise[0, 2, 1] = INF
        raises(lambda: decide(flow_rts(), torch.randn(1, OBS), noise),
               "RetrieveThenSteerPolicy: the noise at ('rts', 'noise') must be finite, got 0 NaN "
               "and 1 Inf among its 6 values (first at index (0, 2, 1)).")

    def test_nan_chunk_from_a_broken_frozen_policy(self):
        actor, policy = flow_policy()
        with torch.no_grad():
            actor.module.velocity_network[2].bias[0] = NAN  # the velocity network's output layer
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A))
        td = TensorDict({"observation": torch.randn(1, OBS),
                         ("rts", "noise"): torch.randn(1, H, A)}, [1])
        raises(lambda: rts(td),
               "RetrieveThenSteerPolicy: the sampled chunk must be finite, got 6 NaN and 0 Inf "
               "among its 6 values (first at index (0, 0, 0)). The observation, noise, key and "
               "prior were finite: the frozen FlowMatchingPolicyAdapter or the "
               "PriorGuidedFlowSampler produced it (has_prior=[False], t0=[1.0]); check the "
               "policy's weights and normalisation statistics.", RuntimeError)
        assert ("vla_action", "chunk") not in td.keys(True)

    def test_reference_policy_state_images_and_key(self):
        cfg = ReferenceVLAConfig(cameras=("top", "wrist"))
        torch.manual_seed(0)
        policy = ReferenceVLA(cfg)
        h, w = cfg.image_size
        td = TensorDict({
            ("observation", "image", "top"): torch.randint(0, 255, (1, 3, h, w),
                                                           dtype=torch.uint8),
            ("observation", "image", "wrist"): torch.rand(1, 3, h, w),
            ("observation", "state"): torch.randn(1, cfg.state_dim),
        }, [1])
        with pytest.raises(ValueError, match="the key encoder gives keys of 768 values but the "
                           "memory stores keys of 1"):
            RetrieveThenSteerPolicy(policy, SuccessMemory(1, cfg.chunk_size, cfg.action_dim))
        key_dim = RetrievalKeyEncoder.key_dim(policy.token_shape)
        memory = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim)
        rts = RetrieveThenSteerPolicy(policy, memory, sampler="flow_euler")
        bad = td.clone()
        bad["observation", "state"][0, 5] = NAN
        raises(lambda: rts(bad),
               "RetrieveThenSteerPolicy: the observation entry ('observation', 'state') must be "
               f"finite, got 1 NaN and 0 Inf among its {cfg.state_dim} values (first at index "
               "(0, 5)). Check the environment's sensors/reset, or drop the step.")
        bad = td.clone()
        bad["observation", "image", "wrist"][0, 1, 2, 3] = INF
        raises(lambda: rts(bad),
               "RetrieveThenSteerPolicy: the observation entry ('observation', 'image', 'wrist') "
               f"must be finite, got 0 NaN and 1 Inf among its {3 * h * w} values (first at "
               "index (0, 1, 2, 3)). Check the environment's sensors/reset, or drop the step.")
        with torch.no_grad():
            next(policy.encoder.parameters()).view(-1)[0] = NAN
        raises(lambda: rts(td.clone()),
               "RetrieveThenSteerPolicy: the retrieval key at ('rts', 'key') must be finite, "
               f"got {key_dim} NaN and 0 Inf among its {key_dim} values (first at index (0, 0))."
               " The frozen ReferenceVLA's encoder produced NaN/Inf tokens from a finite "
               "observation: check its weights.")
