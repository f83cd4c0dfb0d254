"""`rts fleet` on a real local Ray instance: real robots (env, collector, shipped policy), a real
memory host, SIGKILLed processes."""

import json
import os
import re
import signal
import threading
import time

import pytest

from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.deploy.deployment import run_deployment
from rts_torchrl.fleet.config import FleetConfig
from rts_torchrl.fleet.run import read_acks, read_robot_rows, robot_dir, run_fleet
from rts_torchrl.memory import SuccessMemory

ray = pytest.importorskip("ray", reason="the fleet extra: pip install -c constraints.txt -e '.[fleet]'")

#: short unverified episodes: every finished episode is committed (the commit path is what
#: these tests exercise), steering starts after a few of them
SHORT = {"env": {"max_steps": 60}, "memory": {"verify": False, "truncate": False},
         "progress": False, "logger": ""}
#: the paper's pipeline with an open gate and no guard: every decision after the first
#: episode is steered, so the replica's rows decide every chunk
STEERED = {"rts": {"gamma_sim": -1.0, "s_scale": 0.01, "confidence": "paper",
                   "policy_agreement": False}, "guard": {"enabled": False}}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    yield
    ray.shutdown()


def fleet(tmp_path, **kwargs):
    return FleetConfig.from_dict({**SHORT, "out_dir": str(tmp_path / "fleet"), **kwargs})


def memory_episodes(directory):
    with SuccessMemory.open(directory, read_only=True) as memory:
        episodes = memory.column("episode").tolist() if len(memory) else []
        return episodes, memory.sources()


def test_one_isolated_robot_is_rts_deploy_episode_for_episode(tmp_path, local_ray):
    """The replica path changes nothing: robot 0 of a fleet with its own memory deploys
    exactly as `rts deploy arms=[rts]` with the same seed and a local memory."""
    result = run_fleet(fleet(tmp_path, robots=1, scope="robot", episodes=4, **STEERED))
    local = run_deployment(DeployConfig.from_dict(
        {**SHORT, **STEERED, "arms": ["rts"], "episodes": 4, "out_dir": str(tmp_path / "deploy"),
         "report": False, "latency": {"decisions": 0}}))
    rows = read_robot_rows(tmp_path / "fleet", 0)
    keys = ("success", "max_stage", "decisions", "prior_fraction", "mean_t0", "memory_size",
            "committed")
    fleet_rows = [tuple(float(r[k]) for k in keys) for r in rows]
    local_rows = [tuple(float(getattr(rec, k)) for k in keys) for rec in local["records"]["rts"]]
    assert fleet_rows == local_rows
    assert [r[keys.index("prior_fraction")] for r in fleet_rows] == [0.0, 1.0, 1.0, 1.0]
    assert result["robots"]["robot-0"]["summary"]["episodes"] == 4
    episodes, sources = memory_episodes(tmp_path / "fleet" / "memory" / "robot-0")
    assert sorted(set(episodes)) == [0, 1, 2, 3] and sources["robot-0"]["sequence"] == 3


def test_shared_memory_every_commit_once_and_visible_to_the_other_robot(tmp_path, local_ray):
    result = run_fleet(fleet(tmp_path, robots=2, scope="fleet", episodes=3))
    out = tmp_path / "fleet"
    episodes, sources = memory_episodes(out / "memory" / "fleet")
    acks = [a for r in range(2) for a in read_acks(out, r)]
    assert sorted({a["episode"] for a in acks}) == sorted(set(episodes)) and len(acks) == 6
    assert {s: v["sequence"] for s, v in sources.items()} == {"robot-0": 2, "robot-1": 2}
    last = max(a["episode"] for a in acks)
    for r in range(2):
        fleet_stats = result["robots"][f"robot-{r}"]["fleet"][0]
        assert fleet_stats["unacknowledged"] == 0 and fleet_stats["duplicates"] == 0
        # every episode committed up to its own last one was applied (its own at their
        # acks, the other's by the sync, oldest first: nothing skipped)
        mine = max(a["episode"] for a in read_acks(out, r))
        assert fleet_stats["applied_episode"] >= mine
        assert fleet_stats["applied_episodes"] >= mine + 1
        if mine == last:  # the robot that committed last has seen the whole memory
            assert fleet_stats["applied_episodes"] == 6
    assert result["visible_delay_s"]["n"] >= 1 and result["visible_delay_s"]["median"] < 5.0
    assert (out / "cumulative_success.png").stat().st_size > 0
    combined = (out / "episodes.csv").read_text().splitlines()
    assert len(combined) == 1 + 6 and combined[0].startswith("run_id,robot,seed,")
    saved = json.loads((out / "results.json").read_text())
    assert saved["scope"] == "fleet" and saved["summary"]["episodes"] == 6


