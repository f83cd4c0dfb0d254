"""Environment speed: our ALOHA env against the stock gym-aloha env, same run.

The stock ``gym_aloha`` env renders three 480x640 frames (top, angle, front_close) on every
control step, whatever its observation size. We time, in one run and on the same
transfer-cube joint-space task with a pose-holding action:

- ``stock gym_aloha``: ``gym_aloha.env.AlohaEnv("transfer_cube", obs_type="pixels_agent_pos")``;
- ``ours, same frames, every step``: the same three cameras at 480x640 rendered every step
  (shadows and reflections off);
- ``ours, same frames, decision steps``: the same three cameras at 480x640, rendered once per
  ``--chunk`` control steps (``actions_per_step=chunk``: a chunk slice per TorchRL step);
- ``ours, default``: the top camera at 96x128, every step and on decision steps;
- ``ours, physics only``: no camera.

steps/s counts control steps; decisions/s = steps/s / chunk (one policy query per chunk).
Target: ours >= 5x the stock env's decisions/s in the decision-step mode at equal frames.

Run: ``python benchmarks/bench_env.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, write_section  # noqa: E402

from rts_torchrl.envs import AlohaBimanualEnv  # noqa: E402

SAME_FRAMES = ("top", "angle", "front_close")


def time_stock(steps: int, seed: int) -> float:
    from gym_aloha.constants import START_ARM_POSE
    from gym_aloha.env import AlohaEnv

    env = AlohaEnv("transfer_cube", obs_type="pixels_agent_pos")
    env.reset(seed=seed)
    hold = np.array(START_ARM_POSE[:6] + [1.0] + START_ARM_POSE[8:14] + [1.0], dtype=np.float32)
    env.step(hold)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(hold)
    return steps / (time.perf_counter() - start)


def time_ours(steps: int, seed: int, *, cameras, image_size, chunk: int) -> float:
    env = AlohaBimanualEnv("transfer_cube", cameras=cameras, image_size=image_size,
                           actions_per_step=chunk, max_steps=10 * steps + 10, seed=seed)
    td = env.reset()
    hold = td["observation", "state"].clone()
    action = hold if chunk == 1 else hold.expand(chunk, 14).clone()
    td["action"] = action
    td = env.step(td)["next"]
    n = max(1, steps // chunk)
    start = time.perf_counter()
    for _ in range(n):
        td["action"] = action
        td = env.step(td)["next"]
    return n * chunk / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="control steps per measurement")
    parser.add_argument("--chunk", type=int, default=10, help="control steps per decision")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    chunk, steps = args.chunk, args.steps
    stock = time_stock(steps, args.seed)
    rows_spec = [
        ("ours, same frames, every step", SAME_FRAMES, (480, 640), 1, steps),
        ("ours, same frames, decision steps", SAME_FRAMES, (480, 640), chunk, steps * 2),
        ("ours, default (top 96x128), every step", ("top",), (96, 128), 1, steps * 4),
        ("ours, default (top 96x128), decision steps", ("top",), (96, 128), chunk, steps * 20),
        ("ours, physics only", (), (96, 128), chunk, steps * 50),
    ]
    headers = ["env", "frames rendered", "steps/s", "decisions/s", "vs stock (decisions/s)"]
    rows = [["stock gym_aloha", "3 x 480x640 every step", f"{stock:.1f}", f"{stock / chunk:.2f}", "1.0x"]]
    speed = {}
    for name, cams, size, n, s in rows_spec:
        sps = time_ours(s, args.seed, cameras=cams, image_size=size, chunk=n)
        speed[name] = sps
        frames = (f"{len(cams)} x {size[0]}x{size[1]} " + ("every step" if n == 1 else f"every {n} steps")) if cams else "none"
        rows.append([name, frames, f"{sps:.1f}", f"{sps / chunk:.2f}", f"{sps / stock:.1f}x"])
    print(format_table(headers, rows))
    ratio = speed["ours, same frames, decision steps"] / stock
    ok = ratio >= 5.0
    print(f"decision-step mode at equal frames: {ratio:.1f}x the stock env (target >= 5x): "
          f"{'met' if ok else 'NOT met'}")
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}` (seed {args.seed}; transfer cube, joint space, a "
            f"pose-holding action; one decision per {chunk} control steps; torch threads 1).",
            "",
            f"Machine: {machine_info()}",
            "",
            format_table(headers, rows, markdown=True),
            "",
            f"Decision-step mode at equal frames: **{ratio:.1f}x** the stock env's decisions/s "
            f"(target >= 5x: {'met' if ok else 'not met'}).",
        ])
        write_section("Environment speed", md)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
