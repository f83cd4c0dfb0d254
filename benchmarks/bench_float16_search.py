"""The memory's exact search with its float16 pre-scan vs the float32 scan.

``SuccessMemory.search`` of one query (k = 10, gate 0.5) over ``N`` deployment-size keys
(``--dim`` 1152), once with the float16 copy of the keys (:class:`~rts_torchrl.memory.Float16KeyCodes`:
scan the copy, bound every score, rerank the rows that can still be in the top 10 with the
float32 keys) and once with ``float16_search=False`` (the float32 scan), interleaved call by
call in one run. Before each timed call a 64 MB buffer is written, so the keys come from
memory, not from the caches, as inside a decision (the frozen policy's evaluations run between
two searches); ``--warm`` also times the calls back to back.

Memories (keys of unit norm, one query per memory; the copy is built before timing):

- ``random``: unit Gaussian keys (no structure; the query's neighbours are far);
- ``situations``: 10 % of the entries noisy copies of the query's key (relative noise up to
  0.6, bench_decision's synthetic memory), the rest around 1,000 other random directions;
- ``all near``: every entry a noisy copy of the query's key (bench_decision's default memory:
  the top similarities tie to 1e-6, the worst case for the bounds).

Each case also reports the share of the rows whose float32 similarity the search computed and
whether the result is the float32 scan's (similarities within 1e-6, every row found within
1e-6 of the scan's top 10: rows whose similarities tie to float rounding may differ).

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_float16_search.py`` (about 3 minutes).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, write_section  # noqa: E402
from bench_decision import fill_memory, fill_other_situations  # noqa: E402

from rts_torchrl.functional import _dtw_kernel  # noqa: E402
from rts_torchrl.memory import Float16KeyCodes, SuccessMemory  # noqa: E402

KINDS = ("random", "situations", "all near")


def build(kind: str, n: int, dim: int, gen: torch.Generator) -> tuple[SuccessMemory, torch.Tensor]:
    memory = SuccessMemory(dim, 2, 1, float16_search=True)
    query = torch.randn(dim, generator=gen)
    if kind == "random":
        for start in range(0, n, 20_000):
            rows = min(20_000, n - start)
            memory.extend(torch.randn(rows, dim, generator=gen), torch.zeros(rows, 2, 1))
    elif kind == "situations":
        fill_memory(memory, query, 10, n // 10, gen)
        fill_other_situations(memory, query, n - n // 10, 1000, 10, gen)
    else:
        fill_memory(memory, query, 50, n, gen)
    return memory, torch.nn.functional.normalize(query, dim=-1)[None]


def reranked(memory: SuccessMemory, query: torch.Tensor, k: int = 10) -> float:
    """Share of the rows whose float32 similarity the float16 search computes."""
    codes, n = memory._float16, len(memory)
    codes.sync(memory)
    found = _dtw_kernel.float16_topk(codes._codes[:n], codes._errors[:n], codes._norms[:n],
                                     memory.keys(), query[0].contiguous(), k, max_rerank=n)
    return found[2] / n


def same_result(memory: SuccessMemory, query: torch.Tensor, found, want) -> bool:
    """The float32 scan's top 10 up to float rounding: the same similarities (to 1e-6) and
    every row found within 1e-6 of the float32 top 10 (rows tied to rounding may differ)."""
    every = (query @ memory.keys().T)[0]
    last = float(want[0][0, -1])
    rows = found[1][0]
    clear = set((every > last + 1e-6).nonzero().squeeze(-1).tolist())
    return (bool((found[0] - want[0]).abs().max() <= 1e-6)
            and clear <= set(rows.tolist()) and bool((every[rows] >= last - 1e-6).all()))


def time_pair(memory: SuccessMemory, query: torch.Tensor, repeats: int,
              flush: torch.Tensor | None) -> dict[bool, float]:
    times: dict[bool, list[float]] = {True: [], False: []}
    for i in range(repeats):
        for flag in ((True, False) if i % 2 else (False, True)):
            memory.float16_search = flag
            if flush is not None:
                flush.add_(1.0)
            start = time.perf_counter()
            memory.search(query, 10, 0.5, normalized=True)
            times[flag].append(time.perf_counter() - start)
    memory.float16_search = True
    return {flag: 1e3 * statistics.median(t) for flag, t in times.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[1_000, 2_000, 5_000, 20_000, 60_000])
    parser.add_argument("--dim", type=int, default=1152)
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warm", action="store_true", help="also time back-to-back calls")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    if not _dtw_kernel.kernel_available():
        print(f"the compiled library is unavailable: {_dtw_kernel.kernel_info()['reason']}")
        return 1
    gen = torch.Generator().manual_seed(args.seed)
    flush = torch.empty(64 * 2**20 // 4)
    headers = ["N", "memory", "float32 scan ms", "float16 pre-scan ms", "ratio",
               "rows reranked", "same result"]
    if args.warm:
        headers[4:4] = ["warm float32 ms", "warm float16 ms"]
    rows = []
    for n in args.sizes:
        for kind in KINDS:
            memory, query = build(kind, n, args.dim, gen)
            threshold = Float16KeyCodes.MIN_VALUES
            used = n * args.dim >= threshold
            if not used:  # below the threshold the memory scans float32: time the copy anyway
                Float16KeyCodes.MIN_VALUES = 0
            try:
                found = memory.search(query, 10, 0.5, normalized=True)  # builds the copy
                memory.float16_search = False
                want = memory.search(query, 10, 0.5, normalized=True)
                memory.float16_search = True
                cold = time_pair(memory, query, args.repeats, flush)
                warm = time_pair(memory, query, args.repeats, None) if args.warm else None
            finally:
                Float16KeyCodes.MIN_VALUES = threshold
            same = same_result(memory, query, found, want)
            row = [f"{n:,}", kind + ("" if used else " (below MIN_VALUES)"),
                   f"{cold[False]:.3f}", f"{cold[True]:.3f}", f"{cold[False] / cold[True]:.2f}x",
                   f"{reranked(memory, query):.1%}", "yes" if same else "NO"]
            if warm is not None:
                row[4:4] = [f"{warm[False]:.3f}", f"{warm[True]:.3f}"]
            rows.append(row)
            print(" | ".join(row), flush=True)
            del memory
    print(format_table(headers, rows))
    per_entry = 2 * args.dim + 8
    detail = (f"Float16 copy: {per_entry:,} bytes per entry of {args.dim} values in RAM (the "
              f"float32 key {4 * args.dim:,}); used by the memory from "
              f"{Float16KeyCodes.MIN_VALUES:,} key values "
              f"({Float16KeyCodes.MIN_VALUES // args.dim:,} entries of {args.dim}); the rows below "
              "it are timed with the threshold lowered.")
    print(detail)
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}` (seed {args.seed}; {args.repeats} calls per path and "
            "memory, interleaved; each after a 64 MB write that pushes the keys out of the "
            "caches, as between two decisions; medians).", "",
            f"Machine: {machine_info()}", "",
            format_table(headers, rows, markdown=True), "", detail,
        ])
        write_section("Exact search: float16 pre-scan vs float32 scan", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
