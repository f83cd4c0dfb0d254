"""Best-of-N against RtS in one harness: the paired comparison of docs/results.md.

Reads the cached runs of ``rts ablate study=[best_of_n]`` (run it first, see the command
printed below) and pairs every variant with full RtS and with the frozen base episode by
episode (same seeds, same initial states): success, paired differences with bootstrap CIs,
and the decision latency each variant's replay measured (RtS-arm decisions replayed through
the base sampler and the variant, interleaved: ``summary.latency_ratio`` of its runs).

Run: ``python benchmarks/eval_best_of_n.py`` (``--out`` the ablation's out_dir).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import format_table, write_section  # noqa: E402

from rts_torchrl.deploy.ablation import cached_runs, study_variants  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/grid_crn")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000, 30_000])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--layout", type=float, default=0.1)
    parser.add_argument("--nominal", action="store_true",
                        help="the runs under env.shift=none instead of the layout shift")
    parser.add_argument("--variants", nargs="+", default=None,
                        help="only these variants (base and full RtS are always in)")
    parser.add_argument("--rts-latency", default="outputs/rts_latency",
                        help="rts deploy arms=[rts] runs (s<seed>/results.json) of the same "
                             "settings: the full RtS row's latency (its cached ablation runs "
                             "predate the replay)")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    from torchrl.collectors import bootstrap_estimate, paired_comparison

    shift = "none" if args.nominal else {"layout": args.layout}
    deploy = {"episodes": args.episodes, "env": {"shift": shift, "shift_seed": 0}, "logger": ""}
    shift_arg = "env.shift=none" if args.nominal else \
        f"'env.shift={{layout: {args.layout}}}' env.shift_seed=0"
    success, latency, reruns = {}, {}, []
    for name, override in study_variants("best_of_n"):
        if args.variants and override and name not in args.variants and name != "full RtS":
            continue
        runs = cached_runs(args.out, deploy, override, args.seeds)
        if runs is None:
            raise SystemExit(f"the runs of {name!r} are missing: run rts ablate "
                             f"'study=[best_of_n]' 'seeds={args.seeds}' episodes={args.episodes} "
                             f"{shift_arg} out_dir={args.out} first.")
        wins = [float(r["success"]) for run in runs
                for r in sorted(run["records"], key=lambda r: (r["env"], r["env_episode"]))]
        ratios = [float(run["info"]["latency"]["paired_ratio"]) for run in runs
                  if run.get("info", {}).get("latency") is not None]
        if name == "full RtS" and not ratios and not args.nominal:
            for seed in args.seeds:
                path = Path(args.rts_latency) / f"s{seed}" / "results.json"
                if path.exists():
                    result = json.loads(path.read_text())
                    ratios.append(float(result["latency"]["paired_ratio"]))
                    reruns.append(float(result["summary"]["rts"]["success_rate"]))
        success[name] = torch.tensor(wins)
        latency[name] = ratios
    gen = torch.Generator().manual_seed(0)
    headers = ["variant", "success [95% CI]", "vs base [95% CI]", "vs full RtS [95% CI]",
               "decision latency / base (per seed)"]
    rows = []
    for name, wins in success.items():
        est = bootstrap_estimate(wins, statistic="mean", generator=gen)
        cells = [name, f"{float(est['estimate']):.3f} [{float(est['ci_low']):.3f}, "
                       f"{float(est['ci_high']):.3f}]"]
        for other in ("base", "full RtS"):
            if name == other:
                cells.append("")
                continue
            cmp = paired_comparison(wins, success[other], generator=gen)
            cells.append(f"{float(cmp['estimate']):+.3f} [{float(cmp['ci_low']):+.3f}, "
                         f"{float(cmp['ci_high']):+.3f}]")
        ratios = latency[name]
        cells.append(", ".join(f"{r:.2f}x" for r in ratios) if ratios else
                     ("1.00x (it is the base)" if name == "base" else "not replayed (cached run)"))
        rows.append(cells)
    print(format_table(headers, rows))
    n = len(next(iter(success.values())))
    cached = success["full RtS"].reshape(len(args.seeds), -1).mean(-1).tolist()
    rerun_line = ""
    if reruns:
        rerun_line = (f"The full RtS latencies come from `rts deploy arms=[rts]` reruns of the "
                      f"same settings ({args.rts_latency}/s<seed>, success "
                      f"{', '.join(f'{x:.3f}' for x in reruns)} vs the cached runs' "
                      f"{', '.join(f'{x:.3f}' for x in cached)}).")
        print(rerun_line)
    if not args.no_write:
        import shlex

        flags = shlex.join(a for a in sys.argv[1:] if a != "--no-write")
        picked = ""
        if args.variants:
            names = ",".join(f"'{v}'" for v in ["full RtS", *args.variants])
            picked = f' "variant=[{names}]"'
        md = "\n".join([
            f"Command: `rts ablate 'study=[best_of_n]'{picked} 'seeds={args.seeds}' "
            f"episodes={args.episodes} {shift_arg} "
            f"out_dir={args.out} logger= report=false`, then "
            f"`{' '.join(['python benchmarks/eval_best_of_n.py', *([flags] if flags else [])])}`"
            f" ({n} paired episodes per variant: {len(args.seeds)} seeds x {args.episodes}).",
            "",
            format_table(headers, rows, markdown=True),
            "",
            rerun_line,
        ])
        title = "Best-of-N vs RtS in one harness (issue 14, part 4)"
        write_section(f"{title}, nominal" if args.nominal else title, md, path="docs/results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
