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


# --------------------------------------------------------------------------- no code from data
class _RunsCode:
    """Unpickling this runs ``os.system("touch MARKER")``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _pickle(marker) -> bytes:
    import pickle

    return pickle.dumps({"x": _RunsCode(marker)})


def _non_tensor_meta() -> str:
    return json.dumps({"_type": "<class 'tensordict.tensorclass.NonTensorData'>",
                       "_class": "tensordict:NonTensorData", "_format_version": 1})


def _plant_other_pickle(storage, marker):
    (storage / "other.pickle").write_bytes(_pickle(marker))


def _plant_nested_other_pickle(storage, marker):
    (storage / "observation" / "other.pickle").write_bytes(_pickle(marker))


def _plant_non_tensor_root(storage, marker):
    # the storage's own meta.json claims a non-tensor class: tensordict unpickles other.pickle
    (storage / "meta.json").write_text(_non_tensor_meta())
    (storage / "other.pickle").write_bytes(_pickle(marker))


def _plant_non_tensor_entry(storage, marker):
    # a new entry whose directory is a pickled NonTensorData
    meta = json.loads((storage / "meta.json").read_text())
    meta["payload"] = {"type": "NonTensorData"}
    (storage / "meta.json").write_text(json.dumps(meta))
    (storage / "payload").mkdir()
    (storage / "payload" / "meta.json").write_text(_non_tensor_meta())
    (storage / "payload" / "other.pickle").write_bytes(_pickle(marker))


def _plant_pickle_as_memmap(storage, marker):
    # a pickle in place of a tensor file: the wrong size, never unpickled either way
    (storage / "action.memmap").write_bytes(_pickle(marker))


PLANTS = [_plant_other_pickle, _plant_nested_other_pickle, _plant_non_tensor_root,
          _plant_non_tensor_entry, _plant_pickle_as_memmap]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("recorded") / "demos"
    record_demos(make_env, HoldPose(), 2, out, seed=5, keep_failures=True, progress=False)
    return out


def test_the_planted_pickle_is_live_for_tensordicts_own_loader(recorded, tmp_path):
    """The threat is real: ``TensorDict.load_memmap``'s default unpickles a planted file."""
    import contextlib
    import shutil
    import warnings

    from tensordict import TensorDict

    data = tmp_path / "d"
    shutil.copytree(recorded, data)
    marker = tmp_path / "MARKER"
    _plant_non_tensor_root(data / "storage", marker)
    with warnings.catch_warnings(), contextlib.suppress(ValueError):
        warnings.simplefilter("ignore")
        TensorDict.load_memmap(data / "storage")  # unpickles, then fails on the payload
    assert marker.exists()


@pytest.mark.parametrize("plant", PLANTS, ids=[p.__name__[7:] for p in PLANTS])
def test_a_planted_pickle_never_runs_and_the_dataset_is_refused(recorded, tmp_path, plant):
    import shutil

    from rts_torchrl.cli import main

    data = tmp_path / "d"
    shutil.copytree(recorded, data)
    marker = tmp_path / "MARKER"
    plant(data / "storage", marker)
    with pytest.raises(ValueError, match="DemoDataset: refusing .*nothing is unpickled"):
        DemoDataset(data)
    # `rts train data=DIR` reads it the same way: one line, nothing written
    with pytest.raises(SystemExit, match="^rts train: DemoDataset: refusing") as err:
        main(["train", f"data={data}", f"out={tmp_path / 'out' / 'p.pt'}", "steps=1"])
    assert "\n" not in str(err.value)
    assert not marker.exists() and not (tmp_path / "out").exists()


def test_unknown_files_beside_the_storage_are_ignored_with_a_warning(recorded, tmp_path):
    import shutil

    data = tmp_path / "d"
    shutil.copytree(recorded, data)
    marker = tmp_path / "MARKER"
    (data / "extra.pkl").write_bytes(_pickle(marker))
    with pytest.warns(UserWarning, match=r"ignoring \['extra.pkl'\]"):
        dataset = DemoDataset(data)
    assert len(dataset) == 24 and not marker.exists()


def test_damaged_storage_and_manifest_are_refused(recorded, tmp_path):
    import shutil

    data = tmp_path / "d"
    shutil.copytree(recorded, data)
    with open(data / "storage" / "observation" / "state.memmap", "r+b") as f:
        f.truncate(10)
    with pytest.raises(ValueError, match=r"state.memmap: 10 bytes, its metadata says"):
        DemoDataset(data)
    shutil.rmtree(data)
    shutil.copytree(recorded, data)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["episodes"][1]["length"] = 99
    (data / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="episode 1 .* does not lie in the 24 committed steps"):
        DemoDataset(data)
    (data / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        DemoDataset(data)
