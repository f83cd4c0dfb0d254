"""The pairwise progress critic as a success discriminator on held-out frozen-policy rollouts.

For each setting (``nominal``; ``layout0.3``, the object layout narrowed by 0.3) the frozen
policy ``--policy`` runs with its base sampler (as ``rts evaluate``) on seeds
``[--seed, --seed + --episodes)``, disjoint from the demonstration seeds (0-49) and from
``rts evaluate``'s 10000-10049; the top / wrist frames at every decision step and the env's
success label are recorded under ``outputs/critic_rollouts/<setting>/`` (reused when present
with the same seeds). Each episode is then calibrated with
``calibrate_episode(frames, T, estimator=CriticProgress(critic), interval=Delta, eta)``
(``Delta`` defaults to ``SuccessMemory``'s default interval), and "accepted" (``P >= eta``) is
compared with the true success: accuracy, precision, recall and F1 at ``eta`` (default
0.95), beside the paper's discriminator figures (VLAC on LIBERO-10: accuracy 0.676,
precision 0.970, recall 0.678, F1 0.798). Sweeping ``eta`` over the episodes' completion
scores gives the precision/recall curve, saved to ``docs/figures/critic_pr.png``. The
environment's stage signal (oracle estimator) is run on the same recordings as a check of
the pipeline (it must be exact). Everything is written to the "Progress critic as a success
discriminator" section of ``docs/critic.md``.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/eval_critic.py [--episodes 50] [--seed 20000]
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import shlex
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _report import REPO_ROOT, format_table, machine_info, write_section  # noqa: E402

from rts_torchrl.critic import CriticProgress, PairwiseProgressCritic  # noqa: E402
from rts_torchrl.critic.evaluation import (  # noqa: E402
    discriminator_metrics,
    discriminator_scores,
    load_rollouts,
    precision_recall_curve,
    record_rollouts,
)
from rts_torchrl.memory import EnvStageProgress, SuccessMemory, calibrate_episode  # noqa: E402

REPORT = "docs/critic.md"
TITLE = "Progress critic as a success discriminator"
SETTINGS = {"nominal": None, "layout0.3": {"layout": 0.3}}
PAPER = {"accuracy": 0.676, "precision": 0.970, "recall": 0.678, "f1": 0.798}
DEFAULT_INTERVAL = inspect.signature(SuccessMemory).parameters["interval"].default
_FILE_HEADER = """# Learned progress critic

