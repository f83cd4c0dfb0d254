"""Control-rate video frames of the ALOHA env, the MP4 writer/reader and EpisodeVideo."""

import json

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from rts_torchrl.envs import (
    AlohaBimanualEnv,
    EpisodeVideo,
    Mp4Writer,
    control_hz,
    read_mp4,
    resolve_episodes,
    run_episodes,
    write_mp4,
)

SIZE = (24, 32)


def make_env(max_steps=6, n=3, episodes=None, cameras=(), video_camera="angle", video_size=SIZE,
             **kwargs):
    return AlohaBimanualEnv("transfer_cube", cameras=cameras, max_steps=max_steps, actions_per_step=n,
                            video_camera=video_camera, video_size=video_size,
                            video_episodes=episodes, **kwargs)


def moving_actor(n=3):
    """Joint targets that swing the arms, so that consecutive control frames differ."""
    def act(state):
        target = state.clone()
        target[..., 0] += 0.6  # waist of the left arm
        return target.unsqueeze(-2).expand(*state.shape[:-1], n, 14).clone()

    return TensorDictModule(act, in_keys=[("observation", "state")], out_keys=["action"])


# ------------------------------------------------------------------------ MP4 round trip
def test_mp4_round_trip_keeps_count_size_rate_and_colours(tmp_path):
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200)]
    frames = torch.stack([torch.tensor(c, dtype=torch.uint8).view(3, 1, 1).expand(3, 24, 32)
                          for c in colours for _ in range(4)])
    path = write_mp4(tmp_path / "rgb.mp4", frames, fps=50)
    decoded, fps = read_mp4(path)
    assert decoded.shape == (12, 3, 24, 32) and decoded.dtype == torch.uint8 and fps == 50.0
    # lossy H.264, but flat colours come back within a few levels
    err = (decoded.float() - frames.float()).abs().mean(dim=(1, 2, 3))
    assert err.max() < 6, err
    assert path.read_bytes()[4:8] == b"ftyp"  # an MP4 container
    assert not (tmp_path / "rgb.mp4.part").exists()


def test_odd_sizes_are_padded_to_even_and_hwc_frames_are_accepted(tmp_path):
    frame = torch.full((25, 33, 3), 128, dtype=torch.uint8)  # [H, W, 3]
    decoded, _ = read_mp4(write_mp4(tmp_path / "odd.mp4", [frame] * 3, fps=10))
    assert decoded.shape == (3, 3, 26, 34)


def test_writer_refuses_bad_frames_and_leaves_no_partial_file(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_mp4(tmp_path / "f.mp4", [torch.zeros(3, 8, 8)], fps=10)
    with pytest.raises(ValueError, match="one size"):
        write_mp4(tmp_path / "s.mp4", [torch.zeros(3, 8, 8, dtype=torch.uint8),
                                       torch.zeros(3, 10, 8, dtype=torch.uint8)], fps=10)
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="no frame"):
        Mp4Writer(tmp_path / "e.mp4", fps=10).close()
    with pytest.raises(ValueError, match="fps must be > 0"):
        Mp4Writer(tmp_path / "z.mp4", fps=0)
    with pytest.raises(FileNotFoundError, match="no video"):
        read_mp4(tmp_path / "missing.mp4")


def test_resolve_episodes_counts_negatives_from_the_end():
    assert resolve_episodes([0, 10, -1, 59], 60) == [0, 10, 59]
    with pytest.raises(ValueError, match=r"in \[-3, 2\]"):
        resolve_episodes([-4], 3)


# ------------------------------------------------------------------------ env frames
def test_env_specs_hold_with_video_frames():
    check_env_specs(make_env(seed=0))


def test_env_renders_the_control_rate_only_in_the_episodes_asked_for():
    env = make_env(max_steps=6, n=3, episodes=[1], seed=0)
    assert env.control_hz == control_hz() == 50.0
    actor = moving_actor()
    td = env.reset()
    assert td["video_frames"].shape == (3, 3, *SIZE) and not td["video_frames"].any()  # episode 0
    td = env.rand_step(td)
    assert not td["next", "video_frames"].any()
    env.reset()
    env.reset()  # a second reset: episode 1, rendered
    td = env.reset()  # episode 2: not rendered
    assert not td["video_frames"].any()
    env.set_seed(0)  # ordinals restart with the seed
    env.reset()
    td = env.reset()  # episode 1 again
    first = td["video_frames"]
    assert first.any() and all(torch.equal(first[0], f) for f in first)  # the initial frame n times
    td = env.step(actor(td))
    frames = td["next", "video_frames"]
    assert td["next", "executed_actions"].item() == 3
    # one frame per control action: the arm moves between them
    assert not torch.equal(frames[0], frames[1]) and not torch.equal(frames[1], frames[2])
    assert not torch.equal(first[0], frames[0])


