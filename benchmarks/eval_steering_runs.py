"""Whether a deployment's decisions steer in stretches: how often a decision's outcome is its
predecessor's.

``RetrieveThenSteerPolicy.base_steps_during_search`` takes the base sampler's Euler steps
while a large memory's search runs on the background thread, but only where the last such
decision did not steer: a decision that steers drops those steps and loses the one under
way when the search ended, one that does not keeps them. That predictor pays where the
outcome (steered: some element starts from a prior at ``t0 < 1``; not: no prior, or
``t0 = 1``) repeats from one decision to the next. This script runs RtS deployments of the
shipped policy (``rts deploy``'s RtS arm: the Collector, the memory writer, the online gate
calibration) for each ``--shifts`` setting and ``--seeds`` seed and records every decision's
outcome (a module forward hook on the policy, which changes nothing), then reports per
setting the decisions, the share that steered, and the share whose outcome equals the
previous decision's in the same deployment (the predictor's hit rate), with the spread over
seeds.

Run: ``OMP_NUM_THREADS=1 python benchmarks/eval_steering_runs.py`` (writes its section of
docs/benchmarks.md; ``--no-write`` prints only).
"""

from __future__ import annotations

import argparse
import statistics
import sys

import torch
from _report import command_line, format_table, machine_info, write_section

from rts_torchrl.deploy.build import make_memory
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint
from rts_torchrl.deploy.deployment import run_arm
from rts_torchrl.modules import RetrieveThenSteerPolicy
from rts_torchrl.policies import ReferenceVLA

SHIFTS = {"layout 0.1": {"layout": 0.1}, "default": "default", "none": "none"}


def outcomes_of(cfg: DeployConfig, frozen) -> list[bool]:
    """Each decision's outcome in one RtS deployment of ``cfg``: whether it steered."""
    seen: list[bool] = []

    def record(module, args, out):
        if isinstance(module, RetrieveThenSteerPolicy):
            has, t0 = out["rts", "has_prior"], out["rts", "t0"]
            seen.append(bool((has & (t0 < 1.0)).any()))

    handle = torch.nn.modules.module.register_module_forward_hook(record)
    try:
        memory = make_memory(cfg, frozen, 1)
        run_arm(cfg, frozen, "rts", memory=memory)
        memory.close()
    finally:
        handle.remove()
    return seen


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10, help="episodes per deployment")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000, 30_000])
    parser.add_argument("--shifts", nargs="+", default=list(SHIFTS), choices=list(SHIFTS))
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")

    frozen = None
    headers = ["setting", "decisions", "steered", "outcome = previous (median, range over seeds)"]
    rows = []
    for name in args.shifts:
        steered, repeated, counts = [], [], []
        for seed in args.seeds:
            cfg = DeployConfig.from_dict({"episodes": args.episodes, "seed": seed,
                                          "progress": False, "logger": "",
                                          "env": {"shift": SHIFTS[name]},
                                          "latency": {"decisions": 0}})
            if frozen is None:
                frozen = ReferenceVLA.load(str(resolve_checkpoint(cfg.checkpoint)))
            seen = outcomes_of(cfg, frozen)
            if len(seen) < 2:
                raise RuntimeError(f"{name}, seed {seed}: {len(seen)} decisions recorded; "
                                   "expected the deployment's decisions")
            counts.append(len(seen))
            steered.append(sum(seen) / len(seen))
            repeated.append(sum(a == b for a, b in zip(seen, seen[1:])) / (len(seen) - 1))
            print(f"{name}, seed {seed}: {len(seen)} decisions, steered {steered[-1]:.3f}, "
                  f"outcome = previous {repeated[-1]:.3f}", flush=True)
        rows.append([name, f"{sum(counts)}", f"{statistics.median(steered):.3f} "
                     f"({min(steered):.3f}-{max(steered):.3f})",
                     f"{statistics.median(repeated):.3f} "
                     f"({min(repeated):.3f}-{max(repeated):.3f})"])
    print(format_table(headers, rows))
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}`; RtS deployments of the shipped transfer-cube policy "
            f"({args.episodes} episodes each, seeds {', '.join(map(str, args.seeds))}); a "
            "decision steered where some element started from a prior at t0 < 1; the last "
            "column is the share of decisions (from a deployment's second) whose outcome is "
            "the previous decision's: the hit rate of the last-outcome rule of "
            "`RetrieveThenSteerPolicy.base_steps_during_search`. Steered and repeated are "
            "per deployment: median (range) over the seeds.", "",
            f"Machine: {machine_info()}", "", format_table(headers, rows, markdown=True),
        ])
        write_section("Steering in stretches: outcome of a decision vs its predecessor", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
