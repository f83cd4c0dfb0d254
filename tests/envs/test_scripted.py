"""Scripted demonstrators: EE success on fixed seeds, joint replay, plan and API contracts."""

import numpy as np
import pytest
import torch

from rts_torchrl.envs import AlohaBimanualEnv, as_policy, get_task
from rts_torchrl.envs.scripted import (
    LEFT_START,
    RIGHT_START,
    Demonstrator,
    JointReplay,
    JointReplayDemonstrator,
    ScriptedInsertion,
    ScriptedTransferCube,
    Waypoint,
    interpolate_waypoints,
    record_joint_trajectory,
    run_episode,
)
from rts_torchrl.functional.so3 import quat_from_rotvec, quat_to_rotvec

TASKS = ("transfer_cube", "insertion")


@pytest.fixture(scope="module")
def ee_envs():
    envs = {t: AlohaBimanualEnv(t, action_mode="ee", cameras=()) for t in TASKS}
    yield envs
    for env in envs.values():
        env.close()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("seed", [0, 7, 123])
def test_ee_demonstrator_succeeds(ee_envs, task, seed):
    result = run_episode(ee_envs[task], get_task(task).demonstrator(), seed=seed)
    assert result.success and result.stage == 4
    assert result.steps < 400
    assert result.states.shape == (result.steps, 14)


@pytest.mark.parametrize("task,seed", [("transfer_cube", 3), ("insertion", 5)])
def test_joint_replay_succeeds(task, seed):
    demo = record_joint_trajectory(task, seed)
    assert demo.success and demo.task == task and demo.seed == seed
    assert demo.actions.shape == demo.ee_actions.shape == (400, 14)
    # Gripper entries are the commanded openings; arm entries are reached joint positions.
    assert torch.equal(demo.actions[:, [6, 13]], demo.ee_actions[:, [6, 13]])
    assert bool(torch.isfinite(demo.actions).all())
    env = AlohaBimanualEnv(task, action_mode="joint", cameras=())
    result = run_episode(env, JointReplay(demo), seed=seed)
    assert result.success


def test_replay_refuses_another_layout():
    demo = record_joint_trajectory("transfer_cube", 0, max_steps=5)
    env = AlohaBimanualEnv("transfer_cube", action_mode="joint", cameras=())
    env.set_seed(1)
    with pytest.raises(ValueError, match="layout"):
        JointReplay(demo).reset(env.reset())
    env.set_seed(0)
    replay = JointReplay(demo, gain=0.0)
    replay.reset(env.reset())
    for t in range(7):  # past the end: the last target is held
        assert torch.equal(replay(), demo.actions[min(t, 4)])


def test_policy_needs_reset_and_chunks_actions():
    with pytest.raises(RuntimeError, match="reset"):
        ScriptedTransferCube()(None)
    env = AlohaBimanualEnv("insertion", action_mode="ee", cameras=(), actions_per_step=5, seed=0)
    td = env.reset()
    policy = ScriptedInsertion(actions_per_step=5, gain=0.0, rot_gain=0.0)
    policy.reset(td)
    plan = ScriptedInsertion.actions(td["observation", "env_state"])
    chunk = policy(td)
    assert chunk.shape == (5, 14) and torch.equal(chunk, plan[:5])
    td["action"] = chunk
    assert env.step(td)["next", "stage"].item() == 0
    for _ in range(80):
        chunk = policy(None)  # no observation: the plan as it stands
    assert torch.equal(chunk, plan[-1:].expand(5, 14))  # past the horizon: held


@pytest.mark.parametrize("task", TASKS)
def test_plans_stay_inside_the_action_bounds(task):
    env = AlohaBimanualEnv(task, action_mode="ee", cameras=())
    low, high = env.action_spec.space.low, env.action_spec.space.high
    for seed in range(5):
        env.set_seed(seed)
        plan = get_task(task).demonstrator.actions(env.reset()["observation", "env_state"])
        assert plan.shape == (400, 14)
        assert bool(((plan >= low) & (plan <= high)).all())


def test_start_poses_are_what_the_start_joints_reach():
    env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=(), seed=0)
    td = env.reset()
    policy = ScriptedTransferCube()
    policy.reset(td)
    (left, _), (right, _) = policy._kin.mocap_pose(td["observation", "state"].double().numpy())
    np.testing.assert_allclose(left, LEFT_START, atol=1e-6)
    np.testing.assert_allclose(right, RIGHT_START, atol=1e-6)


def test_interpolation_slerps_and_follows_the_heading():
    q = quat_from_rotvec(torch.tensor([0.0, 1.2, 0.0], dtype=torch.float64))
    wps = [Waypoint(0, (0.0, 0.5, 0.2), gripper=0.0), Waypoint(10, (0.2, 0.5, 0.2), (0.0, 1.2, 0.0))]
    out = interpolate_waypoints(wps, 11)
    np.testing.assert_allclose(out[5, 3:6], [0.0, 0.6, 0.0], atol=1e-9)
    np.testing.assert_allclose(out[10, 3:6], quat_to_rotvec(q).numpy(), atol=1e-9)
    assert out[5, 6] == pytest.approx(0.5)
    # Relative to the left arm's heading: on its base line (y = 0.5) nothing turns...
    np.testing.assert_allclose(interpolate_waypoints(wps, 11, heading_arm="left"), out, atol=1e-9)
    # ...off it, the orientation turns about the vertical toward the point.
    off = [Waypoint(0, (-0.169, 0.8, 0.2))]
    turned = interpolate_waypoints(off, 1, heading_arm="left")[0, 3:6]
    np.testing.assert_allclose(turned, [0.0, 0.0, np.pi / 4], atol=1e-9)
    with pytest.raises(ValueError, match="duplicate"):
        interpolate_waypoints([Waypoint(3, (0, 0, 0)), Waypoint(3, (1, 0, 0))], 5)


def test_every_demonstrator_follows_the_one_protocol():
    from rts_torchrl.envs import ScriptedFetchPickAndPlace
    from rts_torchrl.envs.demos import make_demonstrator

    demos = [ScriptedTransferCube(), ScriptedInsertion(), ScriptedFetchPickAndPlace(),
             make_demonstrator("transfer_cube", "joint"), make_demonstrator("insertion", "ee")]
    assert all(isinstance(d, Demonstrator) for d in demos)
    assert isinstance(demos[3], JointReplayDemonstrator)
    with pytest.raises(TypeError, match="not a Demonstrator"):
        as_policy(object())


def test_joint_demonstrator_replays_the_ee_script_of_the_episode_seed():
    env = AlohaBimanualEnv("transfer_cube", action_mode="joint", cameras=(), max_steps=6)
    demo = JointReplayDemonstrator("transfer_cube", {"max_steps": 6})
    env.set_seed(3)
    td = env.reset()
    with pytest.raises(ValueError, match="seed"):
        demo.reset(td)
    demo.reset(td, seed=3)
    expected = record_joint_trajectory("transfer_cube", 3, max_steps=6).actions
    assert torch.equal(demo.replay.trajectory.actions, expected)
    traj = env.rollout(6, as_policy(demo), tensordict=td, auto_reset=False)
    assert traj.shape == (6,)
    # the first target is the recorded joint state after step 0, servoed by the replay gain
    first = expected[0].clone()
    err = first - td["observation", "state"]
    err[[6, 13]] = 0.0
    assert torch.allclose(traj["action"][0], first + err)
