"""Deployment effect of a compiled aggregation path: RtS with the kernel vs its torch path.

``--compare karcher`` (default; session 12): the elite aggregation's SO(3) Karcher mean in
one compiled call (``csrc/so3.cpp``,
:func:`~rts_torchrl.functional._dtw_kernel.fused_karcher_mean`) vs its torch iteration, the rest of the aggregation on its torch path in both arms.
``--compare aggregation`` (session 13): the whole aggregation in one compiled call
(``csrc/aggregate.cpp``, :func:`~rts_torchrl.functional._dtw_kernel.fused_elite_aggregate`)
vs the torch aggregation with the compiled Karcher mean (what it replaced).
``--compare float16_search`` (session 14): the memory's exact search through the float16
pre-scan (``csrc/scan.cpp``, :class:`~rts_torchrl.memory.Float16KeyCodes`, forced at every
memory size) vs the float32 scan: the same rows by construction, their similarities summed in
another order.
``--compare last_bit`` (session 14): a placebo, the float32 scan with every returned
similarity moved by one ulp (a seeded coin for the direction) vs the float32 scan: how often,
and which way, episodes fork from the last bits alone.
``--compare one_call_steering`` (session 17): the stages after retrieval of each decision
(DTW filter, guidance, the gate's step rule, aggregation) in one compiled call
(``csrc/steer.cpp``, ``RetrieveThenSteerPolicy.one_call_steering``) vs the stages' own
forwards: the same candidates, masks and priors, ``t0`` to float rounding.
``--compare kernels``: both compiled calls (the shipped path) vs the torch aggregation with the
Karcher mean's torch iteration: the path every deployment table recorded before session 12
(the shift grid, the cross table, the ablations) ran, so the pairs say whether those tables
still describe the shipped code.

Neither is bit for bit (the C library's transcendentals, sums in candidate order), so priors
differ from the torch path's in the last float bits and a deployment may fork from there.
This runs the RtS arm twice per seed on the same seeded episodes and sampler noise
(``paired_noise``), with and without the kernel (switched off for this process only), and
pairs them by episode: success, the paired difference with TorchRL's bootstrap CI, and how
many episodes changed. The base arm is not run: it never aggregates.

Run: ``OMP_NUM_THREADS=1 python benchmarks/eval_karcher_kernel.py [--compare aggregation]
[--task insertion] [--shift-seed 1] [--checkpoint checkpoints/transfer_cube_ee_diffusion.pt
--sampler prior_guided_ddim]`` (default: transfer cube with its shipped policy, layout 0.1
region 0, the nominal setting and the default shift, seeds 10000 20000 30000, 40 episodes;
``--shift-seed`` picks the layout region, ``env.shift_seed``). Target (issue
12, for a path that is not bit for bit): paired difference within +-0.05.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, torch_path, write_section  # noqa: E402

from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint  # noqa: E402
from rts_torchrl.deploy.deployment import run_arm  # noqa: E402
from rts_torchrl.deploy.summary import paired_difference  # noqa: E402
from rts_torchrl.functional import _dtw_kernel  # noqa: E402
from rts_torchrl.memory import Float16KeyCodes, SuccessMemory  # noqa: E402
from rts_torchrl.modules import RetrieveThenSteerPolicy  # noqa: E402
from rts_torchrl.policies import load_policy  # noqa: E402

SETTINGS = {"layout 0.1": {"layout": 0.1}, "nominal": "none", "default shift": "default",
            "layout 0.2": {"layout": 0.2}, "layout 0.5": {"layout": 0.5},
            "lighting 0.1": {"lighting": 0.1}}
#: the settings a run without ``--settings`` deploys
DEFAULT_SETTINGS = ("layout 0.1", "nominal", "default shift")
#: --compare -> (kernel wrappers switched off in both arms, those switched off in the
#: torch arm, the arms' names, the section title)
COMPARISONS = {
    "karcher": (("fused_elite_aggregate",), ("fused_karcher_mean",),
                ("compiled Karcher mean", "the torch iteration"),
                "Compiled Karcher mean in deployment"),
    "aggregation": ((), ("fused_elite_aggregate",),
                    ("compiled aggregation", "torch aggregation with the compiled Karcher mean"),
                    "Compiled aggregation in deployment"),
    "kernels": ((), ("fused_elite_aggregate", "fused_karcher_mean"),
                ("compiled aggregation and Karcher mean",
                 "torch aggregation and Karcher iteration"),
                "Compiled aggregation and Karcher mean in deployment"),
    "float16_search": ((), ("float16_topk",),
                       ("float16 pre-scan", "float32 scan"),
                       "Float16 pre-scan of the exact search in deployment"),
    "last_bit": ((), (), ("similarities moved by one ulp", "float32 scan"),
                 "A last-bit change of the retrieved similarities in deployment"),
    "one_call_steering": ((), (), ("stages after retrieval in one call", "the stages' forwards"),
                          "The stages after retrieval in one compiled call, in deployment"),
}


@contextlib.contextmanager
def _stages_one_by_one():
    """Every RtS decision runs the stages' own forwards (``one_call_steering = False``)."""
    RetrieveThenSteerPolicy.one_call_steering = False
    try:
        yield
    finally:
        RetrieveThenSteerPolicy.one_call_steering = True


