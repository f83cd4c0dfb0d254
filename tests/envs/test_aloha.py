"""One battery over every ALOHA task and action mode, plus the deployment shifts."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from rts_torchrl.envs import AlohaBimanualEnv, DeploymentShift

CASES = [(task, mode) for task in ("transfer_cube", "insertion") for mode in ("joint", "ee")]


def make(task="transfer_cube", mode="joint", **kw):
    kw.setdefault("cameras", ("top",))
    kw.setdefault("image_size", (48, 64))
    return AlohaBimanualEnv(task, action_mode=mode, **kw)


def hold_action(env, td):
    """An action that holds the current pose (joint mode) or mocap pose (ee mode)."""
    if env.action_mode == "joint":
        return td["observation", "state"].clone()
    left = [-0.31718881, 0.5, 0.29525084, 0, 0, 0, 1.0]
    right = [0.31718881, 0.49999888, 0.29525084, 0, 0, 0, 1.0]
    return torch.tensor(left + right, dtype=torch.float32)


@pytest.mark.parametrize("task,mode", CASES)
class TestBattery:
    def test_specs(self, task, mode):
        check_env_specs(make(task, mode, seed=0))

    def test_seeded_reset_reproduces(self, task, mode):
        a, b = make(task, mode, seed=3), make(task, mode, seed=3)
        ta, tb = a.reset(), b.reset()
        assert torch.equal(ta["observation", "env_state"], tb["observation", "env_state"])
        assert torch.equal(ta["observation", "state"], tb["observation", "state"])
        assert torch.equal(ta["observation", "image", "top"], tb["observation", "image", "top"])
        other = make(task, mode, seed=4).reset()
        assert not torch.equal(ta["observation", "env_state"], other["observation", "env_state"])

    def test_same_seed_same_trajectory_and_no_shared_memory(self, task, mode):
        runs = []
        for _ in range(2):
            env = make(task, mode, seed=1)
            td = env.reset()
            states, frames = [], []
            for _ in range(5):
                td["action"] = hold_action(env, td)
                td = env.step(td)["next"]
                states.append(td["observation", "state"])
                frames.append(td["observation", "image", "top"])
            runs.append((states, frames))
        for s0, s1 in zip(runs[0][0], runs[1][0]):
            assert torch.equal(s0, s1)
            assert torch.isfinite(s0).all()
        # frames of consecutive steps are distinct tensors (nothing reused in place)
        f = runs[0][1]
        assert f[0].data_ptr() != f[1].data_ptr()

    def test_bad_action_raises_and_env_stays_usable(self, task, mode):
        env = make(task, mode, seed=0)
        td = env.reset()
        td["action"] = torch.full((14,), float("nan"))
        with pytest.raises(ValueError, match="NaN or Inf"):
            env.step(td)
        td["action"] = torch.zeros(13)
        with pytest.raises(ValueError, match="shape"):
            env._step(td)
        td = env.reset()
        td["action"] = hold_action(env, td)
        out = env.step(td)
        assert torch.isfinite(out["next", "observation", "state"]).all()


def test_unstable_physics_truncates_the_episode_and_reset_recovers():
    env = make(seed=0, cameras=())
    td = env.reset()
    env._physics.data.qvel[:] = np.nan  # force dm_control's PhysicsError on the next step
    td["action"] = hold_action(env, td)
    with pytest.warns(RuntimeWarning, match="truncated"):
        out = env.step(td)["next"]
    assert bool(out["truncated"]) and bool(out["done"]) and not bool(out["terminated"])
    td = env.reset()
    assert torch.isfinite(td["observation", "state"]).all()
    td["action"] = hold_action(env, td)
    assert not bool(env.step(td)["next", "done"])


def test_out_of_bounds_actions_are_clipped_to_the_spec():
    env = make(seed=0)
    td = env.reset()
    high = env.action_spec.space.high
    td["action"] = high + 10.0
    a = env.step(td.clone())["next", "observation", "state"]
    env2 = make(seed=0)
    td2 = env2.reset()
    td2["action"] = high.clone()
    b = env2.step(td2)["next", "observation", "state"]
    assert torch.equal(a, b)


def test_chunked_steps_render_once_and_match_single_steps():
    single, chunked = make(seed=2), make(seed=2, actions_per_step=5)
    ts, tc = single.reset(), chunked.reset()
    hold = hold_action(single, ts)
    for _ in range(5):
        ts["action"] = hold
        ts = single.step(ts)["next"]
    tc["action"] = hold.expand(5, 14).clone()
    tc = chunked.step(tc)["next"]
    assert torch.equal(ts["observation", "state"], tc["observation", "state"])
    assert torch.equal(ts["observation", "image", "top"], tc["observation", "image", "top"])
    assert chunked._step_count == 5


def test_truncation_and_done_flags():
    env = make(seed=0, max_steps=3, cameras=())
    td = env.reset()
    for i in range(3):
        td["action"] = hold_action(env, td)
        td = env.step(td)
        done = bool(td["next", "done"])
        assert done == (i == 2)
        assert bool(td["next", "truncated"]) == (i == 2)
        assert not bool(td["next", "terminated"])
        td = td["next"]


def test_only_requested_cameras_are_rendered():
    env = make(cameras=("left_wrist", "right_wrist"), seed=0)
    td = env.reset()
    assert set(td["observation", "image"].keys()) == {"left_wrist", "right_wrist"}
    none = make(cameras=(), seed=0).reset()
    assert len(list(none["observation", "image"].keys())) == 0


def test_batched_with_serial_and_parallel_env():
    serial = SerialEnv(2, lambda: make(cameras=("top",), seed=0))
    serial.set_seed(5)
    r = serial.rollout(3)
    assert r["observation", "image", "top"].shape == (2, 3, 3, 48, 64)
    assert not torch.equal(r["observation", "env_state"][0, 0], r["observation", "env_state"][1, 0])
    serial.close()
    par = ParallelEnv(2, functools.partial(make, cameras=("top",), seed=0), mp_start_method="spawn")
    try:
        par.set_seed(5)
        rp = par.rollout(3)
        # the same seeds give the same initial layouts in both batched envs
        assert torch.equal(rp["observation", "env_state"][:, 0], r["observation", "env_state"][:, 0])
    finally:
        par.close()


def test_unknown_task_camera_and_mode():
    with pytest.raises(ValueError, match="valid tasks"):
        AlohaBimanualEnv("stack_blocks")
    with pytest.raises(ValueError, match="valid cameras"):
        AlohaBimanualEnv(cameras=("side",))
    with pytest.raises(ValueError, match="action_mode"):
        AlohaBimanualEnv(action_mode="torque")


class TestShifts:
    def test_camera_shift_changes_the_top_image_only(self):
        base = make(seed=0, cameras=("top", "left_wrist")).reset()
        moved = make(seed=0, cameras=("top", "left_wrist"),
                     shift={"camera": 1.0}).reset()
        diff = (base["observation", "image", "top"].float()
                - moved["observation", "image", "top"].float()).abs().mean()
        assert diff > 5.0
        assert torch.equal(base["observation", "image", "left_wrist"],
                           moved["observation", "image", "left_wrist"])

    def test_layout_region_is_respected(self):
        shift = DeploymentShift("layout", 0.1, seed=3)
        env = make(seed=0, cameras=(), shift=shift)
        low, high = shift.region(np.array([0.0, 0.4, 0.05]), np.array([0.2, 0.6, 0.05]))
        np.testing.assert_allclose(high[:2] - low[:2], [0.02, 0.02])
        xs = []
        for _ in range(20):
            pos = env.reset()["observation", "env_state"][:3].double().numpy()
            assert np.all(pos[:2] >= low[:2] - 1e-6) and np.all(pos[:2] <= high[:2] + 1e-6)
            xs.append(pos)
        assert np.ptp(np.stack(xs)[:, 0]) > 0  # still random inside the region

    def test_actuation_bias_shows_in_joint_positions(self):
        shift = DeploymentShift("actuation_bias", 0.1, seed=1)
        a, b = make(seed=0, cameras=()), make(seed=0, cameras=(), shift=shift)
        ta, tb = a.reset(), b.reset()
        hold = ta["observation", "state"].clone()
        for _ in range(40):
            ta["action"], tb["action"] = hold, hold
            ta, tb = a.step(ta)["next"], b.step(tb)["next"]
        delta = (tb["observation", "state"] - ta["observation", "state"]).double().numpy()
        expected = shift.bias(12)
        arm = np.concatenate([delta[:6], delta[7:13]])
        # the arm settles near command + bias: same sign, roughly the magnitude
        assert np.all(np.sign(arm) == np.sign(expected))
        assert np.abs(arm - expected).max() < 0.05

    def test_lighting_changes_the_image(self):
        a = make(seed=0).reset()["observation", "image", "top"].float()
        b = make(seed=0, shift={"lighting": 1.0}).reset()["observation", "image", "top"].float()
        assert (a - b).abs().mean() > 5.0

    def test_shift_validation_lists_valid_names(self):
        with pytest.raises(ValueError, match="valid shifts are"):
            make(shift={"fog": 0.2})
        with pytest.raises(ValueError, match="magnitude"):
            make(shift={"actuation_bias": 0.5})

    def test_shift_is_reproducible_from_its_seed(self):
        a = DeploymentShift("camera", 0.5, seed=7).camera_offset()
        b = DeploymentShift("camera", 0.5, seed=7).camera_offset()
        c = DeploymentShift("camera", 0.5, seed=8).camera_offset()
        assert np.array_equal(a[0], b[0]) and not np.array_equal(a[0], c[0])
