"""Demo recording: manifest, round trip, refusal to overwrite, interrupted runs."""

import json

import pytest
import torch

from rts_torchrl.envs import AlohaBimanualEnv, DemoDataset, record_demos


def make_env():
    return AlohaBimanualEnv("transfer_cube", cameras=("top", "left_wrist"), image_size=(24, 32),
                            max_steps=12)


class HoldPose:
    """Holds the initial joint pose, plus a per-step ramp on the left waist so actions differ."""

    def __init__(self, interrupt_at=None):
        self.calls = 0
        self.interrupt_at = interrupt_at

    def reset(self, td, *, seed=None):
        self.pose = td["observation", "state"].clone()
        self.t = 0

    def __call__(self, td):
        self.calls += 1
        if self.interrupt_at is not None and self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        action = self.pose.clone()
        action[0] += 0.01 * self.t
        self.t += 1
        return action


def test_round_trip_and_manifest(tmp_path):
    out = tmp_path / "demos"
    manifest = record_demos(make_env, HoldPose(), 3, out, seed=5, keep_failures=True, progress=False)
    assert manifest["num_episodes"] == 3 and manifest["num_steps"] == 36
    assert manifest["cameras"] == ["top", "left_wrist"] and manifest["image_size"] == [24, 32]
    assert [e["seed"] for e in manifest["episodes"]] == [5, 6, 7]
    assert json.loads((out / "manifest.json").read_text()) == manifest
    data = DemoDataset(out)
    assert len(data) == 36 and data.num_episodes == 3
    ep = data.episode(1)
    assert ep["step"].tolist() == list(range(12))
    assert torch.allclose(ep["action"][:, 0] - ep["action"][0, 0], 0.01 * torch.arange(12.0), atol=1e-6)
    # the stored first frame is the frame a fresh env shows for that seed
    env = make_env()
    env.set_seed(6)
    first = env.reset()
    assert torch.equal(ep["observation", "image", "top"][0], first["observation", "image", "top"])
    assert torch.equal(ep["observation", "state"][0], first["observation", "state"])


def test_only_successes_by_default(tmp_path):
    manifest = record_demos(make_env, HoldPose(), 2, tmp_path / "d", progress=False, max_attempts=3)
    # holding still never succeeds: nothing is stored, every attempt counted
    assert manifest["num_episodes"] == 0 and manifest["attempts"] == 3 and manifest["successes"] == 0
    assert len(DemoDataset(tmp_path / "d")) == 0


def test_refuses_existing_dataset_unless_overwrite(tmp_path):
    out = tmp_path / "demos"
    record_demos(make_env, HoldPose(), 1, out, keep_failures=True, progress=False)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        record_demos(make_env, HoldPose(), 1, out, keep_failures=True, progress=False)
    manifest = record_demos(make_env, HoldPose(), 2, out, keep_failures=True, overwrite=True,
                            progress=False)
    assert manifest["num_episodes"] == 2


def test_interrupted_run_keeps_only_whole_episodes(tmp_path):
    out = tmp_path / "demos"
    # 12 policy calls per episode: interrupt in the middle of the third episode
    with pytest.raises(KeyboardInterrupt):
        record_demos(make_env, HoldPose(interrupt_at=30), 5, out, keep_failures=True, progress=False)
    data = DemoDataset(out)
    assert data.num_episodes == 2 and len(data) == 24
    assert data.episode(1)["episode"].unique().tolist() == [1]


def test_demos_config_validates_each_field():
    from rts_torchrl.envs import DemosConfig

    cfg = DemosConfig(task="insertion", cameras="top,left_wrist", image_size="64x96", shift="default")
    assert cfg.cameras == ["top", "left_wrist"] and cfg.image_size == [64, 96]
    for field, value, match in (("task", "stack", "DemosConfig.task: unknown task 'stack'"),
                                ("episodes", 0, "DemosConfig.episodes must be >= 1"),
                                ("action_mode", "torque", "DemosConfig.action_mode must be one of"),
                                ("cameras", ["side"], "DemosConfig.cameras must name"),
                                ("image_size", [4, 4], "DemosConfig.image_size must be"),
                                ("shift", "fog", "DemosConfig.shift: "),
                                ("max_steps", 0, "DemosConfig.max_steps must be >= 1")):
        with pytest.raises(ValueError, match=match):
            DemosConfig(**{field: value})


def test_run_demos_records_the_registered_demonstrator(tmp_path):
    from rts_torchrl.envs import DemosConfig, run_demos

    cfg = DemosConfig(task="transfer_cube", episodes=1, out=str(tmp_path / "d"), cameras=["top"],
                      image_size=[24, 32], shift="layout=0.5", shift_seed=2, seed=4)
    manifest = run_demos(cfg, progress=False)
    assert manifest["num_episodes"] == 1 and manifest["successes"] == 1
    assert manifest["shift"] == [{"name": "layout", "magnitude": 0.5, "seed": 2}]
    assert manifest["episodes"][0]["seed"] == 4 and manifest["action_mode"] == "ee"
    assert json.loads((tmp_path / "d" / "manifest.json").read_text()) == manifest
    with pytest.raises(FileExistsError, match="overwrite=true"):
        run_demos(cfg, progress=False)
