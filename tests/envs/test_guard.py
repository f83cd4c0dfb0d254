"""SteeringGuard: exploration share, back-off on credible harm, resume, keys and specs."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rts_torchrl.envs import AlohaBimanualEnv, run_episodes
from rts_torchrl.envs.guard import SteeringGuard, steering_worse_probability


def test_worse_probability_against_the_beta_posteriors():
    g = torch.Generator().manual_seed(0)
    # 0/10 steered vs 5/5 unsteered: steering is credibly worse
    assert steering_worse_probability((0, 10), (5, 5), generator=g) > 0.99
    # the same rates: about one half
    assert abs(steering_worse_probability((6, 12), (3, 6), generator=g) - 0.5) < 0.05
    # steered better: small
    assert steering_worse_probability((9, 10), (1, 5), generator=g) < 0.01
    # the closed form for Beta(1,1) vs Beta(2,1): P(X < Y) = 2/3
    assert abs(steering_worse_probability((0, 0), (1, 1), samples=40000, generator=g) - 2 / 3) < 0.01
    with pytest.raises(ValueError, match="bad counts"):
        steering_worse_probability((3, 2), (0, 0))


def test_exploration_share_and_back_off_then_resume():
    check_env_specs(TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=1),
                                   SteeringGuard()))
    guard = SteeringGuard(explore=0.25, backoff_share=0.25, min_episodes=4, seed=3)
    env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=1), guard)
    still = TensorDictModule(lambda s: torch.zeros(14), in_keys=[("observation", "state")],
                             out_keys=["action"])
    run = run_episodes(env, still, episodes_per_env=80, seed=0, num_stages=4)
    steered, unsteered = guard.counts()["steered"][1], guard.counts()["unsteered"][1]
    assert len(run.records) == 80 and steered + unsteered == 80
    assert 0.6 < steered / 80 < 0.9  # about 1 - explore
    assert not guard.backed_off and guard.history == []  # equal (zero) success: no back-off


def _run(guard, outcome, episodes):
    """``episodes`` episodes whose success is ``outcome[steered]``; returns the flags."""
    flags = []
    for _ in range(episodes):
        steer = guard.start_episode(0)
        flags.append(steer)
        guard.end_episode(0, outcome[steer])
    return flags


def test_back_off_when_steered_episodes_fail_and_resume_when_they_recover():
    changes = []
    guard = SteeringGuard(explore=0.5, backoff_share=0.5, min_episodes=3, seed=0,
                          on_change=changes.append)
    # phase 1: steered episodes fail, unsteered ones succeed -> back off
    flags = _run(guard, {True: False, False: True}, 16)
    assert guard.backed_off and changes[0]["reason"].startswith("back off")
    first = changes[0]
    assert first["p_worse"] > 0.9 and first["steered_share"] == 0.5
    # it needed min_episodes of each kind, and the counts it logged are those episodes
    assert first["steered"] == (0, sum(flags[: first["episode"]]))
    assert first["unsteered"][0] == first["unsteered"][1] >= 3
    # phase 2: steered episodes succeed, unsteered ones fail -> steer again
    _run(guard, {True: True, False: False}, 60)
    assert not guard.backed_off and changes[-1]["reason"].startswith("resume")
    assert changes[-1]["p_worse"] < 0.5 and guard.steered_share == 0.5


def test_bad_settings_and_renamed_keys():
    with pytest.raises(ValueError, match="explore must be in"):
        SteeringGuard(explore=1.5)
    with pytest.raises(ValueError, match="resume_at"):
        SteeringGuard(backoff_at=0.5, resume_at=0.8)
    guard = SteeringGuard().set_keys(steer=("mine", "steer"))
    env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=1), guard)
    td = env.reset()
    assert ("mine", "steer") in td.keys(True) and ("rts", "steer") not in td.keys(True)
    check_env_specs(env)
