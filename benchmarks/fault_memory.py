"""Fault injection on a persisted success memory, the full count, and its bounded-memory figures.

1. SIGKILLs at random moments of a child that commits episodes as fast as it can (FIFO at
   capacity and unlimited-growing memories, the probe's sizes key 384, H 50, A 14 plus small
   ones): after each kill the memory is reopened and compared row by row with the episodes
   the child acknowledged (tests/memory/faults.py).
2. SIGKILLs of a real ``rts deploy memory.dir=DIR arms=[rts] memory=unverified
   env.max_steps=20 episodes=500 progress=false`` after a random number of commits: the
   reopened memory holds every committed episode (2 entries each), and a rerun continues.
3. At 200k entries (key 384, H 50, A 14, unlimited): the commit that grows the storage and
   the peak RAM of ``state_dict``, for this version and for the version before (``--before``,
   a git revision, run from ``git archive`` in a temporary directory).

Writes the table to the "Success memory" section of docs/reliability.md.

    python benchmarks/fault_memory.py                  # the full count (~10 min on 2 cores)
    python benchmarks/fault_memory.py --kills 4 --deploy-kills 1 --no-docs   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.memory import faults  # noqa: E402

PROBE = {"key_dim": 384, "horizon": 50, "action_dim": 14}
faults.CONFIGS.update({
    "fifo-probe": {**PROBE, "capacity": 300},
    "unlimited-probe": {**PROBE, "capacity": None, "initial_size": 64},
})


def kill_battery(kills: dict[str, int], seed: int) -> list[dict]:
    rows = []
    rng = random.Random(seed)
    for name, count in kills.items():
        directory = Path(tempfile.mkdtemp(prefix=f"fault_{name}_")) / "memory"
        ok = lost = 0
        in_flight = 0
        for _ in range(count):
            kill = faults.kill_round(directory, name, seed, delay=rng.uniform(0.02, 1.0))
            got = faults.verify(directory, name, seed, kill["last_ack"])
            ok += got["ok"]
            lost += got["lost"]
            in_flight += got["in_flight_kept"]
        final = faults.verify(directory, name, seed, kill["last_ack"])
        rows.append({"what": f"committing child, {name} ({_describe(name)})", "kills": count,
                     "reopen_ok": ok, "lost": lost, "episodes": final["committed"],
                     "entries": final["entries"],
                     "note": f"{in_flight} kills landed after a commit returned, before its ack"})
        print(rows[-1], flush=True)
    return rows


def _describe(name: str) -> str:
    cfg = faults.CONFIGS[name]
    cap = "unlimited" if cfg["capacity"] is None else f"capacity {cfg['capacity']}"
    return f"key {cfg['key_dim']}, H {cfg['horizon']}, A {cfg['action_dim']}, {cap}"


def _deploy_cmd(memory_dir: Path, out_dir: Path, episodes: int) -> list[str]:
    return [sys.executable, "-m", "rts_torchrl.cli", "deploy", f"memory.dir={memory_dir}",
            f"out_dir={out_dir}", f"episodes={episodes}", "arms=[rts]", "memory=unverified",
            "env.max_steps=20", "progress=false"]


def _committed(memory_dir: Path) -> int:
    try:
        return json.loads((memory_dir / "memory.json").read_text())["counters"]["committed"]
    except (OSError, ValueError, KeyError):
        return 0


def deploy_kills(count: int, seed: int) -> dict:
    from rts_torchrl.memory import SuccessMemory

    rng = random.Random(seed)
    base = Path(tempfile.mkdtemp(prefix="fault_deploy_"))
    memory_dir = base / "memory"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ok = lost = 0
    for k in range(count):
        start = _committed(memory_dir)
        target = start + rng.randint(1, 6)
        proc = subprocess.Popen(_deploy_cmd(memory_dir, base / f"run{k}", 500), cwd=ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 300
        while _committed(memory_dir) < target and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 0.3))  # land anywhere in the next episode or commit
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        committed = _committed(memory_dir)
        memory = SuccessMemory.open(memory_dir, read_only=True)
        good = len(memory) == 2 * committed and SuccessMemory.check(memory_dir)["ok"]
        ok += good
        lost += max(0, 2 * committed - len(memory))
        print({"deploy kill": k, "committed": committed, "entries": len(memory), "ok": good}, flush=True)
        del memory
    before = 2 * _committed(memory_dir)
    done = subprocess.run(_deploy_cmd(memory_dir, base / "final", 2), cwd=ROOT, env=env,
                          capture_output=True, timeout=600)
    result = json.loads((base / "final" / "results.json").read_text()) if done.returncode == 0 else {}
    rts = result.get("arms", {}).get("rts", {})
    continued = (done.returncode == 0 and rts.get("memory_start") == before
                 and rts.get("memory", {}).get("size") == before + 4)
    return {"what": "`rts deploy memory.dir=DIR ... episodes=500` (unverified, max_steps 20)",
            "kills": count, "reopen_ok": ok, "lost": lost, "episodes": _committed(memory_dir),
            "entries": 2 * _committed(memory_dir),
            "note": f"rerun with episodes=2 continued from {before} entries: {continued}"}


MEASURE = textwrap.dedent(
    """
    import json, sys, tempfile, time, torch
    from rts_torchrl.memory import SuccessMemory

    def rss(field):
        for line in open("/proc/self/status"):
            if line.startswith(field):
                return int(line.split()[1]) * 1024
    storage, n_total = sys.argv[1], int(sys.argv[2])
    d = tempfile.mkdtemp(prefix="stall_") if storage == "memmap" else None
    memory = SuccessMemory(384, 50, 14, directory=d)
    gen = torch.Generator().manual_seed(0)
    key, act = torch.randn(8192, 384, generator=gen), torch.randn(8192, 50, 14, generator=gen)
    times = []
    while len(memory) < n_total:
        n = 50 if memory.max_size - len(memory) < 8192 + 50 else 8192
        n = min(n, n_total - len(memory))
        start = time.perf_counter()
        memory.extend(key[:n], act[:n])
        times.append((time.perf_counter() - start, n, memory.max_size))
    commits = [t for t, n, _ in times if n == 50]
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets the peak RSS
    base = rss("VmRSS")
    start = time.perf_counter()
    state = memory.state_dict()
    state_s = time.perf_counter() - start
    peak = rss("VmHWM") - base
    print(json.dumps({"storage": storage, "entries": len(memory), "max_commit_s": max(commits),
                      "median_commit_s": sorted(commits)[len(commits) // 2],
                      "state_dict_extra_mb": peak / 2**20, "state_dict_s": state_s,
                      "data_mb": len(memory) * 4426 / 2**20}))
    """
)


def bounded_memory(before: str | None, entries: int) -> list[dict]:
    out = []
    versions = [("this version", ROOT)]
    if before:
        old = Path(tempfile.mkdtemp(prefix="before_"))
        archive = subprocess.run(["git", "archive", before, "rts_torchrl"], cwd=ROOT,
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
        versions.insert(0, (f"before ({before})", old))
    for label, path in versions:
        for storage in ("ram", "memmap"):
            env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(path)}
            proc = subprocess.run([sys.executable, "-c", MEASURE, storage, str(entries)], cwd=path,
                                  env=env, capture_output=True, text=True, timeout=1800)
            if proc.returncode != 0:
                raise RuntimeError(proc.stderr[-3000:])
            row = {"version": label, **json.loads(proc.stdout.strip().splitlines()[-1])}
            print(row, flush=True)
            out.append(row)
    return out


def render(kill_rows: list[dict], stall_rows: list[dict], command: str, wall_min: float) -> str:
    lines = [
        "### Figures",
        "",
        f"Command: `{command}` ({platform.machine()}, {os.cpu_count()} cores, {wall_min:.1f} min).",
        "",
        "| faults | SIGKILLs | reopen ok | entries lost | episodes committed | entries | note |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in kill_rows:
        lines.append(f"| {r['what']} | {r['kills']} | {r['reopen_ok']}/{r['kills']} | {r['lost']} | "
                     f"{r['episodes']} | {r['entries']} | {r['note']} |")
    total = sum(r["kills"] for r in kill_rows)
    ok = sum(r["reopen_ok"] for r in kill_rows)
    lost = sum(r["lost"] for r in kill_rows)
    lines += ["", f"Total: {total} SIGKILLs, {ok} reopens served exactly the acknowledged "
                  f"episodes, {lost} entries lost.", ""]
    if stall_rows:
        lines += [
            f"Unlimited memory at {stall_rows[0]['entries']:,} entries (key 384, H 50, A 14; "
            f"{stall_rows[0]['data_mb']:.0f} MiB of entries), commits of 50 entries:",
            "",
            "| version | storage | slowest commit (growth) | median commit | state_dict extra peak RAM | state_dict time |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for r in stall_rows:
            lines.append(f"| {r['version']} | {r['storage']} | {r['max_commit_s']:.3f} s | "
                         f"{r['median_commit_s'] * 1e3:.1f} ms | {r['state_dict_extra_mb']:.0f} MiB | "
                         f"{r['state_dict_s'] * 1e3:.1f} ms |")
        lines.append("")
    return "\n".join(lines)


def write_docs(figures: str) -> None:
    path = ROOT / "docs" / "reliability.md"
    text = path.read_text()
    start = text.index("### Figures", text.index("## Success memory"))
    nxt = re.search(r"^## ", text[start:], flags=re.M)
    end = start + nxt.start() if nxt else len(text)
    path.write_text(text[:start] + figures + ("\n" if nxt else "") + text[end:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=14, help="SIGKILLs per memory configuration")
    parser.add_argument("--deploy-kills", type=int, default=5)
    parser.add_argument("--entries", type=int, default=200_000)
    parser.add_argument("--before", default="3b3fb6b", help="git revision to compare with ('' to skip)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--no-docs", action="store_true")
    args = parser.parse_args()
    start = time.time()
    names = ["fifo-probe", "unlimited-probe", "fifo", "unlimited"]
    kill_rows = kill_battery({n: args.kills for n in names}, args.seed)
    if args.deploy_kills:
        kill_rows.append(deploy_kills(args.deploy_kills, args.seed))
        print(kill_rows[-1], flush=True)
    stall_rows = bounded_memory(args.before or None, args.entries) if args.entries else []
    command = "python benchmarks/fault_memory.py " + shlex.join(sys.argv[1:])
    figures = render(kill_rows, stall_rows, command.strip(), (time.time() - start) / 60)
    print(figures)
    if not args.no_docs:
        write_docs(figures)


if __name__ == "__main__":
    main()