@contextlib.contextmanager
def _similarities_moved_by_one_ulp():
    """A placebo for a path that is not bit for bit: every similarity the memory's search
    returns moves by one float32 ulp, up or down by a seeded coin (the candidates, their order
    and the gate's mask unchanged), so the pairs measure how a deployment's episodes fork from
    the last bits alone."""
    search, gen = SuccessMemory.search, torch.Generator().manual_seed(0)

    def moved(self, *args, **kwargs):
        sims, rows, mask = search(self, *args, **kwargs)
        up = torch.rand(sims.shape, generator=gen) < 0.5
        target = torch.where(up, torch.full_like(sims, float("inf")),
                             torch.full_like(sims, float("-inf")))
        return torch.where(torch.isfinite(sims), torch.nextafter(sims, target), sims), rows, mask

    SuccessMemory.search = moved
    try:
        yield
    finally:
        SuccessMemory.search = search


@contextlib.contextmanager
def _float16_from_the_first_search():
    """The memory's exact search takes the float16 pre-scan at any size (the shipped
    memories stay below :attr:`Float16KeyCodes.MIN_VALUES`); the float32 arm's kernel
    declines, so that arm scans float32 as below the threshold."""
    threshold = Float16KeyCodes.MIN_VALUES
    Float16KeyCodes.MIN_VALUES = 0
    try:
        yield
    finally:
        Float16KeyCodes.MIN_VALUES = threshold


