"""A grid, not a showcase: base vs RtS, paired, over deployment shifts, regions and seeds.

Each grid point is a deployment setting (``env.shift`` and its ``shift_seed`` region); at every
point and deployment seed the frozen base and RtS run on the same seeded episodes. Runs are
cached like the ablation studies' (one file per settings hash and seed), so an interrupted
grid resumes and the base runs are shared by every RtS configuration.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from rts_torchrl.deploy.ablation import _merge, _run_cached, _seeded, run_path
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint
from rts_torchrl.deploy.summary import paired_difference

__all__ = ["GRIDS", "run_grid", "grid_table", "plot_grid"]

#: grid name -> [(point name, env overrides)]
GRIDS: dict[str, list[tuple[str, dict]]] = {
    "shifts": [
        ("none", {"shift": "none"}),
        *[(f"layout {m} (region {r})", {"shift": {"layout": m}, "shift_seed": r})
          for m in (0.1, 0.2, 0.3, 0.5) for r in (0, 1)],
        ("lighting 0.1", {"shift": {"lighting": 0.1}}),
        ("camera 0.05", {"shift": {"camera": 0.05}}),
    ],
}
#: below this base success a point is reported, not judged (there is little to retrieve)
JUDGE_MIN_BASE = 0.10


def _cfg(deploy: Mapping[str, Any], env: Mapping[str, Any], seed: int, arm: str) -> DeployConfig:
    raw = _merge(dict(deploy), {"seed": int(seed), "progress": False, "arms": [arm],
                                "env": dict(env)})
    return DeployConfig.from_dict(raw)


def run_grid(deploy: Mapping[str, Any], grid: str, seeds: Sequence[int], *, out_dir: str | Path,
             points: Sequence[str] | None = None, arms: Sequence[str] = ("base", "rts"),
             progress: bool = True, cached_only: bool = False) -> dict[str, Any]:
    """Runs (or reads from the cache) base and RtS at every point of ``grid`` for every seed.

    Returns ``{"summary": {point: {...}}, "seeds", "episodes", "wall_s"}``; each point's summary
    holds per-seed success of both arms, the pooled paired difference with its bootstrap CI,
    the last-half difference of every deployment (the lock-in check) and whether the point is
    judged (base success >= 0.10).
    """
    from tqdm import tqdm

    from rts_torchrl.policies import load_policy

    if grid not in GRIDS:
        raise ValueError(f"rts ablate: unknown grid {grid!r}; valid grids: {sorted(GRIDS)}.")
    chosen = [(n, e) for n, e in GRIDS[grid] if not points or n in points]
    if not chosen:
        raise ValueError(f"rts ablate: no point of grid {grid!r} matches {list(points or [])}; "
                         f"valid points: {[n for n, _ in GRIDS[grid]]}.")
    out = Path(out_dir)
    plan = [(name, seed, arm, _cfg(deploy, env, seed, arm)) for name, env in chosen
            for seed in seeds for arm in arms]  # every config validated up front
    frozen = load_policy(resolve_checkpoint(plan[0][3].checkpoint))
    episodes = plan[0][3].episodes
    bar = tqdm(total=len(plan) * episodes, disable=not progress, desc=f"grid {grid}")
    runs: dict[str, dict[str, dict[int, list]]] = {}
    infos: dict[str, dict[int, dict]] = {}
    start = time.perf_counter()
    for name, seed, arm, cfg in plan:
        path = run_path(out, cfg, arm)
        bar.set_description(f"{name}: {arm} (seed {seed})")
        if cached_only and not path.exists():
            continue
        records, info = _run_cached(path, cfg, frozen, arm, bar)
        runs.setdefault(name, {}).setdefault(arm, {})[seed] = records
        if arm == "rts":
            infos.setdefault(name, {})[seed] = info
    bar.close()
    summary = {name: _summarize_point(r, infos.get(name, {})) for name, r in runs.items()
               if "base" in r and "rts" in r}
    return {"summary": summary, "seeds": list(seeds), "episodes": episodes,
            "wall_s": time.perf_counter() - start}


def _rate(recs) -> float:
    return sum(r.success for r in recs) / len(recs) if recs else float("nan")


def _summarize_point(runs: Mapping[str, Mapping[int, list]], infos: Mapping[int, dict]) -> dict:
    seeds = sorted(set(runs["base"]) & set(runs["rts"]))
    base = {s: _rate(runs["base"][s]) for s in seeds}
    rts = {s: _rate(runs["rts"][s]) for s in seeds}
    steered = [_seeded(r, s) for s in seeds for r in runs["rts"][s]]
    frozen = [_seeded(r, s) for s in seeds for r in runs["base"][s]]
    cmp = paired_difference(steered, frozen, torch.Generator().manual_seed(0))
    last_half = {}
    for s in seeds:
        b, r = runs["base"][s], runs["rts"][s]
        half = len(r) // 2
        last_half[s] = _rate(r[half:]) - _rate(b[half:])
    base_mean = statistics.mean(base.values())
    guard = {s: infos[s].get("guard", {}) for s in seeds if s in infos}
    return {
        "base_per_seed": base, "rts_per_seed": rts,
        "base_mean": base_mean, "rts_mean": statistics.mean(rts.values()),
        "paired_difference": cmp["difference"], "paired_ci": cmp["ci"], "pairs": cmp["pairs"],
        "same_initial_states": cmp["same_initial_states"],
        "last_half_difference": last_half,
        "prior_fraction": statistics.mean(x.prior_fraction for s in seeds for x in runs["rts"][s]),
        "mean_t0": statistics.mean(x.mean_t0 for s in seeds for x in runs["rts"][s]),
        "backed_off": {s: bool(g.get("backed_off", False)) for s, g in guard.items()},
        "backoffs": {s: len(g.get("history", [])) for s, g in guard.items()},
        "judged": base_mean >= JUDGE_MIN_BASE,
    }


def grid_table(summary: Mapping[str, Mapping[str, Any]]) -> str:
    """A markdown table of a grid, with the targets' checks per point."""
    lines = ["| setting | base | RtS | paired diff [95% CI] (n) | worst last-half diff | "
             "decisions with prior | mean t0 | guard backed off (seeds) | judged |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lo, hi = s["paired_ci"]
        worst = min(s["last_half_difference"].values())
        off = sum(s["backed_off"].values())
        lines.append(
            f"| {name} | {s['base_mean']:.3f} | {s['rts_mean']:.3f} | "
            f"{s['paired_difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] ({s['pairs']}) | {worst:+.3f} | "
            f"{s['prior_fraction']:.2f} | {s['mean_t0']:.2f} | {off}/{len(s['backed_off'])} | "
            f"{'yes' if s['judged'] else 'no (base < 0.10)'} |")
    return "\n".join(lines)


def plot_grid(summary: Mapping[str, Mapping[str, Any]], path: str | Path, title: str = "") -> None:
    """Paired difference with its CI per grid point (judged points in colour)."""
    from rts_torchrl.deploy.plots import _pyplot

    plt = _pyplot()
    names = list(summary)
    diff = [summary[n]["paired_difference"] for n in names]
    lo = [summary[n]["paired_difference"] - summary[n]["paired_ci"][0] for n in names]
    hi = [summary[n]["paired_ci"][1] - summary[n]["paired_difference"] for n in names]
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(names) + 2), 3.4), dpi=110)
    colors = ["#3b75af" if summary[n]["judged"] else "#999999" for n in names]
    ax.bar(range(len(names)), diff, yerr=[lo, hi], color=colors, capsize=3)
    ax.axhline(0, color="black", lw=0.8)
    ax.axhline(-0.02, color="#c44e52", lw=0.8, ls="--")
    ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=7)
    ax.set_ylabel("paired success diff (RtS - base)")
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
