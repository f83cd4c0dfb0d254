"""Fault-injection harness for a persisted SuccessMemory: a committing child, SIGKILLed at random.

The child (``python tests/memory/faults.py DIR CONFIG SEED``) reopens the memory in DIR and
commits deterministic episodes (their content is a function of the seed and the episode id)
as fast as it can, printing ``ack <episode>`` after each commit returns. The parent kills it
at a random moment and checks that the reopened memory holds exactly the acknowledged
episodes (plus, at most, the one whose commit returned just before the kill), row by row.
Used by tests/memory/test_faults.py (a few kills) and benchmarks/fault_memory.py (the full
count).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]

CONFIGS = {
    # FIFO at capacity: the ring wraps after a few dozen episodes, commits overwrite rows
    "fifo": {"key_dim": 64, "horizon": 10, "action_dim": 4, "capacity": 120},
    # unlimited, starting small: the storage grows (a new generation) again and again
    "unlimited": {"key_dim": 64, "horizon": 10, "action_dim": 4, "capacity": None,
                  "initial_size": 8},
}


def episode_data(seed: int, episode: int, key_dim: int, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(keys [n, D], actions [n, A])`` of an episode: one action per decision, 1..6 decisions."""
    gen = torch.Generator().manual_seed(seed * 1_000_003 + episode)
    n = int(torch.randint(1, 7, (1,), generator=gen))
    return torch.randn(n, key_dim, generator=gen), torch.randn(n, action_dim, generator=gen)


def _normalised(keys: torch.Tensor) -> torch.Tensor:
    scale = keys.abs().amax(-1, keepdim=True)
    return torch.nn.functional.normalize(keys / scale, dim=-1)


def child(directory: str, config: dict, seed: int, limit: int) -> None:
    from rts_torchrl.memory import SuccessMemory

    kw = {k: v for k, v in config.items() if k not in ("key_dim", "horizon", "action_dim")}
    memory = SuccessMemory(config["key_dim"], config["horizon"], config["action_dim"],
                           directory=directory, verify=False, truncate=False, **kw)
    episode = memory.stats()["episodes_committed"]
    print(f"ready {episode}", flush=True)
    while episode < limit:
        keys, actions = episode_data(seed, episode, config["key_dim"], config["action_dim"])
        for key, action in zip(keys, actions):
            memory.record_decision(key)
            memory.record_action(action)
        result = memory.commit(0, torch.zeros(len(keys) + 1, dtype=torch.long))
        if result.episode != episode:
            raise RuntimeError(f"episode id {result.episode}, expected {episode}")
        sys.stdout.write(f"ack {episode}\n")
        sys.stdout.flush()
        episode += 1
    print("done", flush=True)


def spawn(directory: Path, name: str, seed: int, limit: int = 10**9) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), str(directory), json.dumps(CONFIGS[name]),
         str(seed), str(limit)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def kill_round(directory: Path, name: str, seed: int, delay: float) -> dict:
    """Starts a child, SIGKILLs it ``delay`` seconds after it is ready; returns what it acked."""
    proc = spawn(directory, name, seed)
    ready = proc.stdout.readline()
    if not ready.startswith("ready"):
        proc.kill()
        raise AssertionError(f"child did not start: {ready!r} {proc.stderr.read()[-3000:]}")
    start_episode = int(ready.split()[1])
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    out, err = proc.communicate(timeout=60)
    acked = [int(line.split()[1]) for line in out.splitlines() if line.startswith("ack")]
    if proc.returncode != -signal.SIGKILL:
        raise AssertionError(f"child exited with {proc.returncode}: {err[-3000:]}")
    last = acked[-1] if acked else start_episode - 1
    return {"start": start_episode, "acked": len(acked), "last_ack": last}


def expected(name: str, seed: int, last_episode: int) -> tuple[list[tuple[int, int]], torch.Tensor, torch.Tensor]:
    """Chronological ``(episode, step)`` rows, keys and first actions after episodes 0..last."""
    cfg = CONFIGS[name]
    rows, keys, actions = [], [], []
    for e in range(last_episode + 1):
        k, a = episode_data(seed, e, cfg["key_dim"], cfg["action_dim"])
        rows += [(e, t) for t in range(len(k))]
        keys.append(_normalised(k))
        actions.append(a)
    keys = torch.cat(keys) if keys else torch.zeros(0, cfg["key_dim"])
    actions = torch.cat(actions) if actions else torch.zeros(0, cfg["action_dim"])
    if cfg["capacity"] is not None and len(rows) > cfg["capacity"]:
        c = cfg["capacity"]
        rows, keys, actions = rows[-c:], keys[-c:], actions[-c:]
    return rows, keys, actions


def verify(directory: Path, name: str, seed: int, last_ack: int) -> dict:
    """Reopens (read-only) and compares with the acked episodes; returns the comparison."""
    from rts_torchrl.memory import SuccessMemory

    memory = SuccessMemory.open(directory, read_only=True)
    chron = memory.chronological()
    got = list(zip(chron["episode"].tolist(), chron["step"].tolist())) if len(memory) else []
    committed = memory.stats()["episodes_committed"]
    for last in (last_ack, last_ack + 1):  # the commit in flight may have returned unacked
        rows, keys, actions = expected(name, seed, last)
        if got == rows and committed == last + 1:
            same = (torch.allclose(torch.as_tensor(chron["key"]), keys, atol=1e-6)
                    and torch.equal(torch.as_tensor(chron["actions"])[:, 0], actions)) if rows else True
            return {"ok": bool(same), "entries": len(got), "committed": committed,
                    "lost": 0 if same else len(rows), "in_flight_kept": last != last_ack}
    rows, _, _ = expected(name, seed, last_ack)
    return {"ok": False, "entries": len(got), "committed": committed,
            "lost": len(set(rows) - set(got)), "in_flight_kept": False}


if __name__ == "__main__":
    child(sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