def run(setting: str, seed: int, episodes: int, kernel: bool, frozen, compare: str,
        task: str = "transfer_cube", shift_seed: int = 0, checkpoint: str | None = None,
        sampler: str | None = None):
    cfg = DeployConfig.from_dict({
        "episodes": episodes, "seed": seed, "progress": False, "logger": "", "report": False,
        "env": {"task": task, "shift": SETTINGS[setting], "shift_seed": shift_seed},
        "latency": {"decisions": 0},
        **({"checkpoint": checkpoint} if checkpoint else {}),
        **({"sampler": {"name": sampler}} if sampler else {})})
    always, compared, _, _ = COMPARISONS[compare]
    with contextlib.ExitStack() as stack:
        if compare == "float16_search":
            stack.enter_context(_float16_from_the_first_search())
        if compare == "one_call_steering" and not kernel:
            stack.enter_context(_stages_one_by_one())
        if compare == "last_bit" and kernel:
            stack.enter_context(_similarities_moved_by_one_ulp())
        for wrapper in always + (() if kernel else compared):
            stack.enter_context(torch_path(_dtw_kernel, wrapper))
        records, _ = run_arm(cfg, frozen, "rts")
    return records


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS),
                        choices=list(SETTINGS))
    parser.add_argument("--shift-seed", type=int, default=0,
                        help="layout region (env.shift_seed) of every setting")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000, 30_000])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--compare", choices=list(COMPARISONS), default="karcher",
                        help="which compiled path is compared with its torch path")
    parser.add_argument("--task", default="transfer_cube",
                        help="task of the registry, deployed with its shipped policy")
    parser.add_argument("--checkpoint", default=None,
                        help="another frozen policy (a checkpoint file or a LeRobot directory, "
                             "e.g. checkpoints/transfer_cube_ee_diffusion.pt); default: the "
                             "task's shipped one")
    parser.add_argument("--sampler", default=None,
                        help="the RtS arm's sampler (e.g. prior_guided_ddim for a diffusion "
                             "policy); default: the deployment config's")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    if not _dtw_kernel.kernel_available():
        print(f"the compiled library is unavailable: {_dtw_kernel.kernel_info()['reason']}")
        return 1
    checkpoint = args.checkpoint or DeployConfig.from_dict({"env": {"task": args.task}}).checkpoint
    frozen = load_policy(resolve_checkpoint(checkpoint))
    _, _, (fast_name, slow_name), title = COMPARISONS[args.compare]
    headers = ["setting", f"RtS, {fast_name} (per seed)", f"RtS, {slow_name} (per seed)",
               "paired diff [95% CI] (n)", "episodes that changed", "within +-0.05"]
    rows, ok, start = [], True, time.perf_counter()
    for setting in args.settings:
        fast, slow, per_seed = [], [], []  # records paired by (seed, env, episode)
        for seed in args.seeds:
            a, b = (run(setting, seed, args.episodes, kernel, frozen, args.compare, args.task,
                        args.shift_seed, args.checkpoint, args.sampler) for kernel in (True, False))
            fast += [_tag(r, len(per_seed)) for r in a]
            slow += [_tag(r, len(per_seed)) for r in b]
            per_seed.append((sum(r.success for r in a) / len(a), sum(r.success for r in b) / len(b)))
            print(f"{setting} seed {seed}: {fast_name} {per_seed[-1][0]:.3f}, "
                  f"{slow_name} {per_seed[-1][1]:.3f}", flush=True)
        cmp = paired_difference(fast, slow, torch.Generator().manual_seed(0))
        by = {(r.env, r.env_episode): r.success for r in slow}
        changed = sum(by[(r.env, r.env_episode)] != r.success for r in fast)
        within = abs(cmp["difference"]) <= 0.05
        ok &= within
        mean_a = sum(r.success for r in fast) / len(fast)
        mean_b = sum(r.success for r in slow) / len(slow)
        rows.append([
            setting,
            f"{mean_a:.3f} ({', '.join(f'{a:.3f}' for a, _ in per_seed)})",
            f"{mean_b:.3f} ({', '.join(f'{b:.3f}' for _, b in per_seed)})",
            f"{cmp['difference']:+.3f} [{cmp['ci'][0]:+.3f}, {cmp['ci'][1]:+.3f}] ({cmp['pairs']})",
            f"{changed}", "yes" if within else "no"])
    print(format_table(headers, rows))
    wall = time.perf_counter() - start
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}` ({wall / 60:.0f} min); seeds "
            f"{', '.join(map(str, args.seeds))}, {args.episodes} episodes each, task "
            f"`{args.task}` with "
            f"{f'the policy {args.checkpoint}' if args.checkpoint else 'its shipped policy'}"
            f"{f' and the {args.sampler} sampler' if args.sampler else ''}, region "
            f"(`env.shift_seed`) {args.shift_seed}, shipped config otherwise; the RtS arm only, {fast_name} "
            f"vs {slow_name} on the same seeded episodes and noise, paired by "
            "(seed, episode) with TorchRL's bootstrap CI.", "",
            f"Machine: {machine_info()}", "",
            format_table(headers, rows, markdown=True),
        ])
        if args.task != parser.get_default("task"):  # another task: its own section
            title += f", {args.task}"
        if args.checkpoint:  # another policy: its own section
            title += f", {Path(args.checkpoint).stem}"
        if args.shift_seed != parser.get_default("shift_seed"):
            title += f", region {args.shift_seed}"
        write_section(title, md, path="docs/results.md")
    return 0 if ok else 1


def _tag(record, seed_index: int):
    """The record with its seed folded into ``env`` (records of different seeds share
    ``(env, env_episode)``)."""
    from dataclasses import replace

    return replace(record, env=seed_index * 1000 + record.env)


if __name__ == "__main__":
    sys.exit(main())
