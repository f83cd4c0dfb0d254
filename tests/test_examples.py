"""Every script in examples/ runs as documented (short settings)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_deploy_with_collector_runs_and_persists(tmp_path):
    memory = tmp_path / "mem"
    cmd = [sys.executable, "examples/deploy_with_collector.py", "--episodes", "2", "--max-steps",
           "20", "--memory", str(memory)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("episode ") == 2 and "'episodes_rejected': 2" in out.stdout
    assert (memory / "memory.json").exists()


def test_fleet_robots_on_ray_runs_and_the_host_persists(tmp_path):
    memory = tmp_path / "fleet"
    cmd = [sys.executable, "examples/fleet_robots_on_ray.py", "--robots", "2", "--episodes", "1",
           "--max-steps", "20", "--memory", str(memory)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("episode 1: success=False") == 2
    assert "{'fleet': 0}" in out.stdout  # 20-step episodes fail: nothing verified, nothing sent
    assert (memory / "fleet" / "memory.json").exists()
