"""make_fetch_env (TorchRL GymEnv over gymnasium-robotics Fetch) and the scripted demonstrator."""

import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from rts_torchrl.envs.fetch import (
    DESIRED_GOAL,
    GRIP_POS,
    OBJECT_POS,
    ScriptedFetchPickAndPlace,
    make_fetch_env,
)

pytest.importorskip("gymnasium_robotics")

STATE = ("observation", "state")
INSTRUCTION = "pick up the block and place it at the target"


@pytest.fixture(scope="module")
def env():
    env = make_fetch_env(seed=0)
    yield env
    env.close()


def test_check_env_specs(env):
    check_env_specs(env)


def test_keys_and_specs(env):
    td = env.reset()
    assert td[STATE].shape == (31,) and td[STATE].dtype == torch.float32
    assert td["success"].shape == (1,) and td["success"].dtype == torch.bool
    assert not td["success"].item()
    assert td["language_instruction"] == INSTRUCTION
    assert env.action_spec.shape == (4,)
    assert torch.equal(env.action_spec.space.low, -torch.ones(4))
    # achieved_goal is the object position.
    assert torch.equal(td[STATE][25:28], td[STATE][OBJECT_POS])
    step = env.rand_step(td)
    assert step["next", "language_instruction"] == INSTRUCTION
    assert step["next", "step_count"].item() == 1


@pytest.mark.parametrize("task, dim", [("FetchReach-v4", 16), ("FetchPushDense-v4", 31)])
def test_other_tasks(task, dim):
    env = make_fetch_env(task, seed=0)
    check_env_specs(env)
    assert env.reset()[STATE].shape == (dim,)


def test_unknown_task():
    with pytest.raises(ValueError, match="unknown Fetch task"):
        make_fetch_env("FetchPickAndPlace-v0")
    with pytest.raises(ValueError, match="max_steps"):
        make_fetch_env(max_steps=0)


def test_seeded_resets_are_reproducible():
    a = make_fetch_env(seed=7).reset()[STATE]
    b = make_fetch_env(seed=7).reset()[STATE]
    c = make_fetch_env(seed=8).reset()[STATE]
    assert torch.equal(a, b)
    assert not torch.equal(a[DESIRED_GOAL], c[DESIRED_GOAL])
    env = make_fetch_env()
    env.set_seed(7)
    assert torch.equal(env.reset()[STATE], a)
    # The episodes that follow are reproducible too (deterministic physics).
    env.set_seed(3)
    first = env.rollout(15, ScriptedFetchPickAndPlace().as_policy())
    env.set_seed(3)
    second = env.rollout(15, ScriptedFetchPickAndPlace().as_policy())
    assert torch.equal(first["next", STATE], second["next", STATE])


def test_truncation_at_max_steps():
    env = make_fetch_env(seed=0, max_steps=7)
    rollout = env.rollout(20)
    assert rollout.shape == (7,)
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "truncated"][:-1].any()
    assert not rollout["next", "terminated"].any()


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_demonstrator_succeeds(env, seed):
    env.set_seed(seed)
    rollout = env.rollout(50, ScriptedFetchPickAndPlace().as_policy())
    assert rollout.shape == (50,)
    assert rollout["next", "success"][-1].item()
    state = rollout["next", STATE][-1]
    assert (state[OBJECT_POS] - state[DESIRED_GOAL]).norm() < 0.05
    actions = rollout["action"]
    assert actions.abs().max() <= 1.0


def test_demonstrator_is_batched():
    policy = ScriptedFetchPickAndPlace()
    state = make_fetch_env(seed=0).reset()[STATE]
    batch = state.expand(3, 2, 31)
    out = policy.action(batch)
    assert out.shape == (3, 2, 4)
    assert torch.equal(out[1, 1], policy.action(state))
    # Far from the block, with closed fingers: open them and head for the block.
    action = policy.action(state)
    assert action[3] == 1.0
    towards = state[OBJECT_POS] - state[GRIP_POS]
    assert torch.sign(action[:2]).eq(torch.sign(towards[:2])).all()
    with pytest.raises(ValueError, match="31-D"):
        policy.action(torch.zeros(16))


def test_serial_env():
    env = SerialEnv(2, make_fetch_env)
    try:
        check_env_specs(env)
        env.set_seed(11)
        rollout = env.rollout(50, ScriptedFetchPickAndPlace().as_policy())
        assert rollout.shape == (2, 50)
        assert rollout["next", "success"][:, -1].all()
        # The two copies got different seeds.
        assert not torch.equal(rollout[0, 0][STATE], rollout[1, 0][STATE])
    finally:
        env.close()
