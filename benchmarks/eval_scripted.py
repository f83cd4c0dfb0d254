"""Success rates of the scripted demonstrators, in end-effector space and as joint replays.

For each task (``transfer_cube``, ``insertion``) and each seed in
``[--seed-offset, --seed-offset + --episodes)``, physics only (``cameras=()``), episodes
of 400 control steps ending at stage 4 (``terminate_on_success=True``):

* ``ee``: the EE demonstrator (:class:`~rts_torchrl.envs.scripted.ScriptedTransferCube`,
  :class:`~rts_torchrl.envs.scripted.ScriptedInsertion`) in
  ``AlohaBimanualEnv(task, action_mode="ee")``, seeded with ``env.set_seed(seed)``;
* ``joint replay``: :func:`~rts_torchrl.envs.scripted.record_joint_trajectory` records
  the EE rollout's joint trajectory on the same seed (a separate, full-length EE run),
  and :class:`~rts_torchrl.envs.scripted.JointReplay` (default joint servo, gain 1)
  replays it in ``action_mode="joint"`` with the same seed;
* ``joint replay, plain``: the same trajectory replayed with ``gain=0`` (targets exactly
  as recorded).

Success is the env's ``success`` (stage 4); steps to success count control steps. The
table (successes, rate, mean steps to success over the successful episodes, the failing
seeds, wall time) is printed and written, with the command and machine, to the
"Scripted demonstrators" section of ``docs/scripted.md``. Target: >= 95% for ``ee`` and
``joint replay`` on every task; the script exits with status 1, after writing, if one
misses it.

Run from the repository root::

    python benchmarks/eval_scripted.py [--episodes 50] [--seed-offset 0] [--actions-per-step 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import REPO_ROOT, command_line, format_table, machine_info, write_section  # noqa: E402

from rts_torchrl.envs import TASKS, AlohaBimanualEnv, get_task  # noqa: E402
from rts_torchrl.envs.scripted import (  # noqa: E402
    JointReplay,
    record_joint_trajectory,
    run_episode,
)

TARGET = 0.95
REPORT = "docs/scripted.md"
TITLE = "Scripted demonstrators"
_FILE_HEADER = """# Scripted demonstrators

Success rates of the scripted demonstrators of `rts_torchrl.envs.scripted`, produced by
the command named in the section below, run from the repository root; re-running it
replaces the section in place.
"""


class Tally:
    def __init__(self) -> None:
        self.successes = 0
        self.steps: list[int] = []
        self.failed: list[int] = []
        self.seconds = 0.0

    def add(self, seed: int, success: bool, steps: int, seconds: float) -> None:
        self.seconds += seconds
        if success:
            self.successes += 1
            self.steps.append(steps)
        else:
            self.failed.append(seed)


def evaluate(task: str, seeds: list[int], actions_per_step: int) -> dict[str, Tally]:
    n = actions_per_step
    ee_env = AlohaBimanualEnv(task, action_mode="ee", cameras=(), actions_per_step=n)
    joint_env = AlohaBimanualEnv(task, action_mode="joint", cameras=(), actions_per_step=n)
    tallies = {"ee": Tally(), "joint replay": Tally(), "joint replay, plain": Tally()}
    for seed in seeds:
        start = time.perf_counter()
        res = run_episode(ee_env, get_task(task).demonstrator(actions_per_step=n), seed=seed)
        tallies["ee"].add(seed, res.success, res.steps, time.perf_counter() - start)
        start = time.perf_counter()
        demo = record_joint_trajectory(task, seed)
        record_s = time.perf_counter() - start
        for mode, gain in (("joint replay", 1.0), ("joint replay, plain", 0.0)):
            start = time.perf_counter()
            res = run_episode(joint_env, JointReplay(demo, n, gain=gain), seed=seed)
            tallies[mode].add(seed, res.success, res.steps, time.perf_counter() - start + record_s)
    ee_env.close()
    joint_env.close()
    return tallies


def seed_ranges(seeds: list[int]) -> str:
    if not seeds:
        return "none"
    parts, start, prev = [], seeds[0], seeds[0]
    for s in seeds[1:] + [None]:
        if s is not None and s == prev + 1:
            prev = s
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if s is not None:
            start = prev = s
    return ", ".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--episodes", type=int, default=50, help="seeds per task")
    parser.add_argument("--seed-offset", type=int, default=0, help="first seed")
    parser.add_argument("--actions-per-step", type=int, default=1,
                        help="control steps per env step (the env's actions_per_step)")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    seeds = list(range(args.seed_offset, args.seed_offset + args.episodes))

    headers = ["task", "mode", "successes", "rate", "mean steps to success", "failed seeds",
               "wall s"]
    rows, missed = [], []
    for task in args.tasks:
        for mode, t in evaluate(task, seeds, args.actions_per_step).items():
            rate = t.successes / len(seeds)
            mean_steps = f"{sum(t.steps) / len(t.steps):.0f}" if t.steps else "-"
            rows.append([task, mode, f"{t.successes}/{len(seeds)}", f"{100 * rate:.0f}%",
                         mean_steps, seed_ranges(t.failed), f"{t.seconds:.1f}"])
            if mode != "joint replay, plain" and rate < TARGET:
                missed.append(f"{task} {mode}")
            print("  ".join(rows[-1]), flush=True)

    print()
    print(format_table(headers, rows))
    markdown = "\n".join([
        f"Command: `{command_line()}`",
        "",
        f"Machine: {machine_info()}.",
        "",
        f"Seeds: {seed_ranges(seeds)} ({len(seeds)} per task; the env samples each layout "
        "from `env.set_seed(seed)` before its reset). Physics only (`cameras=()`), "
        f"`max_steps=400`, `actions_per_step={args.actions_per_step}`, episodes end at "
        "stage 4 (`terminate_on_success=True`). `ee`: the EE demonstrator in "
        '`action_mode="ee"`; `joint replay`: the joint trajectory recorded from a '
        "full-length EE run on the same seed (`record_joint_trajectory`), replayed in "
        '`action_mode="joint"` by `JointReplay` (joint servo gain 1, the default); '
        "`joint replay, plain`: the same trajectory with `gain=0`. Steps to success count "
        "control steps, averaged over the successful episodes; wall time per row includes "
        "the recording run for the replays.",
        "",
        format_table(headers, rows, markdown=True),
        "",
        f"Target: >= {100 * TARGET:.0f}% for `ee` and `joint replay` on every task: "
        + ("met." if not missed else f"missed by {', '.join(missed)}."),
    ])
    report = REPO_ROOT / REPORT
    if not report.exists():
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(_FILE_HEADER)
    path = write_section(TITLE, markdown, path=REPORT)
    print(f"\nwrote {path}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
