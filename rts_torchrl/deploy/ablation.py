"""``rts ablate``: the paper's ablation tables on our tasks, over several deployment seeds.

Every study is a list of *variants*, each a set of overrides of the deployment config run as
the RtS arm; the frozen base runs once per seed and every variant is compared with it
pairwise (same seed, same episode index, same initial state). Results are cached per
``(variant, seed)`` under ``out_dir``, so an interrupted ablation resumes where it stopped.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from rts_torchrl._io import atomic_write_json
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint
from rts_torchrl.deploy.deployment import config_json, run_arm
from rts_torchrl.deploy.plots import plot_study
from rts_torchrl.deploy.summary import paired_difference
from rts_torchrl.envs.episodes import EpisodeRecord

__all__ = ["STUDIES", "study_variants", "variant_config", "run_path", "cached_runs",
           "run_ablation", "ablation_table", "plot_study"]

_UNVERIFIED = {"verify": False, "truncate": False}
_CRITIC = "checkpoints/transfer_cube_critic.pt"

#: study name -> [(variant name, config overrides)]; ``None`` is the frozen base itself
STUDIES: dict[str, list[tuple[str, dict | None]]] = {
    "component": [
        ("base", None),
        ("top-1 retrieval", {"rts": {"k": 1, "use_dtw": False}}),
        ("top-K soft, no DTW", {"rts": {"use_dtw": False}}),
        ("direct replay", {"sampler": {"name": "direct_replay"}}),
        ("output interpolation", {"sampler": {"name": "output_interpolation", "lam": 0.5}}),
        ("full RtS", {}),
    ],
    "memory": [
        ("no memory", None),
        ("unverified memory", {"memory": _UNVERIFIED}),
        ("oracle full trajectory", {"memory": {"estimator": "success", "truncate": False}}),
        ("predicted full trajectory",
         {"memory": {"estimator": "critic", "critic": _CRITIC, "truncate": False}}),
        ("predicted prefix (critic)", {"memory": {"estimator": "critic", "critic": _CRITIC}}),
        ("oracle prefix (stage)", {}),
    ],
    "t0": [
        *[(f"fixed t0={t}", {"rts": {"fixed_t0": t}}) for t in (0.2, 0.4, 0.6, 0.8, 1.0)],
        ("adaptive t0", {}),
    ],
    "capacity": [
        *[(f"C={c}", {"memory": {"capacity": c}}) for c in (0, 100, 300, 1000)],
        ("C=unlimited", {}),
    ],
    # what was tried under the default shift (layout 0.3), where full RtS did not help
    "default_shift_tries": [
        ("base", None),
        ("full RtS", {}),
        ("gate quantile 0.75", {"rts": {"gate_quantile": 0.75}}),
        ("t_min=0.6", {"rts": {"t_min": 0.6}}),
        ("fixed t0=0.8", {"rts": {"fixed_t0": 0.8}}),
        ("direct replay", {"sampler": {"name": "direct_replay"}}),
    ],
    # compact keys and the approximate index against the exact fp32 path (issue 12)
    "retrieval": [
        ("base", None),
        ("exact, full keys (D=1152, fp32)", {}),
        ("compact keys (d=256)", {"memory": {"key_dim": 256}}),
        ("IVF index, full keys", {"memory": {"index_min_size": 0}}),
        ("compact keys (d=256) + IVF index", {"memory": {"key_dim": 256, "index_min_size": 0}}),
        # a deployment memory has < 1,000 entries: nlist = sqrt(N) < 32 cells, all of them
        # scanned at the default nprobe; 4 cells make the search really approximate
        ("compact keys (d=256) + IVF index, nprobe=4",
         {"memory": {"key_dim": 256, "index_min_size": 0, "index_nprobe": 4}}),
    ],
    # best-of-N with a verifier over the memory against RtS, same harness and gates (issue 14)
    "best_of_n": [
        ("base", None),
        ("full RtS", {}),
        *[(f"best-of-{n}, density verifier",
           {"sampler": {"name": "best_of_n", "num_samples": n, "verifier": "density",
                        "bandwidth": 0.25}}) for n in (2, 4, 8)],
        ("best-of-4, prior verifier",
         {"sampler": {"name": "best_of_n", "num_samples": 4, "verifier": "prior"}}),
    ],
    "sensitivity": [
        ("K=5", {"rts": {"k": 5}}),
        ("K=20", {"rts": {"k": 20}}),
        ("gate quantile 0.50", {"rts": {"gate_quantile": 0.50}}),
        ("gate quantile 0.90", {"rts": {"gate_quantile": 0.90}}),
        ("tau=0.01", {"rts": {"tau": 0.01}}),
        ("tau=0.2", {"rts": {"tau": 0.2}}),
        ("eta=0.75", {"memory": {"eta": 0.75}}),
        ("default (K=10, quantile 0.25, tau=0.05, eta=0.95)", {}),
    ],
}


def study_variants(study: str) -> list[tuple[str, dict | None]]:
    if study not in STUDIES:
        raise ValueError(f"rts ablate: unknown study {study!r}; valid studies: {sorted(STUDIES)}.")
    return STUDIES[study]


def _merge(base: dict, override: Mapping) -> dict:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) and key != "sampler":
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


#: (group, setting, default) of settings added after runs were cached with the ids they have;
#: a group left empty (all its settings added later, e.g. ``latency``) is dropped too
_ADDED_LATER = (("rts", "agreement_filter", False), ("latency", "decisions", 20),
                ("latency", "repeats", 3), ("memory", "index", "auto"),
                ("memory", "index_min_size", 100_000), ("memory", "index_nprobe", 32),
                ("memory", "key_dim", None), ("memory", "key_seed", 0),
                ("rts", "same_task", False), ("rts", "agreement_scale", "fixed"),
                ("rts", "background_search", None), ("memory", "float16_search", True),
                ("rts", "base_steps_during_search", True))


def _run_id(cfg: DeployConfig, arm: str) -> str:
    """Identical settings share one cached run, whichever study asks for them."""
    import hashlib

    settings = asdict(cfg)
    for name in ("seed", "progress", "out_dir", "logger", "arms", "report"):
        settings.pop(name)
    # an ablation records no videos (AblateConfig refuses video.episodes); ``False`` is the
    # value the field had before it took settings, so runs cached before keep their ids
    settings["video"] = False
    # settings added later leave the ids of runs cached before unchanged at their default
    for group, name, default in _ADDED_LATER:
        if settings.get(group, {}).get(name, object()) == default:
            settings[group].pop(name)
            if not settings[group]:
                settings.pop(group)
    if arm == "base":
        # the frozen base never reads the RtS settings (nor replays an RtS arm's decisions):
        # one cached base run serves them all
        for name in ("sampler", "memory", "rts", "guard", "latency"):
            settings.pop(name, None)
    text = json.dumps(settings, sort_keys=True, default=str)
    return f"{arm}-{hashlib.sha1(text.encode()).hexdigest()[:12]}"


def variant_config(deploy: Mapping[str, Any], override: Mapping | None,
                   seed: int) -> tuple[DeployConfig, str]:
    """``(config, arm)`` of a study variant at ``seed``: the deployment settings ``deploy``
    with the variant's ``override`` on top; a ``None`` override is the frozen base arm."""
    arm = "base" if override is None else "rts"
    raw = _merge(dict(deploy), {"seed": int(seed), "progress": False})
    return DeployConfig.from_dict(_merge(_merge(raw, override or {}), {"arms": [arm]})), arm


