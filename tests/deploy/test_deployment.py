"""`rts deploy` end to end on the shipped checkpoint: short episodes, real env and collector."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rts_torchrl.cli import main
from rts_torchrl.deploy.deployment import DeployConfig, run_deployment, validate_config
from rts_torchrl.memory import SuccessMemory

ROOT = Path(__file__).resolve().parents[2]
SHORT = {"episodes": 2, "env": {"max_steps": 30}, "progress": False, "logger": "csv"}


def config(tmp_path, **kwargs):
    raw = {**SHORT, "out_dir": str(tmp_path / "out"), **kwargs}
    return DeployConfig.from_dict(raw)


def test_deploy_runs_both_arms_on_the_same_initial_states(tmp_path):
    result = run_deployment(config(tmp_path, memory={"verify": False, "truncate": False},
                                   video=True))
    out = tmp_path / "out"
    records = result["records"]
    assert [len(records[a]) for a in ("base", "rts")] == [2, 2]
    # paired seeds: episode k of each arm starts from the same object layout ...
    for b, r in zip(records["base"], records["rts"]):
        assert b.initial_state == r.initial_state and len(b.initial_state) == 7
    # ... and consecutive episodes differ
    assert records["base"][0].initial_state != records["base"][1].initial_state
    summary = result["summary"]
    assert summary["paired"]["pairs"] == 2 and summary["paired"]["same_initial_states"]
    # 30 control steps at 10 per decision: 3 decisions; the unverified memory keeps them all
    assert all(r.decisions == 3 and r.control_steps == 30 for r in records["rts"])
    assert [r.memory_size for r in records["rts"]] == [3, 6]
    assert result["policy_unchanged"] is True
    saved = json.loads((out / "results.json").read_text())
    assert saved["summary"]["base"]["episodes"] == 2 and saved["shift"] == {"layout": 0.3}
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert [r["arm"] for r in rows] == ["base", "base", "rts", "rts"]
    assert (out / "cumulative_success.png").stat().st_size > 1000
    # TorchRL's CSV logger wrote the per-episode scalars
    scalars = out / "logs" / "deploy" / "scalars"
    assert any(scalars.rglob("memory_size*")) and any(scalars.rglob("cumulative_success*"))
    # ... and TorchRL's VideoRecorder one video per episode and arm (CSV logger: .pt tensors)
    videos = sorted(p.name for p in (out / "logs" / "deploy" / "videos").rglob("*.pt"))
    assert len(videos) == 4, videos
    frames = torch.load(next((out / "logs" / "deploy" / "videos").rglob("rts_episode*.pt")))
    assert frames.shape[-3:] == (3, 96, 128) and frames.dtype == torch.uint8


@pytest.mark.parametrize(
    "override, message",
    [
        ("sampler.name=bogus", "valid samplers"),
        ("env.task=stack_blocks", "valid tasks"),
        ("env.shift={fog:0.5}", "valid shifts"),
        ("memory.estimator=magic", "valid"),
        ("arms=[base,oracle]", "arms must be"),
    ],
)
def test_bad_config_fails_before_running(tmp_path, override, message):
    with pytest.raises(SystemExit, match=message):
        main(["deploy", f"out_dir={tmp_path / 'out'}", override])
    assert not (tmp_path / "out").exists()


def test_unknown_sampler_group_lists_the_valid_names(tmp_path):
    with pytest.raises(SystemExit, match="valid sampler: .*prior_guided_flow"):
        main(["deploy", "sampler=bogus"])


def test_from_dict_rejects_unknown_settings():
    with pytest.raises(ValueError, match="unknown settings"):
        DeployConfig.from_dict({"episodez": 3})
    with pytest.raises(ValueError, match="unknown rts settings"):
        DeployConfig.from_dict({"rts": {"K": 3}})
    with pytest.raises(FileNotFoundError):
        validate_config(DeployConfig(checkpoint="nowhere.pt"))


def _wait_for_commits(directory: Path, n: int, proc, timeout=240.0) -> int:
    start = time.time()
    while time.time() - start < timeout:
        meta = directory / "memory.json"
        if meta.exists():
            committed = json.loads(meta.read_text())["counters"]["committed"]
            if committed >= n:
                return committed
        if proc.poll() is not None:
            raise AssertionError(f"deploy exited early: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.2)
    raise AssertionError("no commits in time")


def _deploy_cmd(memory_dir, out_dir, episodes):
    return [sys.executable, "-m", "rts_torchrl.cli", "deploy", "--memory", str(memory_dir),
            f"out_dir={out_dir}", f"episodes={episodes}", "arms=[rts]", "memory=unverified",
            "env.max_steps=20", "progress=false"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_deploy_keeps_committed_episodes_and_continues(tmp_path, sig):
    memory_dir = tmp_path / "memory"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_deploy_cmd(memory_dir, tmp_path / "a", 500), cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for_commits(memory_dir, 2, proc)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    meta = json.loads((memory_dir / "memory.json").read_text())
    committed = meta["counters"]["committed"]
    memory = SuccessMemory(meta["key_dim"], meta["horizon"], meta["action_dim"], directory=memory_dir)
    # every committed episode (2 decisions each at 20 steps / 10 per decision) is there
    assert committed >= 2 and len(memory) == 2 * committed
    assert torch.isfinite(memory.keys()).all()
    before = len(memory)
    del memory
    done = subprocess.run(_deploy_cmd(memory_dir, tmp_path / "b", 1), cwd=ROOT, env=env,
                          capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    result = json.loads((tmp_path / "b" / "results.json").read_text())
    assert result["arms"]["rts"]["memory_start"] == before
    assert result["arms"]["rts"]["memory"]["size"] == before + 2


def test_critic_memory_loads_the_critic_once_and_renders_its_cameras(tmp_path):
    from rts_torchrl.deploy.deployment import env_cameras, make_memory
    from rts_torchrl.policies import CriticProgress, ReferenceVLA

    cfg = config(tmp_path, episodes=1, arms=["rts"], memory={"estimator": "critic",
                 "critic": "checkpoints/transfer_cube_critic.pt"})
    frozen = ReferenceVLA.load(ROOT / cfg.checkpoint)
    memory = make_memory(cfg, frozen, 1)
    assert isinstance(memory.estimator, CriticProgress)
    assert env_cameras(frozen, memory) == ("top", "left_wrist", "right_wrist")
    assert env_cameras(frozen) == ("top",)
    result = run_deployment(cfg)
    (rec,) = result["records"]["rts"]
    # the critic scored the failed episode from its frames: a continuous score below eta
    # (the stage estimator only gives multiples of 0.25), so nothing was written
    assert 0.0 < rec.score < 0.95 and rec.score % 0.25 != 0
    assert not rec.committed and rec.memory_size == 0
