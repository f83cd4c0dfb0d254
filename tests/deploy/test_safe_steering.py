"""Two early successes from far-away layouts must not drive steering to full confidence.

The lock-in measured on the landed main: the nominal setting, two successes in the first
episodes, the quantile-calibrated gate open, 86% of decisions steered at t0 ~0.4, 38 failures
in a row. Here two real scripted successes (the shipped policy's keys of the demonstrator's
observations) fill the memory, then the shipped policy deploys on other layouts.
"""

from pathlib import Path

import pytest
import torch

from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.deploy.deployment import run_arm
from rts_torchrl.envs import AlohaBimanualEnv, run_episodes
from rts_torchrl.envs.runner import DemonstratorActor
from rts_torchrl.envs.scripted import ScriptedTransferCube
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import RetrievalKeyEncoder, RetrieveThenSteerPolicy
from rts_torchrl.policies import ReferenceVLA

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def two_successes():
    """A memory holding two successful scripted episodes (seeds 0 and 1, nominal layouts)."""
    frozen = ReferenceVLA.load(ROOT / "checkpoints" / "transfer_cube_ee_flow.pt")
    env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=("top",), max_steps=400,
                           actions_per_step=10)
    keys_of = RetrieveThenSteerPolicy(frozen, SuccessMemory(
        RetrievalKeyEncoder.key_dim(frozen.token_shape), 50, 14), sampler="flow_euler")
    episodes = []
    for seed in (0, 1):
        demo = ScriptedTransferCube(actions_per_step=10)
        run = run_episodes(env, DemonstratorActor(demo), episodes_per_env=1, seed=seed, num_stages=4,
                           keep=["action", ("observation", "image", "top"), ("observation", "state")])
        assert run.records[0].success
        td = run.rollouts[0]
        keys = keys_of.retrieval_key(td.select("observation"))
        actions = td["action"].reshape(-1, 14)
        pad = torch.cat([actions, actions[-1:].expand(50, 14)])
        windows = torch.stack([pad[10 * t: 10 * t + 50] for t in range(td.shape[0])])
        episodes.append((keys, windows))
    env.close()
    return frozen, episodes


def _memory(frozen, episodes):
    memory = SuccessMemory(RetrievalKeyEncoder.key_dim(frozen.token_shape), 50, 14)
    for e, (keys, windows) in enumerate(episodes):
        memory.extend(keys, windows, episode=torch.full((keys.shape[0],), e))
    return memory


def _deploy(frozen, memory, **rts):
    cfg = DeployConfig(episodes=3, seed=4242, arms=["rts"], env={"max_steps": 60, "shift": "none"},
                       logger="", progress=False, rts=rts, guard={"enabled": False})
    return run_arm(cfg, frozen, "rts", memory=memory)[0]


def test_evidence_rule_does_not_steer_from_two_episodes(two_successes):
    frozen, episodes = two_successes
    records = _deploy(frozen, _memory(frozen, episodes))
    # fewer than min_episodes=3 distinct successful episodes behind any prior: no steering
    assert [r.prior_fraction for r in records] == [0.0, 0.0, 0.0]
    assert [r.mean_t0 for r in records] == [1.0, 1.0, 1.0]


def test_the_papers_rule_steers_at_full_strength_on_the_same_memory(two_successes):
    frozen, episodes = two_successes
    records = _deploy(frozen, _memory(frozen, episodes), confidence="paper",
                      policy_agreement=False)
    # the quantile gate opens on two episodes and the schedule saturates: the lock-in's cause
    assert all(r.prior_fraction > 0.5 for r in records)
    assert max(r.mean_t0 for r in records) < 0.6


def test_the_agreement_gate_alone_refuses_priors_from_far_away_layouts(two_successes):
    """The paper's confidence, but the policy-agreement gate on: the far-away episodes'
    priors lie far from what the frozen policy would do here, so they are dropped."""
    frozen, episodes = two_successes
    records = _deploy(frozen, _memory(frozen, episodes), confidence="paper")
    # measured: no decision steered (the paper's rule alone steers > 50% at t0 < 0.6 above)
    assert all(r.prior_fraction <= 0.1 for r in records)
    assert min(r.mean_t0 for r in records) >= 0.95


def test_evidence_strength_stays_below_full_with_two_episodes_even_when_allowed(two_successes):
    """With min_episodes=1, full_episodes=6: two source episodes give at most 2/6 of the full
    strength, so t0 stays near the base sampler's 1."""
    frozen, episodes = two_successes
    records = _deploy(frozen, _memory(frozen, episodes), min_episodes=1, full_episodes=6)
    t0_min = 0.3  # the schedule's t_min
    lam_max = 2 / 6
    assert all(r.mean_t0 >= 1 - lam_max * (1 - t0_min) - 1e-6 for r in records)
