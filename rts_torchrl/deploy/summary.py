"""Statistics of a deployment: success with bootstrap CIs, paired differences, one table."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torchrl.collectors import bootstrap_estimate, paired_comparison

from rts_torchrl.deploy.config import ARMS
from rts_torchrl.envs.episodes import EpisodeRecord

__all__ = ["summarize", "paired_difference", "summary_table", "format_table"]


def paired_difference(steered: Sequence[EpisodeRecord], base: Sequence[EpisodeRecord],
                      generator: torch.Generator | None = None) -> dict[str, Any]:
    """Paired success difference ``steered - base`` over episodes with the same
    ``(env, env_episode)`` (the same seeded initial state), with TorchRL's bootstrap CI."""
    by_key = {(r.env, r.env_episode): r for r in base}
    pairs = [(r, by_key[(r.env, r.env_episode)]) for r in steered if (r.env, r.env_episode) in by_key]
    cmp = paired_comparison(torch.tensor([float(a.success) for a, _ in pairs]),
                            torch.tensor([float(b.success) for _, b in pairs]), generator=generator)
    return {
        "pairs": len(pairs),
        "difference": float(cmp["estimate"]),
        "ci": [float(cmp["ci_low"]), float(cmp["ci_high"])],
        "probability_of_improvement": float(cmp["probability_of_improvement"]),
        "same_initial_states": all(a.initial_state == b.initial_state for a, b in pairs),
    }


def summarize(records: Mapping[str, Sequence[EpisodeRecord]], seed: int = 0,
              latency: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Success with bootstrap CIs per arm, the paired RtS - base difference and the latencies.

    Each arm's ``in_episode_latency_ms`` is the mean decision latency its episodes saw; the
    arms run one after the other, so ``in_episode_latency_ratio`` (RtS / base of those) mixes
    the cost of steering with whatever else the machine did meanwhile. ``latency_ratio``, the
    comparable one, comes only from ``latency``: the replayed measurement of
    :func:`~rts_torchrl.deploy.latency.compare_latency` (its ``paired_ratio``).
    """
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, Any] = {}
    for arm, recs in records.items():
        succ = torch.tensor([float(r.success) for r in recs])
        est = bootstrap_estimate(succ, statistic="mean", generator=gen)
        n = len(recs)
        out[arm] = {
            "episodes": n,
            "success_rate": float(est["estimate"]),
            "success_ci": [float(est["ci_low"]), float(est["ci_high"])],
            "mean_max_stage": sum(r.max_stage for r in recs) / n,
            "in_episode_latency_ms": 1e3 * sum(r.latency_s for r in recs) / n,
            "prior_fraction": sum(r.prior_fraction for r in recs) / n,
            "mean_t0": sum(r.mean_t0 for r in recs) / n,
        }
    if "base" in records and "rts" in records:
        out["paired"] = paired_difference(records["rts"], records["base"], gen)
        base_ms = out["base"]["in_episode_latency_ms"]
        if base_ms > 0:
            out["in_episode_latency_ratio"] = out["rts"]["in_episode_latency_ms"] / base_ms
    if latency is not None:
        out["latency_ratio"] = float(latency["paired_ratio"])
    return out


def format_table(rows: Sequence[tuple[str, str]]) -> str:
    """Two aligned columns, the one printable table format of every command."""
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


def summary_table(summary: Mapping[str, Any], extra: Sequence[tuple[str, str]] = (),
                  latency: Mapping[str, Any] | None = None) -> str:
    """The printable table of :func:`summarize`'s result (plus ``extra`` rows); ``latency``
    (``results.json`` → ``latency``) details the comparable latency line."""
    rows = []
    for arm in ARMS:
        if arm in summary:
            s = summary[arm]
            lo, hi = s["success_ci"]
            rows.append((f"{arm} success", f"{s['success_rate']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]"
                         f"  ({s['episodes']} episodes)"))
    if "paired" in summary:
        p = summary["paired"]
        lo, hi = p["ci"]
        rows.append(("paired diff (RtS - base)", f"{p['difference']:+.3f}  95% CI [{lo:+.3f}, {hi:+.3f}]"
                     f"  ({p['pairs']} pairs)"))
        rows.append(("P(improvement)", f"{p['probability_of_improvement']:.3f}"))
    if "latency_ratio" in summary:
        detail = ""
        if latency is not None:
            detail = (f"  (median of {latency['decisions']} replayed decisions x "
                      f"{latency['repeats']}, interleaved; base {latency['base_ms']:.1f} ms, "
                      f"RtS {latency['rts_ms']:.1f} ms)")
        rows.append(("latency RtS / base", f"{summary['latency_ratio']:.2f}x{detail}"))
    for arm in ARMS:
        if arm in summary:
            rows.append((f"{arm} latency in episodes",
                         f"{summary[arm]['in_episode_latency_ms']:.1f} ms"))
    if "in_episode_latency_ratio" in summary:
        rows.append(("in-episode latency RtS / base",
                     f"{summary['in_episode_latency_ratio']:.2f}x  (arms run one after the "
                     "other, not comparable)"))
    if "rts" in summary:
        rows.append(("RtS decisions with a prior", f"{summary['rts']['prior_fraction']:.3f}"))
        rows.append(("RtS mean t0", f"{summary['rts']['mean_t0']:.3f}"))
    return format_table([*rows, *extra])
