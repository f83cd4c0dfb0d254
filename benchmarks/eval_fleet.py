"""Shared vs isolated memories in a fleet: the documented run of docs/fleet.md.

For every seed: ``rts fleet`` with ``--robots`` robots and ``scope=fleet`` (one memory), the
same with ``scope=robot`` (each robot its own memory: robot ``r`` is then exactly
``rts deploy arms=[rts] seed=seed+1000r``, see tests/fleet/test_fleet.py), and the frozen base
on each robot's seed (``rts deploy arms=[base]``) — the same total episodes in every arm,
the same initial states episode by episode (the robots' seeds are the same in all three).

Reported: each arm's success over all episodes (bootstrap CI), the paired difference shared -
isolated over (seed, robot, episode) pairs, the fleet's cumulative success curve (every
robot's first j episodes) and the first j at which the shared fleet's curve reaches the
isolated fleet's final value, the success of the last 10 episodes per robot, and the
commit-to-visible delays. Writes the plot ``docs/figures/fleet_shared_vs_isolated.png`` and
the section of ``docs/fleet.md``.

Run: ``OMP_NUM_THREADS=1 python benchmarks/eval_fleet.py`` (runs already in ``--out`` are
reused; ``--force`` reruns them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import REPO_ROOT, command_line, format_table, machine_info, write_section  # noqa: E402

from rts_torchrl.deploy.config import DeployConfig  # noqa: E402
from rts_torchrl.deploy.deployment import run_deployment  # noqa: E402
from rts_torchrl.fleet.config import FleetConfig  # noqa: E402
from rts_torchrl.fleet.run import read_robot_rows, robot_seed, run_fleet  # noqa: E402


def fleet_run(out: Path, scope: str, seed: int, args, force: bool) -> dict:
    path = out / f"{scope}_s{seed}"
    if not force and (path / "results.json").exists():
        return json.loads((path / "results.json").read_text())
    cfg = FleetConfig.from_dict({
        "robots": args.robots, "episodes": args.episodes, "scope": scope, "seed": seed,
        "env": {"shift": {"layout": args.layout}, "shift_seed": args.shift_seed},
        "cpus": 2, "out_dir": str(path), "progress": False, "logger": ""})
    if path.exists():
        import shutil

        shutil.rmtree(path)
    return run_fleet(cfg)


def fleet_success(out: Path, scope: str, seed: int, robots: int) -> np.ndarray:
    """``[robots, episodes]`` successes of one fleet run (rows of its run ids)."""
    results = json.loads((out / f"{scope}_s{seed}" / "results.json").read_text())
    rows = []
    for r in range(robots):
        ids = set(results["robots"][f"robot-{r}"]["run_ids"])
        rows.append([int(x["success"]) for x in read_robot_rows(out / f"{scope}_s{seed}", r, ids)])
    return np.asarray(rows)


def base_success(out: Path, seed: int, args, force: bool) -> np.ndarray:
    rows = []
    for r in range(args.robots):
        path = out / f"base_s{seed}_r{r}"
        if force or not (path / "results.json").exists():
            cfg = DeployConfig.from_dict({
                "arms": ["base"], "episodes": args.episodes, "seed": robot_seed(seed, r),
                "env": {"shift": {"layout": args.layout}, "shift_seed": args.shift_seed},
                "out_dir": str(path), "progress": False, "logger": "", "report": False,
                "latency": {"decisions": 0}})
            run_deployment(cfg)
        run_id = json.loads((path / "results.json").read_text())["run_id"]
        import csv

        with open(path / "episodes.csv", newline="") as fh:
            rows.append([int(x["success"]) for x in csv.DictReader(fh) if x["run_id"] == run_id])
    return np.asarray(rows)


def cumulative(success: np.ndarray) -> np.ndarray:
    """Fleet curve: success rate of every robot's first j episodes, j = 1..E."""
    per_episode = success.mean(axis=0)  # over robots
    return np.cumsum(per_episode) / np.arange(1, per_episode.size + 1)


