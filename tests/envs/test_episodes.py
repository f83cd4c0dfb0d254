"""DecisionNoise: per-episode noise streams that do not depend on earlier episodes' lengths."""

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv

from rts_torchrl.envs import DecisionNoise
from rts_torchrl.envs.episodes import episode_noise_seed

SHAPE = (3, 2)


def expected(seed, env, episode, n):
    """The first ``n`` draws of episode ``episode`` of env ``env``, by hand."""
    gen = torch.Generator().manual_seed(episode_noise_seed(seed, env, episode))
    return [torch.randn(SHAPE, generator=gen) for _ in range(n)]


def run_episode(env, steps):
    td = env.reset()
    noise = [td["rts", "noise"].clone()]
    for _ in range(steps):
        td = env.step(td.set("action", env.action_spec.rand()))["next"]
        noise.append(td["rts", "noise"].clone())
    return noise


def test_each_episode_draws_its_own_stream_whatever_ran_before():
    streams = []
    for first_length in (2, 5):
        env = TransformedEnv(ToyVLAEnv(), DecisionNoise(SHAPE, seed=7))
        run_episode(env, first_length)
        streams.append(run_episode(env, 4))
    # episode 1 sees the same numbers after an episode 0 of 2 or of 5 steps
    for a, b, c in zip(*streams, expected(7, 0, 1, 5)):
        assert torch.equal(a, b) and torch.equal(a, c)
    # and other numbers than episode 0 or another seed
    assert not torch.equal(streams[0][0], expected(7, 0, 0, 1)[0])
    assert not torch.equal(streams[0][0], expected(8, 0, 1, 1)[0])


def test_a_partial_reset_leaves_the_other_envs_stream_alone():
    env = TransformedEnv(SerialEnv(2, ToyVLAEnv), DecisionNoise(SHAPE, seed=0))
    td = env.reset()
    assert td["rts", "noise"].shape == (2, *SHAPE)
    td = env.step(td.set("action", env.action_spec.rand()))["next"]
    pending = td["rts", "noise"][0].clone()
    # only env 1 restarts: env 0 keeps its pending noise, env 1 starts its episode 1
    td.set("_reset", torch.tensor([[False], [True]]))
    out = env.reset(td)
    assert torch.equal(out["rts", "noise"][0], pending)
    assert torch.equal(out["rts", "noise"][1], expected(0, 1, 1, 1)[0])
    # env 0's next draw is the third of its episode 0, as if env 1 had not reset
    out = env.step(out.set("action", env.action_spec.rand()))["next"]
    assert torch.equal(out["rts", "noise"][0], expected(0, 0, 0, 3)[2])
    assert torch.equal(out["rts", "noise"][1], expected(0, 1, 1, 2)[1])


def test_keys_follow_renames_and_bad_shapes_are_refused():
    env = TransformedEnv(ToyVLAEnv(), DecisionNoise(SHAPE, seed=0).set_keys(noise=("mine", "eps")))
    td = env.reset()
    assert ("mine", "eps") in td.keys(True) and ("rts", "noise") not in td.keys(True)
    assert ("mine", "eps") in env.observation_spec.keys(True)
    with pytest.raises(ValueError, match=r"\(H, A\)"):
        DecisionNoise((3,), seed=0)
