"""The chunked episode runner on the real ALOHA env, with memory recording."""

import torch

from rts_torchrl.deploy.episodes import run_episode
from rts_torchrl.envs import AlohaBimanualEnv
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import RetrieveThenSteerPolicy
from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig


def setup(verify=True, max_steps=20, execute=5):
    torch.manual_seed(0)
    policy = ReferenceVLA(ReferenceVLAConfig(image_size=(32, 32), chunk_size=8, d_model=32,
                                             num_heads=2, channels=8))
    env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=("top",), image_size=(32, 32),
                           max_steps=max_steps, actions_per_step=execute)
    memory = SuccessMemory(8, 8, 14, verify=verify)
    return env, RetrieveThenSteerPolicy(policy, memory, sampler="flow_euler"), memory


def test_failed_episode_is_not_written():
    env, rts, memory = setup()
    result = run_episode(env, rts, seed=1, execute=5, memory=memory)
    assert not result.success and result.steps == 20 and result.decisions == 4
    assert len(result.stages) == result.decisions + 1
    assert len(memory) == 0 and memory.stats()["episodes_rejected"] == 1


def test_unverified_memory_stores_the_executed_windows():
    env, rts, memory = setup(verify=False)
    result = run_episode(env, rts, seed=1, execute=5, memory=memory, noise_seed=3)
    assert len(memory) == result.decisions == 4
    entries = memory.chronological()
    actions = entries["actions"]  # [4, H=8, 14]
    # decision n starts at control step 5n; its window runs into the next decision's actions
    assert torch.equal(actions[0, 5:8], actions[1, 0:3])
    # the last window runs past the episode end: padded with the final action and flagged
    assert entries["pad_mask"][3].tolist() == [False] * 5 + [True] * 3
    assert torch.equal(actions[3, 5], actions[3, 4])


def test_same_seed_same_episode():
    env, rts, _ = setup()
    a = run_episode(env, rts, seed=4, execute=5, noise_seed=9)
    b = run_episode(env, rts, seed=4, execute=5, noise_seed=9)
    assert a.stages == b.stages and a.steps == b.steps