The VLAC-style pairwise progress critic of `rts_torchrl.critic`, trained on the
scripted demonstrations and evaluated as the success discriminator of the success memory.
The section below is produced by the command named in it, run from the repository root;
re-running it replaces the section in place.
"""


def fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def get_rollouts(setting: str, shift, args, cameras) -> tuple[dict, float | None]:
    directory = Path(args.rollouts_dir) / setting
    if (directory / "rollouts.pt").exists() and not args.record:
        record = load_rollouts(directory)
        same = (record["meta"].get("seed") == args.seed
                and record["success"].numel() == args.episodes
                and all(c in record["cameras"] for c in cameras))
        if same and record["meta"].get("shift") == shift:
            return record, None
        print(f"{directory}: seeds/cameras/shift differ from the request; recording again")
    start = time.perf_counter()
    record_rollouts(args.policy, directory, seed=args.seed, episodes=args.episodes,
                    cameras=cameras, shift=shift, execute=args.execute)
    return load_rollouts(directory), time.perf_counter() - start


def oracle_check(record: dict) -> bool:
    """The env stage signal through the same pipeline must reproduce the success labels."""
    ok = True
    for e in range(record["success"].numel()):
        lo, hi = int(record["offsets"][e]), int(record["offsets"][e + 1])
        stages = record["stages"][lo:hi]
        cal = calibrate_episode(stages, hi - lo - 1, estimator=EnvStageProgress(4), interval=1)
        ok &= cal.accepted == bool(record["success"][e])
    return ok


def plot(curves: dict, points: dict, eta: float, path: Path) -> None:
    """Left: precision against recall as eta sweeps the completion scores (dots: ``eta``).
    Right: precision and recall against eta."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8.6, 3.5), dpi=100)
    styles = [("C0", "-", 2.6), ("C1", "--", 1.6), ("C2", ":", 1.6), ("C3", "-.", 1.6)]
    for (name, curve), (color, ls, lw) in zip(curves.items(), styles):
        r = [0.0] + curve["recall"].tolist()
        p = [1.0] + curve["precision"].tolist()
        ax.step(r, p, where="post", color=color, ls=ls, lw=lw, label=f"critic, {name}")
        m = points[name]
        if not math.isnan(m["precision"]):
            ax.plot(m["recall"], m["precision"], "o", color=color, ms=7)
        etas = curve["eta"].tolist()
        bx.step(etas, curve["precision"].tolist(), where="post", color=color, ls=ls, lw=lw,
                label=f"precision, {name}")
        bx.step(etas, curve["recall"].tolist(), where="post", color=color, ls=ls, lw=lw,
                alpha=0.45, label=f"recall, {name}")
    ax.plot(PAPER["recall"], PAPER["precision"], "k*", markersize=11,
            label="paper (VLAC, LIBERO-10)")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(0.4, 1.03)
    ax.set_title(f"precision / recall over eta (dots: eta = {eta})", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    bx.axvline(eta, color="k", lw=0.8, ls=":")
    bx.set_xlabel("eta (threshold on the completion score P)")
    bx.set_ylim(-0.02, 1.05)
    bx.set_title("precision (dark) and recall (light)", fontsize=9)
    bx.legend(fontsize=6, loc="lower left")
    for a in (ax, bx):
        a.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--critic", default="checkpoints/transfer_cube_critic.pt")
    parser.add_argument("--policy", default="checkpoints/transfer_cube_ee_flow.pt")
    parser.add_argument("--rollouts-dir", default="outputs/critic_rollouts")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--seed", type=int, default=20_000, help="first rollout seed")
    parser.add_argument("--episodes", type=int, default=50, help="rollouts per setting")
    parser.add_argument("--execute", type=int, default=10, help="actions executed per decision")
    parser.add_argument("--interval", type=int, default=DEFAULT_INTERVAL,
                        help="Delta in decisions (default: SuccessMemory's)")
    parser.add_argument("--extra-intervals", type=int, nargs="*", default=[2, 4],
                        help="further Delta values reported (same eta)")
    parser.add_argument("--eta", type=float, default=0.95)
    parser.add_argument("--record", action="store_true", help="record the rollouts again")
    parser.add_argument("--ablation", nargs="*", default=[], metavar="NAME=CHECKPOINT",
                        help="further critics scored on the same rollouts (Delta, eta as above)")
    parser.add_argument("--plot", default="docs/figures/critic_pr.png")
    parser.add_argument("--report", default=REPORT)
    parser.add_argument("--json", default="outputs/critic_rollouts/eval_critic.json")
    args = parser.parse_args()
    wall = time.perf_counter()
    os.chdir(REPO_ROOT)

    critic = PairwiseProgressCritic.load(args.critic)
    estimator = CriticProgress(critic)
    cameras = list(dict.fromkeys(["top", "left_wrist", "right_wrist", *critic.config.cameras]))
    headers = ["setting", "Delta", "episodes", "successes", "accepted", "TP/FP/FN/TN",
               "accuracy", "precision", "recall", "F1"]
    rows, curves, points, results, record_s, oracle = [], {}, {}, {}, {}, {}
    critic_s = 0.0
    frames_scored = 0
    for name in args.settings:
        record, seconds = get_rollouts(name, SETTINGS[name], args, cameras)
        record_s[name] = seconds
        oracle[name] = oracle_check(record)
        for interval in [args.interval, *args.extra_intervals]:
            start = time.perf_counter()
            res = discriminator_scores(record, estimator, interval=interval, eta=args.eta)
            if interval == args.interval:
                critic_s += time.perf_counter() - start
                frames_scored += int(record["offsets"][-1])
            m = discriminator_metrics(res["accepted"], res["success"])
            rows.append([name, interval, res["success"].numel(), int(res["success"].sum()),
                         int(res["accepted"].sum()), f"{m['tp']}/{m['fp']}/{m['fn']}/{m['tn']}",
                         fmt(m["accuracy"]), fmt(m["precision"]), fmt(m["recall"]), fmt(m["f1"])])
            print("  ".join(str(c) for c in rows[-1]), flush=True)
            if interval == args.interval:
                curves[name] = precision_recall_curve(res["score"], res["success"])
                points[name] = m
                results[name] = {"metrics": m, "score": res["score"].tolist(),
                                 "success": res["success"].tolist(),
                                 "seed": record["meta"].get("seed"),
                                 "max_stage": record["max_stage"].tolist(),
                                 "record_minutes": float(record["meta"].get("minutes", float("nan")))}
    ablation_rows = []
    for item in args.ablation:
        label, _, ckpt = item.partition("=")
        other = CriticProgress.from_checkpoint(ckpt)
        for name in args.settings:
            record = load_rollouts(Path(args.rollouts_dir) / name)
            res = discriminator_scores(record, other, interval=args.interval, eta=args.eta)
            m = discriminator_metrics(res["accepted"], res["success"])
            ablation_rows.append([f"{label}: {name}", args.interval, res["success"].numel(),
                                  int(res["success"].sum()), int(res["accepted"].sum()),
                                  f"{m['tp']}/{m['fp']}/{m['fn']}/{m['tn']}", fmt(m["accuracy"]),
                                  fmt(m["precision"]), fmt(m["recall"]), fmt(m["f1"])])
            print("  ".join(str(c) for c in ablation_rows[-1]), flush=True)
    rows.extend(ablation_rows)
    rows.append(["paper (VLAC critic, LIBERO-10)", "-", "-", "-", "-", "-",
                 *(fmt(PAPER[k]) for k in ("accuracy", "precision", "recall", "f1"))])
    print()
    print(format_table(headers, rows))

    # precision / recall at a few thresholds, and the best-F1 threshold (for reading only)
    sweep_rows = []
    for name, curve in curves.items():
        etas = curve["eta"]
        for eta in (0.5, 0.8, 0.9, 0.95, 0.99):
            scores = torch.tensor(results[name]["score"])
            m = discriminator_metrics(scores >= eta - 1e-9, torch.tensor(results[name]["success"]))
            sweep_rows.append([name, eta, fmt(m["precision"]), fmt(m["recall"]), fmt(m["f1"])])
        f1 = 2 * curve["precision"] * curve["recall"] / (curve["precision"] + curve["recall"]).clamp_min(1e-9)
        best = int(f1.argmax())
        sweep_rows.append([f"{name} (best F1)", f"{float(etas[best]):.3f}", fmt(float(curve['precision'][best])),
                           fmt(float(curve["recall"][best])), fmt(float(f1[best]))])
    plot(curves, points, args.eta, REPO_ROOT / args.plot)
    wall = time.perf_counter() - wall

    script = Path(sys.argv[0]).resolve()
    try:
        script = script.relative_to(REPO_ROOT)
    except ValueError:
        pass
    command = shlex.join(["python", str(script), *sys.argv[1:]])
    train = critic.extra.get("train", {})
    summary = critic.extra.get("summary", {})
    cal = summary.get("val_demo_calibration") or {}
    size_mb = Path(args.critic).stat().st_size / 2**20
    n_params = sum(p.numel() for p in critic.parameters())
    rec_lines = []
    for name in args.settings:
        r = results[name]
        rec_lines.append(
            f"`{name}`: {len(r['success'])} episodes, {sum(r['success'])} successes "
            f"({sum(r['success']) / len(r['success']):.2f}), max-stage counts "
            f"{[r['max_stage'].count(s) for s in range(5)]} (stages 0..4), "
            + (f"recorded in this run in {record_s[name]:.0f} s" if record_s[name] else
               f"recording reused from an earlier run ({r['record_minutes']:.1f} min to record)")
            + f"; oracle stage estimator through the same pipeline reproduces every label: "
            f"{'yes' if oracle[name] else 'NO'}."
        )
    md = "\n".join([
        f"Command: `OMP_NUM_THREADS=1 {command}`",
        "",
        f"Machine: {machine_info()}. Wall time of this run: {wall:.0f} s (critic scoring: "
        f"{1e3 * critic_s / max(1, frames_scored):.1f} ms per frame, all settings).",
        "",
        f"Critic: `{args.critic}` ({size_mb:.1f} MB, {n_params / 1e3:.0f}k parameters), cameras "
        f"{list(critic.config.cameras)} (pooling {list(critic.config.downsample)}), trained by "
        f"`rts train-critic` on `{train.get('data', '?')}` (demo seeds "
        f"{critic.extra.get('train_seeds', ['?'])[0]}-{critic.extra.get('train_seeds', ['?'])[-1]} "
        f"train, {critic.extra.get('val_seeds', [])} validate) and on "
        f"{len(critic.extra.get('failure_train_seeds', []))} scripted failure episodes of "
        f"{', '.join(f'`{f}`' for f in train.get('failures', [])) or 'none'} (failure fraction "
        f"{train.get('failure_fraction', '?')}; {len(critic.extra.get('failure_val_seeds', []))} more "
        f"held out): {summary.get('steps', '?')} steps in "
        f"{summary.get('minutes', float('nan')):.1f} min, final loss (EMA) "
        f"{fmt(summary.get('final_loss_ema'))}, validation loss {fmt(summary.get('final_val_loss'))} "
        f"(MSE on the c/100 scale); held-out demos accepted at eta = {args.eta}: "
        f"{cal.get('accepted', '?')}/{cal.get('episodes', '?')} successes, "
        f"{cal.get('failures_accepted', '?')}/{cal.get('failures', '?')} scripted failures (frames "
        f"every {train.get('eval_every', '?')} control steps).",
        "",
        f"Rollouts: frozen policy `{args.policy}`, base sampler, {args.execute} actions executed "
        f"per decision, seeds {args.seed}-{args.seed + args.episodes - 1} (disjoint from the "
        "demo seeds 0-49 and from `rts evaluate`'s 10000-10049; never used in training). "
        + " ".join(rec_lines),
        "",
        f"Discriminator: `calibrate_episode(frames, T, estimator=CriticProgress(critic), "
        f"interval=Delta, eta={args.eta})` on the top-camera (and wrist) frames at every decision "
        f"(T decisions, T + 1 frames); accepted = P >= eta. Delta = {args.interval} is "
        "`SuccessMemory`'s default; the other Delta rows are for reading only.",
        "",
        format_table(headers, rows, markdown=True),
        "",
        ("Ablation rows (`NAME: setting`) score other critic checkpoints on the same rollouts: "
         + ", ".join(f"`{a}`" for a in args.ablation) + ". " if args.ablation else "")
        + "The paper's row is VLAC (an InternVL-based critic with a reference video) on LIBERO-10, "
        "a different task suite and policy: a reference point, not a like-for-like comparison.",
        "",
        f"Precision / recall over eta (Delta = {args.interval}); the curve is "
        f"`{args.plot}`. The best-F1 threshold is read off these same test rollouts, so it is "
        "optimistic; eta = 0.95 is the paper's default, fixed before looking:",
        "",
        format_table(["setting", "eta", "precision", "recall", "F1"], sweep_rows, markdown=True),
        "",
        f"![precision/recall]({Path(args.plot).relative_to('docs') if args.plot.startswith('docs/') else args.plot})",
    ])
    report = REPO_ROOT / args.report
    if not report.exists():
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(_FILE_HEADER)
    path = write_section(TITLE, md, path=args.report)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"results": results, "rows": rows, "wall_s": wall}, indent=2))
    print(f"\nwrote {path}, {args.plot} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
