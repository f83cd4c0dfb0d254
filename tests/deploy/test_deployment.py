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

from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.deploy.deployment import run_deployment
from rts_torchrl.memory import SuccessMemory

ROOT = Path(__file__).resolve().parents[2]
SHORT = {"episodes": 2, "env": {"max_steps": 30}, "progress": False, "logger": "csv"}


def config(tmp_path, **kwargs):
    raw = {**SHORT, "out_dir": str(tmp_path / "out"), **kwargs}
    return DeployConfig.from_dict(raw)


def test_deploy_runs_both_arms_on_the_same_initial_states(tmp_path):
    result = run_deployment(config(tmp_path, memory={"verify": False, "truncate": False}))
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
    # the comparable latency: all 6 RtS decisions (fewer than latency.decisions=20) replayed
    # through both paths, 3 timed calls each; the headline ratio is its paired ratio
    latency = saved["latency"]
    assert (latency["decisions"], latency["sampled_from"], latency["requested"]) == (6, 6, 20)
    assert latency["calls"] == {"base": 18, "rts": 18} and latency["memory_entries"] == 6
    assert saved["summary"]["latency_ratio"] == latency["paired_ratio"]
    assert "latency" not in saved["arms"]["rts"]  # one home: results.json -> latency
    assert {"in_episode_latency_ms"} <= set(saved["summary"]["rts"])
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert [r["arm"] for r in rows] == ["base", "base", "rts", "rts"]
    assert {r["run_id"] for r in rows} == {saved["run_id"]} == {result["run_id"]}
    assert (out / "cumulative_success.png").stat().st_size > 1000
    # TorchRL's CSV logger wrote the per-episode scalars
    scalars = out / "logs" / "deploy" / "scalars"
    assert any(scalars.rglob("memory_size*")) and any(scalars.rglob("cumulative_success*"))
    # no video asked for: none recorded (tests/deploy/test_report.py records them); the
    # report is written by default
    assert "videos" not in saved and not (out / "videos").exists()
    assert result["report"] == str(out / "report.html") and saved["run_id"] in Path(
        result["report"]).read_text()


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
    return [sys.executable, "-m", "rts_torchrl.cli", "deploy", f"memory.dir={memory_dir}",
            f"out_dir={out_dir}", f"episodes={episodes}", "arms=[rts]", "memory=unverified",
            "env.max_steps=20", "progress=false"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_deploy_keeps_committed_episodes_and_continues(tmp_path, sig):
    memory_dir = tmp_path / "memory"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # a foreground Ctrl-C: a shell that started this run in the background (no job control)
    # passes SIGINT on as ignored, and Python then never raises KeyboardInterrupt
    proc = subprocess.Popen(_deploy_cmd(memory_dir, tmp_path / "a", 500), cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_for_commits(memory_dir, 2, proc)
    proc.send_signal(sig)
    try:
        proc.wait(timeout=120)
    except subprocess.TimeoutExpired:  # say where it hung, for the next reader
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"deploy did not exit after {sig!r}: {err.decode()[-3000:]}") from None
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    meta = json.loads((memory_dir / "memory.json").read_text())
    committed = meta["counters"]["committed"]
    memory = SuccessMemory.open(memory_dir)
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


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_rerun_after_a_kill_appends_and_never_leaves_a_stale_results_json(tmp_path):
    """Run A finishes; run B is SIGKILLed mid-deploy; run C finishes. episodes.csv keeps
    every row of every run (tagged run_id), a row cut short by the kill is dropped, and
    results.json is absent while B runs and after its kill, then describes exactly C's rows."""
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def cmd(episodes):
        return [sys.executable, "-m", "rts_torchrl.cli", "deploy", f"out_dir={out}",
                f"episodes={episodes}", "arms=[base]", "env.max_steps=20", "progress=false",
                "logger="]

    done = subprocess.run(cmd(1), cwd=ROOT, env=env, capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    run_a = json.loads((out / "results.json").read_text())["run_id"]
    proc = subprocess.Popen(cmd(500), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    start = time.time()
    while len(_rows(out / "episodes.csv")) < 3:  # A's row + 2 of B's
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.time() - start < 240, "run B wrote no rows in time"
        # B removed A's results.json before its first episode
        if len(_rows(out / "episodes.csv")) > 1:
            assert not (out / "results.json").exists()
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "results.json").exists()
    rows = _rows(out / "episodes.csv")
    run_b = rows[-1]["run_id"]
    assert rows[0]["run_id"] == run_a and run_b != run_a
    killed = [r for r in rows if r["run_id"] == run_b]
    assert len(killed) >= 2 and len(rows) == 1 + len(killed)
    with open(out / "episodes.csv", "a") as fh:  # a row the kill cut short
        fh.write(f"{run_b},base,0,7,1")
    done = subprocess.run(cmd(2), cwd=ROOT, env=env, capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    result = json.loads((out / "results.json").read_text())
    rows = _rows(out / "episodes.csv")
    run_c = result["run_id"]
    assert run_c not in (run_a, run_b)
    assert [r["run_id"] for r in rows] == [run_a] + [run_b] * len(killed) + [run_c] * 2
    mine = [r for r in rows if r["run_id"] == run_c]
    assert result["summary"]["base"]["episodes"] == len(mine) == 2
    rate = sum(int(r["success"]) for r in mine) / 2
    assert result["summary"]["base"]["success_rate"] == pytest.approx(rate)
    assert all(len(r) == len(rows[0]) and None not in r.values() for r in rows)


def test_critic_memory_loads_the_critic_once_and_renders_its_cameras(tmp_path):
    from rts_torchrl.critic import CriticProgress
    from rts_torchrl.deploy.build import env_cameras, make_memory
    from rts_torchrl.policies import ReferenceVLA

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


def test_rts_evaluate_sees_the_episodes_of_the_deploy_base_arm(tmp_path):
    """One runner, one seeding: same seed -> same initial states (and, with the same noise
    seeding, the same base-policy episodes) in ``rts evaluate`` and ``rts deploy``."""
    from rts_torchrl.cli import main

    out = tmp_path / "eval.json"
    common = ["seed=4321", "episodes=3", "env.max_steps=30"]
    assert main(["evaluate", *common, "env.shift=default", f"out={out}", "progress=false"]) == 0
    evaluated = json.loads(out.read_text())["results"]
    result = run_deployment(config(tmp_path, seed=4321, episodes=3, arms=["base"],
                                   env={"max_steps": 30}, logger=""))
    deployed = result["records"]["base"]
    assert [r["initial_state"] for r in evaluated] == [r.initial_state for r in deployed]
    for e, d in zip(evaluated, deployed):
        assert (e["success"], e["max_stage"], e["control_steps"], e["decisions"]) == (
            d.success, d.max_stage, d.control_steps, d.decisions)
    assert len({tuple(r["initial_state"]) for r in evaluated}) == 3


def _small_rts(verify=True, max_steps=20, execute=5):
    from rts_torchrl.envs import AlohaBimanualEnv, SuccessMemoryWriter
    from rts_torchrl.modules import RetrieveThenSteerPolicy
    from rts_torchrl.modules.actor import ChunkExecutionActor
    from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig

    torch.manual_seed(0)
    policy = ReferenceVLA(ReferenceVLAConfig(image_size=(32, 32), chunk_size=8, d_model=32,
                                             num_heads=2, channels=8))
    memory = SuccessMemory(8, 8, 14, verify=verify)
    rts = RetrieveThenSteerPolicy(policy, memory, sampler="flow_euler",
                                  generator=torch.Generator().manual_seed(3))
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(
        AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=("top",), image_size=(32, 32),
                         max_steps=max_steps, actions_per_step=execute),
        SuccessMemoryWriter(memory))
    return env, ChunkExecutionActor(rts, execute), memory


def test_failed_episode_is_not_written_and_unverified_windows_are_the_executed_actions():
    from rts_torchrl.envs import run_episodes

    env, actor, memory = _small_rts()
    (rec,) = run_episodes(env, actor, episodes_per_env=1, seed=1, num_stages=4).records
    assert not rec.success and rec.control_steps == 20 and rec.decisions == 4
    assert len(memory) == 0 and memory.stats()["episodes_rejected"] == 1
    env, actor, memory = _small_rts(verify=False)
    run = run_episodes(env, actor, episodes_per_env=1, seed=1, num_stages=4, keep=["action"])
    assert len(memory) == run.records[0].decisions == 4
    entries = memory.chronological()
    actions = entries["actions"]  # [4, H=8, 14]
    # decision n starts at control step 5n: its window is what was executed from there on
    executed = run.rollouts[0]["action"].reshape(-1, 14)  # [20, 14]
    assert torch.equal(actions[0, :8], executed[:8]) and torch.equal(actions[2, :8], executed[10:18])
    # the last window runs past the episode end: padded with the final action and flagged
    assert entries["pad_mask"][3].tolist() == [False] * 5 + [True] * 3
    assert torch.equal(actions[3, 5], actions[3, 4])


def test_a_deployment_with_every_rts_key_renamed(tmp_path):
    """Renames travel: the actor's keys (and through it every RtS stage's) move to another
    namespace; the memory writer and the episode statistics read them from the actor."""
    from dataclasses import fields as dc_fields

    from rts_torchrl.deploy.deployment import run_arm
    from rts_torchrl.modules.actor import ChunkExecutionActor
    from rts_torchrl.policies import ReferenceVLA

    cfg = config(tmp_path, episodes=3, arms=["rts"], env={"max_steps": 30},
                 memory={"verify": False, "truncate": False},
                 # the paper's pipeline, no guard: every decision after the first episode is
                 # steered, so every renamed key is exercised (the noise of DecisionNoise too)
                 rts={"gamma_sim": -1.0, "s_scale": 0.01, "confidence": "paper",
                      "policy_agreement": False},
                 guard={"enabled": False})
    frozen = ReferenceVLA.load(ROOT / cfg.checkpoint)
    names = [f.name for f in dc_fields(ChunkExecutionActor._AcceptedKeys)]
    # "action" is the env's own input key; every other key is renamed
    rename = {n: ("mine", n) for n in names if n != "action"
              and getattr(ChunkExecutionActor._AcceptedKeys, n, None) is not None}
    assert {"key", "t0", "has_prior", "latency", "prior", "sims", "action_chunk"} <= set(rename)
    records, info = run_arm(cfg, frozen, "rts", rename=rename)
    # 3 decisions per episode, every one committed by the writer from ("mine", "key")
    assert [r.memory_size for r in records] == [3, 6, 9] and all(r.committed for r in records)
    # decisions after the first episode were steered (open gate): read from ("mine", ...)
    assert records[0].prior_fraction == 0.0 and records[0].mean_t0 == 1.0
    assert records[1].prior_fraction == 1.0 and records[2].mean_t0 < 1.0
    assert all(r.latency_s > 0 for r in records)
    assert info["memory"]["size"] == 9


def test_paired_noise_makes_every_unsteered_rts_episode_the_base_arms_episode(tmp_path):
    """With ``paired_noise`` both arms draw decision d of episode e from the same generator:
    the guard's exploration episodes (never steered) repeat the base arm's episodes exactly,
    after steered episodes that ran differently."""
    from rts_torchrl.deploy.deployment import run_arm
    from rts_torchrl.policies import ReferenceVLA

    cfg = config(tmp_path, episodes=6, env={"max_steps": 40},
                 memory={"verify": False, "truncate": False},
                 rts={"gamma_sim": -1.0, "s_scale": 0.01, "confidence": "paper",
                      "policy_agreement": False},
                 guard={"explore": 0.5, "min_episodes": 100})
    frozen = ReferenceVLA.load(ROOT / cfg.checkpoint)
    base, _ = run_arm(cfg, frozen, "base")
    rts, _ = run_arm(cfg, frozen, "rts")
    steered = [r.prior_fraction > 0 for r in rts]
    assert any(steered) and not all(steered[1:])
    for b, r, s in zip(base, rts, steered):
        assert b.initial_state == r.initial_state
        if not s:
            assert (b.success, b.max_stage, b.completion, b.control_steps) == \
                (r.success, r.max_stage, r.completion, r.control_steps)


def test_deploy_with_compact_keys_and_the_approximate_index(tmp_path):
    """memory.key_dim projects the keys (the memory stores 64 values per key) and
    index_min_size=0 answers every retrieval from the IVF index, persisted beside the
    entries; the retrieved candidates are the exact search's on this small memory."""
    mem = tmp_path / "mem"
    cfg = config(tmp_path, episodes=3, report=False, logger="",
                 memory={"verify": False, "truncate": False, "key_dim": 64,
                         "index_min_size": 0, "index_nprobe": 1000, "dir": str(mem)})
    result = run_deployment(cfg)
    assert [r.memory_size for r in result["records"]["rts"]] == [3, 6, 9]
    with SuccessMemory.open(mem, read_only=True) as memory:
        assert memory.key_dim == 64 and len(memory) == 9
        torch.testing.assert_close(memory.keys().norm(dim=-1), torch.ones(9))
    meta = json.loads((mem / "index.json").read_text())
    assert meta["length"] == 9 and meta["key_dim"] == 64
    with pytest.raises(ValueError, match="key_dim must be >= 1"):
        config(tmp_path, memory={"key_dim": 0})
    with pytest.raises(ValueError, match="index must be 'auto' or 'exact'"):
        config(tmp_path, memory={"index": "hnsw"})