def run_path(out_dir: str | Path, cfg: DeployConfig, arm: str) -> Path:
    """The cache file of ``cfg``'s ``arm`` run under ``out_dir`` (one per settings and seed)."""
    return Path(out_dir) / "runs" / _run_id(cfg, arm) / f"seed{cfg.seed}.json"


def cached_runs(out_dir: str | Path, deploy: Mapping[str, Any], override: Mapping | None,
                seeds: Sequence[int]) -> list[dict] | None:
    """The cached runs (``{"config", "info", "records"}``, one per seed) of a variant, as
    :func:`run_ablation` wrote them; ``None`` when a seed's run is not cached."""
    runs = []
    for seed in seeds:
        path = run_path(out_dir, *variant_config(deploy, override, seed))
        if not path.exists():
            return None
        runs.append(json.loads(path.read_text()))
    return runs


def _run_cached(path: Path, cfg: DeployConfig, frozen, arm: str, bar) -> tuple[list, dict]:
    if path.exists():
        data = json.loads(path.read_text())
        bar.update(len(data["records"]))
        return [EpisodeRecord(**r) for r in data["records"]], data["info"]
    records, info = run_arm(cfg, frozen, arm, bar=bar)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {"config": config_json(cfg),
                             "info": json.loads(json.dumps(info, default=str)),
                             "records": [asdict(r) for r in records]}, indent=None)
    return records, info


