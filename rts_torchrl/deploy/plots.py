"""Figures of deployments and studies (matplotlib, Agg backend).

Every function takes the records of :class:`~rts_torchrl.envs.EpisodeRecord` (or a study's
summary) and writes a PNG to ``path``, a file name or a binary file object (the report
inlines them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from rts_torchrl.envs.episodes import EpisodeRecord

__all__ = ["plot_cumulative_success", "plot_study", "plot_episode_outcomes", "plot_steering",
           "plot_memory_growth"]

_LABELS = {"base": "frozen base", "rts": "Retrieve-then-Steer"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_cumulative_success(records: Mapping[str, Sequence[EpisodeRecord]], path: str | Path | IO,
                            title: str = "") -> None:
    """Cumulative success rate vs episode index, one line per arm (the paper's Fig. 1 style)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    for arm, recs in records.items():
        wins, curve = 0, []
        for i, r in enumerate(recs, 1):
            wins += bool(r.success)
            curve.append(wins / i)
        ax.plot(range(1, len(recs) + 1), curve, label=_LABELS.get(arm, arm))
    ax.set_xlabel("episode")
    ax.set_ylabel("cumulative success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_study(study: str, summary: Mapping[str, Mapping[str, Any]], path: str | Path | IO) -> None:
    """Bar chart of one study: success per variant, mean and std over seeds, base marked."""
    plt = _pyplot()
    names = list(summary)
    means = [summary[n]["success_mean"] for n in names]
    stds = [summary[n]["success_std"] for n in names]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.8 * len(names) + 1.5), 3.2), dpi=110)
    colors = ["#999999" if summary[n]["prior_fraction"] == 0 else "#3b75af" for n in names]
    ax.bar(range(len(names)), means, yerr=stds, color=colors, capsize=3)
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.set_title(f"{study} (mean ± std over seeds)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _save(fig, path) -> None:
    plt = _pyplot()
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def plot_episode_outcomes(records: Mapping[str, Sequence[EpisodeRecord]], path: str | Path | IO,
                          title: str = "") -> None:
    """One row per arm, one cell per episode in pairing order (``env``, ``env_episode``):
    green for a success, a shade of red for a failure (darker the earlier the stage it
    stopped at); the number in a cell is its max stage when there is room."""
    from matplotlib.colors import ListedColormap

    plt = _pyplot()
    arms = list(records)
    keys = sorted({(r.env, r.env_episode) for recs in records.values() for r in recs})
    col = {k: i for i, k in enumerate(keys)}
    stages = max([1] + [r.max_stage for recs in records.values() for r in recs])
    # value: -1 missing, 0..stages-1 failed at that stage, stages = success
    grid = np.full((len(arms), len(keys)), -1.0)
    for i, arm in enumerate(arms):
        for r in records[arm]:
            grid[i, col[(r.env, r.env_episode)]] = stages if r.success else min(r.max_stage, stages - 1)
    reds = plt.get_cmap("Reds")
    colors = ["#eeeeee"] + [reds(0.85 - 0.5 * s / max(1, stages - 1)) for s in range(stages)] + ["#3a9a5b"]
    fig, ax = plt.subplots(figsize=(min(12.0, max(5.0, 0.12 * len(keys) + 1.5)), 0.55 * len(arms) + 1.1),
                           dpi=110)
    ax.imshow(grid + 1, cmap=ListedColormap(colors), vmin=0, vmax=stages + 1, aspect="auto",
              interpolation="nearest")
    ax.set_yticks(range(len(arms)), [_LABELS.get(a, a) for a in arms], fontsize=8)
    step = max(1, len(keys) // 12)
    ax.set_xticks(range(0, len(keys), step), [str(i) for i in range(0, len(keys), step)], fontsize=7)
    ax.set_xlabel("episode (pairing index: same initial state in every arm)", fontsize=8)
    if len(keys) <= 40:
        for i in range(len(arms)):
            for j in range(len(keys)):
                if grid[i, j] >= 0 and grid[i, j] < stages:
                    ax.text(j, i, f"{int(grid[i, j])}", ha="center", va="center", fontsize=6,
                            color="white")
    ax.set_title(title or "green: success; red: failed (number: the max stage it reached)",
                 fontsize=8)
    _save(fig, path)


def _rolling(values: Sequence[float], window: int) -> list[float]:
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def plot_steering(records: Sequence[EpisodeRecord], path: str | Path | IO, title: str = "") -> None:
    """The share of decisions with a prior (steered) and the mean ``t0`` of every episode, in
    the order episodes ended, with a rolling mean over 10 episodes."""
    plt = _pyplot()
    x = range(1, len(records) + 1)
    share = [r.prior_fraction for r in records]
    t0 = [r.mean_t0 for r in records]
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    ax.plot(x, share, "o", ms=3, color="#3b75af", alpha=0.5)
    ax.plot(x, _rolling(share, 10), color="#3b75af", label="decisions steered (share)")
    ax.plot(x, t0, "s", ms=3, color="#dd8452", alpha=0.5)
    ax.plot(x, _rolling(t0, 10), color="#dd8452", label="mean t0 (1 = base sampler)")
    ax.set_xlabel("episode")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title or "steering over the deployment (dots: episodes; lines: 10-episode mean)",
                 fontsize=9)
    _save(fig, path)


def plot_memory_growth(records: Sequence[EpisodeRecord], path: str | Path | IO,
                       title: str = "") -> None:
    """Entries in the success memory after every episode; filled markers for the episodes
    that were committed to it."""
    plt = _pyplot()
    x = list(range(1, len(records) + 1))
    size = [r.memory_size for r in records]
    fig, ax = plt.subplots(figsize=(6, 3.0), dpi=110)
    ax.step(x, size, where="post", color="#3b75af")
    kept = [(i, s) for i, s, r in zip(x, size, records) if r.committed]
    if kept:
        ax.plot(*zip(*kept), "o", ms=3, color="#3a9a5b", label="episode committed")
        ax.legend(fontsize=7)
    ax.set_xlabel("episode")
    ax.set_ylabel("memory entries")
    ax.grid(alpha=0.3)
    ax.set_title(title or "success memory growth", fontsize=9)
    _save(fig, path)
