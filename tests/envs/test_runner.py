"""The one episode loop (run_episodes on TorchRL's Collector) and its episode transforms."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import SerialEnv, TransformedEnv

from rts_torchrl.envs import AlohaBimanualEnv
from rts_torchrl.envs.episodes import EpisodeFrames, EpisodeStatistics
from rts_torchrl.envs.runner import DemonstratorActor, run_episodes


def still_actor():
    return TensorDictModule(lambda s: torch.zeros(*s.shape[:-1], 14), in_keys=[("observation", "state")],
                            out_keys=["action"])


def make_env(max_steps=3, cameras=(), **kwargs):
    return AlohaBimanualEnv("transfer_cube", cameras=cameras, max_steps=max_steps, **kwargs)


def test_one_seed_means_the_same_initial_states_and_episodes_differ():
    env = make_env()
    a = run_episodes(env, still_actor(), episodes_per_env=3, seed=7, num_stages=4).records
    b = run_episodes(env, still_actor(), episodes_per_env=2, seed=7, num_stages=4).records
    c = run_episodes(env, still_actor(), episodes_per_env=1, seed=8, num_stages=4).records
    assert [r.env_episode for r in a] == [0, 1, 2] and [r.episode for r in a] == [0, 1, 2]
    # the k-th episode of a seed starts where it does in any run of that seed
    assert [r.initial_state for r in a[:2]] == [r.initial_state for r in b]
    assert len({tuple(r.initial_state) for r in a}) == 3
    assert c[0].initial_state != a[0].initial_state
    # the convention is TorchRL's: seed the env once, every reset draws the next state
    fresh = make_env()
    fresh.set_seed(7)
    first = fresh.reset()["observation", "env_state"].reshape(-1).tolist()
    second = fresh.reset()["observation", "env_state"].reshape(-1).tolist()
    assert [first, second] == [r.initial_state for r in a[:2]]


def test_statistics_count_steps_decisions_and_stages():
    env = make_env(max_steps=25, actions_per_step=10)
    run = run_episodes(env, TensorDictModule(lambda s: torch.zeros(10, 14),
                                             in_keys=[("observation", "state")], out_keys=["action"]),
                       episodes_per_env=1, seed=0, num_stages=4, arm="still")
    (rec,) = run.records
    # 25 control steps at 10 per decision: 3 decisions, the last one cut to 5 actions
    assert (rec.arm, rec.control_steps, rec.decisions) == ("still", 25, 3)
    assert not rec.success and rec.max_stage == 0 and rec.completion == 0.0
    # without a steered actor: no prior, t0 = 1 (the base sampler), no latency, no memory
    assert (rec.prior_fraction, rec.mean_t0, rec.latency_s, rec.memory_size, rec.committed,
            rec.score) == (0.0, 1.0, 0.0, 0, False, -1.0)
    assert len(rec.initial_state) == 7


def test_batched_env_records_each_env_and_stops_at_the_quota():
    env = SerialEnv(2, lambda: make_env(max_steps=2, cameras=("top",), image_size=(8, 8)))
    seen = []
    run = run_episodes(env, still_actor(), episodes_per_env=2, seed=3, num_stages=4,
                       on_episode=seen.append, keep=["action", ("next", "observation", "state")])
    recs = run.records
    assert seen == recs and len(recs) == 4
    assert sorted((r.env, r.env_episode) for r in recs) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert len({tuple(r.initial_state) for r in recs}) == 4
    assert [td["action"].shape for td in run.rollouts] == [torch.Size([2, 14])] * 4
    assert run.rollouts[0]["next", "observation", "state"].shape == (2, 14)


def test_success_comes_from_the_env_and_the_scripted_demonstrator_runs_as_an_actor():
    from rts_torchrl.envs.scripted import ScriptedTransferCube

    env = make_env(max_steps=400, action_mode="ee")
    run = run_episodes(env, DemonstratorActor(ScriptedTransferCube()), episodes_per_env=2, seed=0,
                       num_stages=4, keep=["action"])
    assert [r.success for r in run.records] == [True, True]
    assert all(r.max_stage == 4 and r.completion == 1.0 for r in run.records)
    # the demonstrator was re-planned at the second episode (a different layout)
    assert run.records[0].initial_state != run.records[1].initial_state
    assert [td.shape[0] for td in run.rollouts] == [r.control_steps for r in run.records]


def test_statistics_keys_follow_renames_and_the_parent_done_key():
    from torchrl.envs import RenameTransform

    stats = EpisodeStatistics(num_stages=4)
    with pytest.raises(ValueError, match="valid keys"):
        stats.set_keys(stagez="x")
    env = TransformedEnv(make_env(max_steps=2), RenameTransform(["stage"], ["progress"],
                                                                create_copy=True))
    stats.set_keys(stage="progress")
    run = run_episodes(env, still_actor(), episodes_per_env=1, seed=0, statistics=stats)
    assert run.records[0].control_steps == 2
    with pytest.raises(ValueError, match="num_stages must be"):
        EpisodeStatistics(num_stages=0)
    with pytest.raises(ValueError, match="episodes_per_env must be"):
        run_episodes(env, still_actor(), episodes_per_env=0, seed=0, num_stages=4)
    with pytest.raises(ValueError, match="num_stages"):
        run_episodes(env, still_actor(), episodes_per_env=1, seed=0)


def test_episode_frames_keep_reset_and_step_frames_per_episode():
    frames = EpisodeFrames(["top"])
    env = TransformedEnv(make_env(max_steps=3, cameras=("top",), image_size=(24, 32)), frames)
    run = run_episodes(env, still_actor(), episodes_per_env=2, seed=1, num_stages=4)
    assert len(frames.episodes) == 2 and len(run.records) == 2
    for ep in frames.episodes:
        assert ep["frames"]["top"].shape == (4, 3, 24, 32) and ep["frames"]["top"].dtype == torch.uint8
        assert ep["stages"].tolist() == [0, 0, 0, 0]
    # different layouts: different first frames
    assert not torch.equal(frames.episodes[0]["frames"]["top"][0], frames.episodes[1]["frames"]["top"][0])
    with pytest.raises(ValueError, match="at least one camera"):
        EpisodeFrames([])
