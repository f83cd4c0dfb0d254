"""Figures of deployments and studies (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rts_torchrl.envs.episodes import EpisodeRecord

__all__ = ["plot_cumulative_success", "plot_study"]

_LABELS = {"base": "frozen base", "rts": "Retrieve-then-Steer"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_cumulative_success(records: Mapping[str, Sequence[EpisodeRecord]], path: str | Path,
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


def plot_study(study: str, summary: Mapping[str, Mapping[str, Any]], path: str | Path) -> None:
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