def test_env_without_a_video_camera_has_no_video_entry_and_bad_settings_fail():
    env = AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=2)
    assert "video_frames" not in env.observation_spec.keys()
    with pytest.raises(ValueError, match="valid cameras"):
        AlohaBimanualEnv("transfer_cube", video_camera="fisheye")
    with pytest.raises(ValueError, match="video_size"):
        AlohaBimanualEnv("transfer_cube", video_camera="top", video_size=(4, 4))
    with pytest.raises(ValueError, match="negative"):
        AlohaBimanualEnv("transfer_cube", video_camera="top", video_episodes=[-1])


# ------------------------------------------------------------------------ EpisodeVideo
def test_episode_video_writes_the_chosen_episodes_at_the_control_rate(tmp_path):
    n, steps = 3, 7  # 3 decisions per episode, the last one cut to a single action
    chosen = resolve_episodes([0, -1], 3)
    video = EpisodeVideo(tmp_path, episodes=chosen, fps=control_hz(), prefix="arm")
    env = TransformedEnv(make_env(max_steps=steps, n=n, episodes=chosen), video)
    run = run_episodes(env, moving_actor(n), episodes_per_env=3, seed=5, num_stages=4)
    assert [r.env_episode for r in run.records] == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.glob("*.mp4")) == ["arm_env0_ep0000.mp4",
                                                              "arm_env0_ep0002.mp4"]
    for rec in video.videos:
        frames, fps = read_mp4(rec.path)
        # the initial frame + one per control action executed, decoded by the same library
        assert frames.shape == (steps + 1, 3, *SIZE) and fps == 50.0
        assert (rec.frames, rec.control_steps, rec.height, rec.width) == (steps + 1, steps, *SIZE)
        side = json.loads(rec.path.with_suffix(".json").read_text())
        assert side["path"] == rec.path.name and side["frames"] == steps + 1
        # one entry per decision: the frame it saw, then n frames later the next one
        assert [d["frame"] for d in side["decisions"]] == [0, 3, 6]
        assert all(d["t0"] == 1.0 and d["steered"] is False for d in side["decisions"])
    # the first video frame is the initial state of that episode, as the env rendered it
    check = make_env(max_steps=steps, n=n, episodes=[0], seed=5)
    check.set_seed(5)
    initial = check.reset()["video_frames"][0].float()
    decoded = read_mp4(video.videos[0].path)[0][0].float()
    assert (decoded - initial).abs().mean() < 4


def test_recording_changes_nothing_the_episode_does(tmp_path):
    def run(env):
        recs = run_episodes(env, moving_actor(), episodes_per_env=2, seed=11, num_stages=4).records
        return [(r.initial_state, r.control_steps, r.max_stage, r.success) for r in recs]

    plain = AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=6, actions_per_step=3)
    filmed = TransformedEnv(make_env(max_steps=6, episodes=[0, 1]), EpisodeVideo(tmp_path))
    assert run(plain) == run(filmed)
    assert len(list(tmp_path.glob("*.mp4"))) == 2


def test_episode_video_on_a_serial_batch_films_each_env(tmp_path):
    video = EpisodeVideo(tmp_path, episodes=[1], prefix="b")
    # (a batch needs a non-empty image spec: one tiny policy camera)
    env = TransformedEnv(SerialEnv(2, lambda: make_env(max_steps=3, episodes=[1], cameras=("top",),
                                                       image_size=(8, 8), video_camera="top",
                                                       video_size=(48, 64))), video)
    run_episodes(env, moving_actor(), episodes_per_env=2, seed=2, num_stages=4)
    assert sorted(p.name for p in tmp_path.glob("*.mp4")) == ["b_env0_ep0001.mp4",
                                                              "b_env1_ep0001.mp4"]
    a, b = (read_mp4(tmp_path / f"b_env{i}_ep0001.mp4")[0] for i in (0, 1))
    assert a.shape == b.shape == (4, 3, 48, 64)
    # two envs, two initial states: the cube is elsewhere in the top view
    assert (a[0].float() - b[0].float()).abs().amax() > 30  # codec noise is a few levels


def test_episode_video_validates_its_settings(tmp_path):
    with pytest.raises(ValueError, match="episodes_per_env"):
        EpisodeVideo(tmp_path, episodes=[-1])
    with pytest.raises(ValueError, match="prefix"):
        EpisodeVideo(tmp_path, prefix="a/b")
    with pytest.raises(ValueError, match="fps"):
        EpisodeVideo(tmp_path, fps=0)
    assert EpisodeVideo(tmp_path, episodes=[-1], episodes_per_env=4).episodes == {3}


def test_episode_video_says_which_entry_is_missing(tmp_path):
    env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=2),
                         EpisodeVideo(tmp_path))
    with pytest.raises(KeyError, match="video_camera"):
        env.reset()
    # any per-step image works too: one frame per step
    env = TransformedEnv(AlohaBimanualEnv("transfer_cube", image_size=(16, 16), max_steps=2),
                         EpisodeVideo(tmp_path).set_keys(frames=("observation", "image", "top")))
    env.rollout(2)
    (video,) = env.transform.videos
    assert read_mp4(video.path)[0].shape == (3, 3, 16, 16) and video.control_steps == 2
