"""Success rate of the scripted ``FetchPickAndPlace`` demonstrator.

What is measured: :class:`rts_torchrl.envs.fetch.ScriptedFetchPickAndPlace` run as the
policy of ``make_fetch_env("FetchPickAndPlace-v4")`` for one episode (``--max-steps``
steps, 50 by default, the registered episode length) per seed in
``[--first-seed, --first-seed + --episodes)``; before each episode the env is seeded
with ``env.set_seed(seed)``. An episode is a success when ``success``
(gymnasium-robotics' ``info["is_success"]``: block within 5 cm of the goal) holds on its
last step, the usual Fetch criterion; the table also gives the rate of episodes that are
successful on any step and the step of the first success. The design target is a final
success rate >= 90 %; the script exits with status 1 if it is missed.

Run from the repository root::

    python benchmarks/eval_fetch.py [--episodes 50] [--first-seed 0] [--max-steps 50]

It prints the table and rewrites docs/scripted_fetch.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from _report import REPO_ROOT, command_line, format_table, machine_info

from rts_torchrl.envs.fetch import ScriptedFetchPickAndPlace, make_fetch_env

TARGET = 0.9
REPORT = REPO_ROOT / "docs" / "scripted_fetch.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=50)
    parser.add_argument("--task", default="FetchPickAndPlace-v4")
    parser.add_argument("--no-report", action="store_true", help="do not write the markdown file")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")

    env = make_fetch_env(args.task, max_steps=args.max_steps)
    policy = ScriptedFetchPickAndPlace()
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    final, anytime, first_steps, failed = 0, 0, [], []
    start = time.perf_counter()
    for seed in seeds:
        env.set_seed(seed)
        rollout = env.rollout(args.max_steps, policy)
        success = rollout["next", "success"].reshape(-1)
        if bool(success[-1]):
            final += 1
        else:
            failed.append(seed)
        if bool(success.any()):
            anytime += 1
            first_steps.append(int(success.nonzero()[0]) + 1)
    elapsed = time.perf_counter() - start
    env.close()

    n = len(seeds)
    rate = final / n
    first = (
        f"{statistics.median(first_steps):.0f} (max {max(first_steps)})" if first_steps else "-"
    )
    headers = ["task", "episodes", "seeds", "success (last step)", "success (any step)",
               "first success step, median", "failed seeds", "wall time"]
    row = [args.task, n, f"{seeds[0]}..{seeds[-1]}", f"{100 * rate:.0f} %",
           f"{100 * anytime / n:.0f} %", first, ", ".join(map(str, failed)) or "none",
           f"{elapsed:.1f} s"]
    print(format_table(headers, [row]))
    print(f"success rate: {rate:.3f} ({final}/{n}); target >= {TARGET:.2f}")

    if not args.no_report:
        text = "\n".join([
            "# Scripted FetchPickAndPlace demonstrator",
            "",
            "`rts_torchrl.envs.fetch.ScriptedFetchPickAndPlace` (a stateless phase controller:",
            "approach above the block, descend, close, carry the block to the goal) on",
            "`make_fetch_env`, one episode per seed, the env seeded with `env.set_seed(seed)`.",
            "An episode succeeds when `success` (`info[\"is_success\"]`: block within 5 cm of",
            f"the goal) holds on its last step. Target: >= {100 * TARGET:.0f} %.",
            "",
            f"Command (from the repository root): `{command_line()}`",
            "",
            format_table(headers, [row], markdown=True),
            "",
            f"Machine: {machine_info()}",
            "",
        ])
        REPORT.parent.mkdir(parents=True, exist_ok=True)
        REPORT.write_text(text)
        print(f"wrote {REPORT.relative_to(REPO_ROOT)}")
    return 0 if rate >= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
