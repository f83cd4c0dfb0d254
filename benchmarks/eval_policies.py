"""The cross table of docs/results.md: task x policy kind x {base, RtS, best-of-N}, paired.

Reads the cached runs of ``rts ablate study=[best_of_n]`` (variants ``full RtS`` and
``best-of-4, density verifier``; the study always runs the base too) for every shipped
policy and setting, and pairs them episode by episode (same seeds, same initial states,
same sampler noise): success, paired differences with TorchRL's bootstrap CIs, and the
replayed decision latency of each steered arm relative to the base sampler
(``summary.latency_ratio`` of its runs: the RtS arm's decisions replayed through both paths,
interleaved). A missing run is printed with the command that makes it, and shown as
"not run".

Run: ``python benchmarks/eval_policies.py`` (``--out`` the ablation's out_dir).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NamedTuple

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import format_table, write_section  # noqa: E402

from rts_torchrl.deploy.ablation import _merge, cached_runs, study_variants  # noqa: E402
from rts_torchrl.deploy.config import resolve_checkpoint  # noqa: E402

_FLOW = "checkpoints/transfer_cube_ee_flow.pt"
_DIFFUSION = "checkpoints/transfer_cube_ee_diffusion.pt"
_LEROBOT = "checkpoints/transfer_cube_ee_lerobot_diffusion"
_INSERTION = "checkpoints/insertion_ee_flow.pt"
_ONLINE = {"agreement_scale": "online"}
SETTINGS = [("nominal", "none"), ("layout 0.1", {"layout": 0.1}),
            ("layout 0.3 (default shift)", {"layout": 0.3})]


class Row(NamedTuple):
    """One policy row group of the cross table."""

    task: str
    kind: str
    checkpoint: str
    sampler: str  #: the RtS column's sampler
    rts: dict = {}  #: RtS settings of the RtS column
    settings: list = SETTINGS
    base_sampler: str | None = None  #: the base column's sampler (``None``: the policy kind's)
    best_of_n: bool = True  #: run the best-of-4 column


POLICIES = [
    Row("transfer_cube", "flow (ReferenceVLA)", _FLOW, "prior_guided_flow"),
    Row("transfer_cube", "flow (ReferenceVLA), gate scale online", _FLOW, "prior_guided_flow", _ONLINE),
    Row("transfer_cube", "diffusion (ReferenceVLA, DDIM), gate scale fixed", _DIFFUSION,
        "prior_guided_ddim"),
    Row("transfer_cube", "diffusion (ReferenceVLA, DDIM), gate scale online", _DIFFUSION,
        "prior_guided_ddim", _ONLINE),
    Row("transfer_cube", "diffusion (ReferenceVLA, DDIM), no agreement gate", _DIFFUSION,
        "prior_guided_ddim", {"policy_agreement": False}, settings=SETTINGS[:2], best_of_n=False),
    Row("transfer_cube", "diffusion (ReferenceVLA, DDPM 100 steps, no gate)", _DIFFUSION,
        "prior_guided_ddpm", settings=SETTINGS[:2], base_sampler="ddpm",
        best_of_n=False),
    # not a competent policy (docs/lerobot.md): the default shift was not run
    Row("transfer_cube", "LeRobot DiffusionPolicy (DDIM), gate scale fixed", _LEROBOT,
        "prior_guided_ddim", settings=SETTINGS[:2]),
    Row("transfer_cube", "LeRobot DiffusionPolicy (DDIM), gate scale online", _LEROBOT,
        "prior_guided_ddim", _ONLINE, settings=SETTINGS[:2]),
    Row("insertion", "flow (ReferenceVLA)", _INSERTION, "prior_guided_flow",
        settings=SETTINGS),
]
ARMS = ("base", "full RtS", "best-of-4, density verifier")


def _runs(out: Path, deploy: dict, seeds: list[int], rts: dict,
          arms: tuple[str, ...]) -> dict[str, dict | None]:
    """Per variant of ``arms``: success (pooled, seed-major), per-seed latency ratios and the
    share of steered decisions, or ``None`` when not cached; ``rts`` settings apply to full RtS."""
    found = {}
    for name, override in study_variants("best_of_n"):
        if name not in arms:
            continue
        if name == "full RtS" and rts:
            override = _merge(dict(override), {"rts": dict(rts)})
        runs = cached_runs(out, deploy, override, seeds)
        if runs is None:
            found[name] = None
            continue
        records = [r for run in runs
                   for r in sorted(run["records"], key=lambda r: (r["env"], r["env_episode"]))]
        ratios = [float(run["info"]["latency"]["paired_ratio"]) for run in runs
                  if run.get("info", {}).get("latency") is not None]
        found[name] = {"wins": torch.tensor([float(r["success"]) for r in records]),
                       "ratios": ratios,
                       "steered": sum(float(r.get("prior_fraction", 0.0)) for r in records)
                       / len(records)}
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/grid_crn")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000, 30_000])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    from torchrl.collectors import bootstrap_estimate, paired_comparison

    gen = torch.Generator().manual_seed(0)
    headers = ["task", "policy", "setting", "base", "RtS", "best-of-4", "RtS - base [95% CI]",
               "best-of-4 - base [95% CI]", "RtS - best-of-4 [95% CI]", "RtS: decisions steered",
               "latency / base: RtS; best-of-4 (per seed)"]
    rows, commands = [], []

    def rate(v):
        if v is None:
            return "not run"
        est = bootstrap_estimate(v["wins"], statistic="mean", generator=gen)
        return f"{float(est['estimate']):.3f}"

    def diff(a, b):
        if a is None or b is None:
            return ""
        cmp = paired_comparison(a["wins"], b["wins"], generator=gen)
        return (f"{float(cmp['estimate']):+.3f} [{float(cmp['ci_low']):+.3f}, "
                f"{float(cmp['ci_high']):+.3f}]")

    def lat(v):
        if v is None or not v["ratios"]:
            return "-"
        return ", ".join(f"{r:.2f}x" for r in v["ratios"])

    for task, kind, checkpoint, sampler, rts, settings, base_sampler, best_of_n in POLICIES:
        for setting, shift in settings:
            deploy = {"episodes": args.episodes, "checkpoint": checkpoint,
                      "sampler": {"name": sampler}, "logger": "",
                      "env": {"task": task, "shift": shift, "shift_seed": 0}}
            if base_sampler is not None:
                deploy["base_sampler"] = base_sampler
            if not resolve_checkpoint(checkpoint).exists():
                print(f"{checkpoint} is missing: train it first (docs/policy.md)")
                rows.append([task, kind, setting, *["no checkpoint"] * 3, "", "", "", "", ""])
                continue
            runs = _runs(Path(args.out), deploy, args.seeds, rts, ARMS if best_of_n else ARMS[:2])
            shift_arg = "env.shift=none" if shift == "none" else (
                "'env.shift={" + ", ".join(f"{k}: {v}" for k, v in shift.items())
                + "}' env.shift_seed=0")
            # the best-of-4 column does not read the RtS settings: its runs are the fixed row's
            variants = "'full RtS'" if rts or not best_of_n else "'full RtS','best-of-4, density verifier'"
            command = (f"OMP_NUM_THREADS=1 rts ablate 'study=[best_of_n]' \"variant=[{variants}]\" "
                       f"'seeds={args.seeds}' "
                       f"episodes={args.episodes} {shift_arg} checkpoint={checkpoint} "
                       f"sampler={sampler}"
                       + ("" if base_sampler is None else f" base_sampler={base_sampler}")
                       + (" env.task=" + task if task != "transfer_cube" else "")
                       + f" out_dir={args.out} logger= report=false"
                       + "".join(f" rts.{k}={str(v).lower() if isinstance(v, bool) else v}"
                                 for k, v in rts.items()))
            commands.append(command)
            if any(v is None for v in runs.values()):
                print(f"missing runs for {kind} / {setting}: {command}")
            b, r, n = (runs.get(a) for a in ARMS)
            rows.append([task, kind, setting, rate(b), rate(r), rate(n), diff(r, b), diff(n, b),
                         diff(r, n), "" if r is None else f"{r['steered']:.2f}",
                         f"{lat(r)}; {lat(n)}"])
    print(format_table(headers, rows))
    if not args.no_write:
        n = len(args.seeds) * args.episodes
        md = "\n".join([
            f"Paired over {n} episodes per cell ({len(args.seeds)} deployment seeds "
            f"{args.seeds} x {args.episodes}); every arm of a row runs the same initial states "
            "and sampler noise. Best-of-4 is `sampler=best_of_n num_samples=4 verifier=density` "
            "(RtS's gates and memory, four chunks, the one the memory's kernel density scores "
            "highest). Latency: the steered arm's decisions replayed through the base sampler "
            "and the arm, interleaved (median ratio per seed; `-`: the cached run predates the "
            "replay). Commands (one per row; the `base` arm comes with the study; a run "
            "already cached by another study, e.g. the flow rows' best_of_n and shifts runs "
            "above, is read, not re-run; a gate-scale-online row's best-of-4 column is the "
            "fixed row's run, best-of-N has no agreement gate), then "
            "`python benchmarks/eval_policies.py`:",
            "",
            "```bash",
            *commands,
            "```",
            "",
            format_table(headers, rows, markdown=True),
        ])
        write_section("Across policy kinds: base, RtS and best-of-N (issue 14)", md,
                      path="docs/results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