def run_ablation(
    deploy: Mapping[str, Any],
    studies: Sequence[str],
    seeds: Sequence[int],
    *,
    out_dir: str | Path,
    variants: Sequence[str] | None = None,
    progress: bool = True,
    cached_only: bool = False,
) -> dict[str, Any]:
    """Runs ``studies`` for every seed; returns ``{study: {variant: summary}}``.

    Args:
        deploy (mapping): the deployment config every variant starts from.
        studies (sequence of str): names in :data:`STUDIES`.
        seeds (sequence of int): deployment seeds (each a different sequence of layouts).

    Keyword Args:
        out_dir: where per-run results are cached and the tables written.
        variants (sequence of str, optional): run only these variant names.
        progress (bool, optional): show a progress bar.
        cached_only (bool, optional): run nothing; summarise only the runs already cached
            (a variant then reports the seeds it has).
    """
    from tqdm import tqdm

    from rts_torchrl.policies import load_policy

    out = Path(out_dir)
    plan = []
    for study in studies:
        for name, override in study_variants(study):
            if variants and name not in variants and override is not None:
                continue
            for seed in seeds:
                cfg, arm = variant_config(deploy, override, seed)
                plan.append((study, name, seed, cfg, arm, run_path(out, cfg, arm)))
    # every variant was validated when its config was built above, before anything runs
    frozen = load_policy(resolve_checkpoint(plan[0][3].checkpoint))
    episodes = plan[0][3].episodes
    unique = {p[5] for p in plan if p[4] != "base"}
    bar = tqdm(total=(len(unique) + len(seeds)) * episodes, disable=not progress,
               desc="rts ablate")
    results: dict[str, dict[str, dict[int, tuple[list, dict]]]] = {}
    base: dict[int, list] = {}
    done: dict[Path, tuple[list, dict]] = {}
    start = time.perf_counter()
    # the base runs first for every seed (a study without a base row still needs it)
    for seed in seeds:
        cfg, _ = variant_config(deploy, None, seed)
        path = run_path(out, cfg, "base")
        bar.set_description(f"base (seed {seed})")
        if cached_only and not path.exists():
            continue
        done[path] = _run_cached(path, cfg, frozen, "base", bar)
        base[seed] = done[path][0]
    for study, name, seed, cfg, arm, path in plan:
        bar.set_description(f"{study}: {name} (seed {seed})")
        if cached_only and (not path.exists() or seed not in base):
            continue
        if path not in done:
            done[path] = _run_cached(path, cfg, frozen, arm, bar)
        results.setdefault(study, {}).setdefault(name, {})[seed] = done[path]
    bar.close()
    is_base = {(study, name) for study in studies for name, o in study_variants(study) if o is None}
    summary = {study: {name: _summarize_variant({s: r for s, (r, _) in runs.items()}, base,
                                                {s: i for s, (_, i) in runs.items()},
                                                is_base=(study, name) in is_base)
                       for name, runs in variants_.items()}
               for study, variants_ in results.items()}
    return {"summary": summary, "seeds": list(seeds), "episodes": episodes,
            "wall_s": time.perf_counter() - start}


def _summarize_variant(runs: Mapping[int, list], base: Mapping[int, list],
                       infos: Mapping[int, Mapping] | None = None, *,
                       is_base: bool = False) -> dict[str, Any]:
    """One variant's row. ``latency_ratio`` is the mean over seeds of each RtS run's replayed
    paired ratio (``info["latency"]``, :func:`~rts_torchrl.deploy.latency.compare_latency`;
    ``latency_seeds`` says how many seeds had one: runs cached before it have none), exactly
    1 for the base itself and ``None`` when no seed measured it; ``in_episode_latency_ratio``
    compares the arms' in-episode means, taken in different runs (not comparable)."""
    per_seed = {seed: sum(r.success for r in recs) / len(recs) for seed, recs in runs.items()}
    rates = list(per_seed.values())
    lat_v = [statistics.mean(r.latency_s for r in recs) for recs in runs.values()]
    lat_b = [statistics.mean(r.latency_s for r in base[seed]) for seed in runs]
    replayed = [info["latency"]["paired_ratio"] for info in (infos or {}).values()
                if isinstance(info, Mapping) and isinstance(info.get("latency"), Mapping)]
    # pairs are (seed, env, env_episode): one seed's episode k is paired with its own base
    steered = [_seeded(r, seed) for seed, recs in runs.items() for r in recs]
    frozen = [_seeded(r, seed) for seed in runs for r in base[seed]]
    cmp = paired_difference(steered, frozen, torch.Generator().manual_seed(0))
    allrecs = [r for recs in runs.values() for r in recs]
    return {
        "success_per_seed": per_seed,
        "success_mean": statistics.mean(rates),
        "success_std": statistics.stdev(rates) if len(rates) > 1 else 0.0,
        "paired_difference": cmp["difference"],
        "paired_ci": cmp["ci"],
        "pairs": cmp["pairs"],
        "prior_fraction": statistics.mean(r.prior_fraction for r in allrecs),
        "mean_t0": statistics.mean(r.mean_t0 for r in allrecs),
        "latency_ratio": 1.0 if is_base else (statistics.mean(replayed) if replayed else None),
        "latency_seeds": len(replayed),
        "in_episode_latency_ratio": (statistics.mean(lat_v) / statistics.mean(lat_b)
                                     if statistics.mean(lat_b) > 0 else None),
        "final_memory_size": statistics.mean(recs[-1].memory_size for recs in runs.values()),
    }


def _seeded(rec: EpisodeRecord, seed: int) -> EpisodeRecord:
    """``rec`` with its environment index made unique per seed (for pairing across seeds)."""
    return dataclasses.replace(rec, env=(seed, rec.env))


def ablation_table(study: str, summary: Mapping[str, Mapping[str, Any]]) -> str:
    """A markdown table of one study."""
    head = ("| variant | success (mean ± std over seeds) | paired diff vs base [95% CI] | "
            "decisions with prior | mean t0 | memory at end |")
    lines = [head, "|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lo, hi = s["paired_ci"]
        lines.append(
            f"| {name} | {s['success_mean']:.3f} ± {s['success_std']:.3f} "
            f"({len(s['success_per_seed'])} seeds) | "
            f"{s['paired_difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] (n={s['pairs']}) | "
            f"{s['prior_fraction']:.2f} | {s['mean_t0']:.2f} | {s['final_memory_size']:.0f} |"
        )
    return "\n".join(lines)
