"""Pairwise DTW: ``rts_torchrl.functional.pairwise_dtw`` vs dtaidistance and tslearn.

What is measured: the full symmetric ``K x K`` matrix of multivariate dependent DTW
distances between ``K`` action chunks of ``H = 50`` steps and ``D = 14`` dimensions
(one ALOHA action chunk), for ``K = 10`` and ``K = 20``. The data is random normal,
drawn once in float64 with ``--seed``:

* ours: ``pairwise_dtw`` on a float32 copy (the dtype of the policy's actions) and on
  the float64 data, both CPU tensors prepared before timing, with torch's default
  intra-op threads; and float32 again with one thread;
* ``dtaidistance.dtw_ndim.distance_matrix_fast`` (C, OpenMP; its default
  ``parallel=True`` and ``parallel=False``) and ``tslearn.metrics.cdist_dtw`` (numba,
  single-threaded by default) on the float64 numpy array.

All three are warmed up first (our C++ kernel builds on first use; tslearn JIT-compiles)
and checked to agree numerically. Everything is timed twice: on an otherwise idle machine,
and with a second process of our own spinning on the other core (``--no-load`` skips that
pass), the condition of a deployment beside another job. Each call is timed alone with ``time.perf_counter``,
the methods interleaved in ``--rounds`` blocks (so bursts of load on a shared machine hit
them alike), each block after one untimed call; the table reports medians and
interquartile ranges. The design target
(docs/DESIGN "Numbers we hold ourselves to") is "faster than both": the script exits
with status 1, after writing its section, if ours at either dtype (default threads) is
not faster than both baselines (their defaults) at every K in both conditions, or if ours
at one thread is not faster than dtaidistance's ``parallel=False``, or if the methods
disagree.

Run from the repository root::

    python benchmarks/bench_dtw.py [--repeats 200] [--baseline-repeats 50] [--seed 0]

It prints the table and replaces the "Pairwise DTW" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from contextlib import contextmanager

import numpy as np
import torch
from _report import (
    command_line,
    format_table,
    machine_info,
    print_table,
    timeit_interleaved,
    write_section,
)
from dtaidistance import dtw_ndim
from tslearn.metrics import cdist_dtw

from rts_torchrl.functional import pairwise_dtw
from rts_torchrl.functional._dtw_kernel import kernel_available

H, D = 50, 14
KS = (10, 20)
# Agreement tolerances against tslearn (float64): relative to the largest distance.
TOL = {"float64": 1e-9, "float32": 1e-5}

OURS32 = "rts_torchrl pairwise_dtw (float32)"
OURS64 = "rts_torchrl pairwise_dtw (float64)"
OURS32_1T = "rts_torchrl pairwise_dtw (float32, 1 thread)"
DTAI = "dtaidistance distance_matrix_fast"
DTAI_1T = "dtaidistance distance_matrix_fast (parallel=False)"
TSL = "tslearn cdist_dtw"


def one_thread(fn):
    """``fn`` run with torch's intra-op threads set to 1 (restored afterwards)."""

    def run():
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn()
        finally:
            torch.set_num_threads(threads)

    return run


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=200, help="timed calls for ours")
    parser.add_argument(
        "--baseline-repeats", type=int, default=50, help="timed calls for each baseline"
    )
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls before timing")
    parser.add_argument("--rounds", type=int, default=10, help="interleaved blocks per method")
    parser.add_argument("--seed", type=int, default=0, help="numpy seed of the random chunks")
    parser.add_argument(
        "--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone"
    )
    parser.add_argument(
        "--no-load", action="store_true", help="skip the pass with the other core kept busy"
    )
    return parser.parse_args()


def _spin(stop) -> None:
    """Busy loop until ``stop`` is set (the competing process)."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


@contextmanager
def busy_core():
    """A second process spinning (one core busy) for the duration of the block."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    proc = ctx.Process(target=_spin, args=(stop,), daemon=True)
    proc.start()
    time.sleep(0.5)  # let it reach its loop
    try:
        yield
    finally:
        stop.set()
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()


def measure(k: int, x64: np.ndarray, args: argparse.Namespace, condition: str = "idle"):
    """Agreement and timings at one ``K``: ``(table rows, agreement rows, verdicts)``."""
    t32 = torch.from_numpy(x64).to(torch.float32)
    t64 = torch.from_numpy(x64).clone()

    # Agreement with tslearn (these calls also warm every method up once).
    reference = cdist_dtw(x64)
    scale = float(np.abs(reference).max())
    agreement = []
    for dtype, tensor in (("float32", t32), ("float64", t64)):
        diff = float(np.abs(pairwise_dtw(tensor).double().numpy() - reference).max())
        agreement.append((f"ours {dtype} vs tslearn", k, diff, diff <= TOL[dtype] * scale))
    diff = float(np.abs(dtw_ndim.distance_matrix_fast(x64) - reference).max())
    agreement.append(("dtaidistance vs tslearn", k, diff, diff <= TOL["float64"] * scale))

    cases = {
        OURS32: lambda: pairwise_dtw(t32),
        OURS64: lambda: pairwise_dtw(t64),
        OURS32_1T: one_thread(lambda: pairwise_dtw(t32)),
        DTAI: lambda: dtw_ndim.distance_matrix_fast(x64),
        DTAI_1T: lambda: dtw_ndim.distance_matrix_fast(x64, parallel=False),
        TSL: lambda: cdist_dtw(x64),
    }
    # Each of our rows is compared with the dtaidistance row of the same threading.
    compare_to = {OURS32: DTAI, OURS64: DTAI, OURS32_1T: DTAI_1T}
    timings = timeit_interleaved(
        cases,
        repeats={
            name: args.repeats if name in compare_to else args.baseline_repeats for name in cases
        },
        warmup=args.warmup,
        rounds=args.rounds,
    )

    rows, verdicts = [], []
    tsl = timings[TSL].median
    for name, t in timings.items():
        dtai = timings[compare_to[name]].median if name in compare_to else None
        rows.append(
            [
                name,
                condition,
                k,
                k * (k - 1) // 2,
                f"{t.median:.3f}",
                f"{t.iqr:.3f}",
                f"{dtai / t.median:.1f}x" if dtai else "",
                f"{tsl / t.median:.1f}x" if dtai else "",
            ]
        )
        if name in (OURS32, OURS64):  # the target: our defaults vs their defaults
            verdicts.append((name, condition, k, t.median < dtai and t.median < tsl))
        elif name == OURS32_1T:  # and one thread vs their single-threaded kernel
            verdicts.append((name, condition, k, t.median < dtai))
    return rows, agreement, verdicts