def _killer(out, host, robots, log):
    """SIGKILLs robot 0 in its third episode, then the memory host after robot 1's third ack."""

    def rows(r):
        return len(read_robot_rows(out, r))

    def wait(cond, timeout=240):
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError
            time.sleep(0.02)

    try:
        robot_pid = ray.get(robots[0].pid.remote())
        host_pid = ray.get(host.pid.remote())
        wait(lambda: rows(0) >= 2)
        time.sleep(0.25)  # into its next episode (~0.8 s each)
        log["robot_rows_at_kill"] = rows(0)
        os.kill(robot_pid, signal.SIGKILL)
        wait(lambda: len(read_acks(out, 1)) >= 3)
        log["host_kill_acks"] = len(read_acks(out, 1))
        os.kill(host_pid, signal.SIGKILL)
        log["killed"] = True
    except Exception as err:  # reported by the test
        log["error"] = repr(err)


def test_killed_robot_and_killed_host_lose_no_acknowledged_commit(tmp_path, local_ray):
    cfg = fleet(tmp_path, robots=2, scope="fleet", episodes=6, restarts=1, env={"max_steps": 80})
    out = tmp_path / "fleet"
    log = {}
    threads = []

    def on_start(host, robots):
        t = threading.Thread(target=_killer, args=(out, host, robots, log), daemon=True)
        t.start()
        threads.append(t)

    result = run_fleet(cfg, on_start=on_start)
    threads[0].join(30)
    assert log.get("killed"), log
    # the robot was restarted once and finished its episodes; its unfinished one is lost
    assert [r["robot"] for r in result["restarts"]] == [0]
    assert result["lost"] == []
    assert len(read_robot_rows(out, 0)) == 6 and len(read_robot_rows(out, 1)) == 6
    # the memory holds exactly the acknowledged commits, each once
    episodes, sources = memory_episodes(out / "memory" / "fleet")
    acks = [a for r in range(2) for a in read_acks(out, r)]
    assert sorted(a["episode"] for a in acks) == sorted(set(episodes))
    for r in range(2):
        seqs = [a["sequence"] for a in read_acks(out, r)]
        assert seqs == list(range(len(seqs))), (r, seqs)  # in order, none twice, no gap
        assert sources[f"robot-{r}"]["sequence"] == len(seqs) - 1
    # robot 1 was never killed: each of its episodes was committed and acknowledged once
    assert len(read_acks(out, 1)) == 6
    # robot 0 lost at most the episode it was in; what it finished is on disk
    assert len(read_acks(out, 0)) >= 5
    errors = sum(f["host_errors"] for x in result["robots"].values() for f in x["fleet"])
    assert errors >= 1  # the robots saw the host die and retried
    assert (robot_dir(out, 0) / "results.json").exists()


def test_rts_fleet_command_prints_the_fleet_table(tmp_path, local_ray, capsys):
    from rts_torchrl.cli import main

    out = tmp_path / "cli"
    assert main(["fleet", "robots=2", "episodes=1", "env.max_steps=20", "memory=unverified",
                 "progress=false", "logger=", f"out_dir={out}"]) == 0
    printed = capsys.readouterr().out
    assert "robot-0 success" in printed and "robot-1 success" in printed
    assert "fleet success" in printed and re.search(r"^restarts\s+0$", printed, re.MULTILINE)
    assert f"memory in {out.resolve() / 'memory'}" in printed
    with pytest.raises(SystemExit, match="rts fleet: robots must be an integer >= 1"):
        main(["fleet", "robots=0"])