def ci(values: np.ndarray, gen: torch.Generator) -> tuple[float, float, float]:
    from torchrl.collectors import bootstrap_estimate

    est = bootstrap_estimate(torch.as_tensor(values, dtype=torch.float32), statistic="mean",
                             generator=gen)
    return float(est["estimate"]), float(est["ci_low"]), float(est["ci_high"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=30, help="per robot")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000, 30_000])
    parser.add_argument("--layout", type=float, default=0.1)
    parser.add_argument("--shift-seed", type=int, default=0)
    parser.add_argument("--out", default="outputs/fleet_study")
    parser.add_argument("--force", action="store_true")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(0)

    arms = {"shared": [], "isolated": [], "base": []}
    delays = []
    per_seed = []
    for seed in args.seeds:
        for scope in ("fleet", "robot"):
            result = fleet_run(out, scope, seed, args, args.force)
            if scope == "fleet":
                delays.append(result["visible_delay_s"])
        shared = fleet_success(out, "fleet", seed, args.robots)
        isolated = fleet_success(out, "robot", seed, args.robots)
        base = base_success(out, seed, args, args.force)
        arms["shared"].append(shared)
        arms["isolated"].append(isolated)
        arms["base"].append(base)
        per_seed.append((seed, shared.mean(), isolated.mean(), base.mean(),
                         shared[:, -10:].mean(), isolated[:, -10:].mean()))

    from torchrl.collectors import paired_comparison

    stacked = {k: np.stack(v) for k, v in arms.items()}  # [seeds, robots, episodes]
    curves = {k: cumulative(v.reshape(-1, v.shape[-1])) for k, v in stacked.items()}
    target = curves["isolated"][-1]
    reach = next((j + 1 for j, c in enumerate(curves["shared"]) if c >= target), None)
    diff = {}
    for other in ("isolated", "base"):
        cmp = paired_comparison(torch.as_tensor(stacked["shared"].reshape(-1), dtype=torch.float32),
                                torch.as_tensor(stacked[other].reshape(-1), dtype=torch.float32),
                                generator=gen)
        diff[other] = (float(cmp["estimate"]), float(cmp["ci_low"]), float(cmp["ci_high"]))
    cmp = paired_comparison(torch.as_tensor(stacked["isolated"].reshape(-1), dtype=torch.float32),
                            torch.as_tensor(stacked["base"].reshape(-1), dtype=torch.float32),
                            generator=gen)
    diff["isolated - base"] = (float(cmp["estimate"]), float(cmp["ci_low"]), float(cmp["ci_high"]))

    n = stacked["shared"].size
    headers = ["arm", "success (all episodes)", "95% CI", "last 10 per robot", "final fleet curve"]
    rows = []
    for name in ("shared", "isolated", "base"):
        m, lo, hi = ci(stacked[name].reshape(-1), gen)
        rows.append([name, f"{m:.3f}", f"[{lo:.3f}, {hi:.3f}]",
                     f"{stacked[name][:, :, -10:].mean():.3f}", f"{curves[name][-1]:.3f}"])
    print(format_table(headers, rows))
    windows = list(range(0, args.episodes, 5))
    window_headers = ["arm", *(f"ep {w + 1}-{min(w + 5, args.episodes)}" for w in windows)]
    window_rows = [[name, *(f"{stacked[name][:, :, w:w + 5].mean():.2f}" for w in windows)]
                   for name in ("shared", "isolated", "base")]
    print(format_table(window_headers, window_rows))
    seed_headers = ["seed", "shared", "isolated", "base", "shared last 10", "isolated last 10"]
    seed_rows = [[str(s), *(f"{v:.3f}" for v in vals)] for s, *vals in per_seed]
    print(format_table(seed_headers, seed_rows))
    lines = [f"paired shared - {k}: {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}] ({n} pairs)"
             if k != "isolated - base" else
             f"paired isolated - base: {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}] ({n} pairs)"
             for k, d in diff.items()]
    reach_line = (f"the shared fleet's curve reaches the isolated fleet's final value "
                  f"({target:.3f}) after {reach} of {args.episodes} episodes per robot"
                  if reach is not None else
                  f"the shared fleet's curve never reaches the isolated fleet's final value "
                  f"({target:.3f}) within {args.episodes} episodes per robot")
    med = [d["median"] for d in delays if d["n"]]
    p99 = [d["p99"] for d in delays if d["n"]]
    delay_line = (f"commit -> applied by another robot (shared runs, per seed): median "
                  f"{', '.join(f'{1e3 * m:.0f}' for m in med)} ms; p99 "
                  f"{', '.join(f'{1e3 * p:.0f}' for p in p99)} ms")
    for line in [*lines, reach_line, delay_line]:
        print(line)

    image = REPO_ROOT / "docs" / "figures" / "fleet_shared_vs_isolated.png"
    if not args.no_write:
        from rts_torchrl.deploy.plots import _pyplot

        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=110)
        labels = {"shared": f"shared memory ({args.robots} robots)",
                  "isolated": f"isolated memories ({args.robots} x 1)", "base": "frozen base"}
        for name, curve in curves.items():
            ax.plot(range(1, curve.size + 1), curve, label=labels[name], lw=2)
        ax.axhline(target, color="grey", ls=":", lw=1)
        ax.set_xlabel("episodes per robot")
        ax.set_ylabel("fleet cumulative success")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"transfer cube, layout {args.layout}, seeds {args.seeds}", fontsize=8)
        fig.tight_layout()
        image.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(image)
        plt.close(fig)
        md = "\n".join([
            f"Command: `{command_line()}` ({args.robots} robots x {args.episodes} episodes per "
            f"arm and seed, seeds {args.seeds}, robot r deploys with seed + 1000 r; "
            f"`env.shift={{layout: {args.layout}}}`, shift seed {args.shift_seed}; a local Ray "
            "instance with 2 CPUs).",
            "",
            f"Machine: {machine_info()}",
            "",
            format_table(headers, rows, markdown=True),
            "",
            format_table(seed_headers, seed_rows, markdown=True),
            "",
            f"Success per window of 5 episodes per robot ({args.robots} robots x "
            f"{len(args.seeds)} seeds = {5 * args.robots * len(args.seeds)} episodes a cell):",
            "",
            format_table(window_headers, window_rows, markdown=True),
            "",
            *[f"- {line}" for line in [*lines, reach_line, delay_line]],
            "",
            "![fleet cumulative success](figures/fleet_shared_vs_isolated.png)",
        ])
        write_section("Shared vs isolated memories (measured)", md, path="docs/fleet.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