def main() -> int:
    args = parse_args()
    rng = np.random.default_rng(args.seed)
    data = {k: rng.standard_normal((k, H, D)) for k in KS}
    info = machine_info()
    print(info)
    print(f"compiled DTW kernel in use: {kernel_available()}")

    rows, agreement, verdicts = [], [], []
    for k in KS:
        r, a, v = measure(k, data[k], args)
        rows += r
        agreement += a
        verdicts += v
    if not args.no_load:
        with busy_core():
            for k in KS:
                r, _, v = measure(k, data[k], args, "other core busy")
                rows += r
                verdicts += v

    headers = ["method", "load", "K", "pairs", "median ms", "IQR ms", "vs dtaidistance", "vs tslearn"]
    print()
    print_table(headers, rows)
    print()
    agree_rows = [
        [what, k, f"{diff:.2e}", "ok" if ok else "MISMATCH"] for what, k, diff, ok in agreement
    ]
    agree_headers = ["comparison", "K", "max abs diff", "within tol"]
    print_table(agree_headers, agree_rows)

    all_agree = all(ok for *_, ok in agreement)
    faster = all(ok for *_, ok in verdicts)
    conditions = "idle and with the other core busy" if not args.no_load else "idle"
    verdict = (
        "PASS: ours (float32 and float64, default threads) is faster than both "
        f"baselines at every K, {conditions}; ours at one thread is faster than "
        "dtaidistance parallel=False."
        if faster
        else "FAIL: ours is not faster at "
        + ", ".join(f"{name} ({cond}) K={k}" for name, cond, k, ok in verdicts if not ok)
        + "."
    )
    if not all_agree:
        verdict += " MISMATCH: the methods disagree beyond tolerance (see the agreement table)."
    print()
    print(verdict)

    section = f"""\
Command: `{command_line()}`

Machine: {info}. Compiled DTW kernel in use: {kernel_available()}.

Full symmetric `K x K` DTW matrix of `K` random-normal chunks, `H = {H}` steps,
`D = {D}` dims (seed {args.seed}). Ours runs on CPU tensors prepared before timing
(float32 copy, and the float64 data); both baselines run on the float64 numpy array
with their default settings (dtaidistance: C with OpenMP, `parallel=True`; tslearn:
numba, `n_jobs=None`, single-threaded), and dtaidistance also with `parallel=False`.
Ours computes the `K (K - 1) / 2` upper pairs with torch's intra-op threads
({torch.get_num_threads()} here), and with 1 thread (`torch.set_num_threads(1)` around the call). Every method is warmed up first
({args.warmup} untimed calls); medians and IQRs over {args.repeats} timed calls for
ours and {args.baseline_repeats} for each baseline, interleaved in {args.rounds} blocks per
method, each block after one untimed call.
Speedup = baseline median / our median, same run; each of our rows is compared with
the dtaidistance row of the same threading (default vs default, 1 thread vs
`parallel=False`) and with tslearn. The target is judged on our default rows against
the baselines' defaults, and the one-thread row against `parallel=False`. The
"other core busy" rows repeat the measurement while a second Python process spins on the
other core (started by the benchmark itself). Our kernel splits work over threads only
above ~2M DTW cells (pairs x H x W) per thread, and below that the torch ops around it
(gathering the pairs, the finiteness check) also run on one thread
(`rts_torchrl.functional._dtw_kernel.small_problem_threads`): at `K <= 20` (at most
190 x 50 x 50 cells) nothing waits for a thread the other process holds. Before that change
the default-thread rows took ~20 ms with the other core busy (torch split the ~10^5-element
gathers over 2 threads), 0.6x dtaidistance.

{format_table(headers, rows, markdown=True)}

Agreement with tslearn's distances (tolerance relative to the largest distance:
{TOL["float64"]:g} in float64, {TOL["float32"]:g} in float32):

{format_table(agree_headers, agree_rows, markdown=True)}

Target (faster than both): **{verdict}**
"""
    if not args.no_write:
        path = write_section("Pairwise DTW", section)
        print(f"wrote {path}")
    return 0 if (faster and all_agree) else 1


if __name__ == "__main__":
    sys.exit(main())
