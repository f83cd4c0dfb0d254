"""Exact retrieval: ``rts_torchrl.functional.cosine_topk`` vs faiss ``IndexFlatIP``.

What is measured: top-10 cosine retrieval over a memory of ``N`` pre-normalised
float32 keys of dimension ``D`` (default ``D = 512``, ``N`` = 5k, 100k and 1M), i.e.
``cosine_topk(query, keys, k=10, threshold=0.0, normalized=True)`` for one query
(``B = 1``, the per-step case) and for a batch of ``B = 8`` queries. One call reads
the whole table once, so the effective bandwidth is ``N * D * 4`` bytes / call time.
In the same run, as references:

* faiss-cpu ``IndexFlatIP.search`` (exact inner product, its default settings) over
  the same keys, for the same queries;
* ``keys.sum()``, one plain read pass over the same table: our own measurement of
  the bandwidth this machine actually gives torch, beside the ~23 GB/s stated in
  the project brief.

The largest table is allocated once (random normal rows, L2-normalised in place,
``--seed``) and sliced for the smaller ``N``. Each call is timed alone with
``time.perf_counter``, the cases of one ``N`` interleaved in ``--rounds`` blocks (so
bursts of load on a shared machine hit them alike), each block after one untimed call.
Medians over up to ``--repeats`` calls, fewer for slow cases: about ``--max-time``
seconds of timed calls per ``N``, at least 5 calls per case.

Run from the repository root (about 1 minute; the 1M x 512 table takes 2 GB, and
faiss holds its own 2 GB copy)::

    python benchmarks/bench_retrieval.py [--sizes 5000 100000 1000000] [--dim 512]

It prints the tables and replaces the "Retrieval" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys

import faiss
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
from torch import Tensor

from rts_torchrl.functional import cosine_topk

TOP_K = 10
THRESHOLD = 0.0
BATCH = 8
STATED_GBPS = 23.0  # from the project brief, not measured by us
OURS = "rts_torchrl cosine_topk"
FAISS = "faiss IndexFlatIP"
READ = "torch keys.sum() (read pass)"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[5_000, 100_000, 1_000_000], help="memory sizes N"
    )
    parser.add_argument("--dim", type=int, default=512, help="key dimension D")
    parser.add_argument("--repeats", type=int, default=200, help="most timed calls per case")
    parser.add_argument(
        "--max-time", type=float, default=12.0, help="seconds of timed calls per N, about"
    )
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls before timing")
    parser.add_argument("--rounds", type=int, default=10, help="interleaved blocks per case")
    parser.add_argument("--seed", type=int, default=0, help="torch seed of keys and queries")
    parser.add_argument(
        "--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone"
    )
    return parser.parse_args()


def normalized_randn(rows: int, dim: int, generator: torch.Generator) -> Tensor:
    """``[rows, dim]`` float32 random-normal rows with unit L2 norm, normalised in place."""
    out = torch.randn(rows, dim, generator=generator, dtype=torch.float32)
    for block in out.split(1 << 16):
        block.div_(block.norm(dim=1, keepdim=True))
    return out


def gbps(n: int, dim: int, ms: float) -> float:
    """Effective bandwidth of reading an ``[n, dim]`` float32 table once in ``ms``."""
    return n * dim * 4 / (ms * 1e-3) / 1e9


def measure(keys: Tensor, queries: Tensor, args: argparse.Namespace):
    """Timings of every case over ``keys``, and one agreement row against faiss."""
    n, dim = keys.shape
    index = faiss.IndexFlatIP(dim)
    index.add(keys.numpy())
    q1, q8 = queries[:1], queries
    q1_np, q8_np = q1.numpy(), q8.numpy()
    cases = {
        (OURS, 1): lambda: cosine_topk(q1, keys, TOP_K, THRESHOLD, normalized=True),
        (OURS, BATCH): lambda: cosine_topk(q8, keys, TOP_K, THRESHOLD, normalized=True),
        (FAISS, 1): lambda: index.search(q1_np, TOP_K),
        (FAISS, BATCH): lambda: index.search(q8_np, TOP_K),
        (READ, 1): lambda: keys.sum(),
    }

    # Agreement: same top-k sets and similarities as faiss, over all B queries.
    sims, idx, _ = cosine_topk(q8, keys, TOP_K, THRESHOLD, normalized=True)
    f_sims, f_idx = index.search(q8_np, TOP_K)
    same = np.mean([set(a) == set(b) for a, b in zip(idx.tolist(), f_idx.tolist())])
    agree = [f"{n:,}", f"{same:.2f}", f"{np.abs(sims.numpy() - f_sims).max():.1e}"]

    times = timeit_interleaved(
        cases,
        repeats=args.repeats,
        warmup=args.warmup,
        rounds=args.rounds,
        max_time_s=args.max_time,
    )
    return times, agree


def main() -> int:
    args = parse_args()
    sizes = sorted(set(args.sizes))
    dim = args.dim
    info = machine_info()
    print(info)
    print(f"faiss {faiss.__version__} ({faiss.omp_get_max_threads()} OpenMP threads)")

    generator = torch.Generator().manual_seed(args.seed)
    print(f"allocating {sizes[-1]:,} x {dim} float32 keys ({sizes[-1] * dim * 4 / 1e9:.2f} GB)")
    table = normalized_randn(sizes[-1], dim, generator)
    queries = normalized_randn(BATCH, dim, generator)

    summary, detail, agreement = [], [], []
    for n in sizes:
        times, agree = measure(table[:n], queries, args)  # a row slice: a view, no copy
        agreement.append(agree)
        for (name, batch), t in times.items():
            detail.append(
                [
                    name,
                    f"{n:,}",
                    batch,
                    t.repeats,
                    f"{t.median:.3f}",
                    f"{t.iqr:.3f}",
                    f"{t.median / batch:.3f}",
                    f"{gbps(n, dim, t.median):.1f}",
                ]
            )
        ours1, ours8 = times[OURS, 1].median, times[OURS, BATCH].median
        faiss1, faiss8 = times[FAISS, 1].median, times[FAISS, BATCH].median
        read = times[READ, 1].median
        summary.append(
            [
                f"{n:,}",
                f"{n * dim * 4 / 1e6:.0f}",
                f"{ours1:.3f}",
                f"{gbps(n, dim, ours1):.1f}",
                f"{ours8 / BATCH:.3f}",
                f"{gbps(n, dim, ours8):.1f}",
                f"{faiss1:.3f}",
                f"{faiss8 / BATCH:.3f}",
                f"{gbps(n, dim, read):.1f}",
            ]
        )

    summary_headers = [
        "N",
        "table MB",
        "ours B=1 ms/query",
        "ours B=1 GB/s",
        f"ours B={BATCH} ms/query",
        f"ours B={BATCH} GB/s",
        "faiss B=1 ms/query",
        f"faiss B={BATCH} ms/query",
        "keys.sum() GB/s",
    ]
    detail_headers = ["method", "N", "B", "calls", "median ms", "IQR ms", "ms/query", "GB/s"]
    agree_headers = ["N", f"same top-{TOP_K} set as faiss", "max abs sim diff"]
    print()
    print_table(summary_headers, summary)
    print()
    print_table(detail_headers, detail)
    print()
    print_table(agree_headers, agreement)

    section = f"""\
Command: `{command_line()}`

Machine: {info}; faiss {faiss.__version__} with {faiss.omp_get_max_threads()} OpenMP threads.

Top-{TOP_K} exact cosine retrieval, `cosine_topk(query, keys, k={TOP_K},
threshold={THRESHOLD}, normalized=True)`, over `N` pre-normalised float32 keys of
dimension `D = {dim}` (random normal rows, seed {args.seed}; one `[{sizes[-1]:,}, {dim}]`
table sliced for the smaller `N`). `B = 1` is one query per call (the per-step case);
`B = {BATCH}` is one call with {BATCH} queries, reported per query. GB/s is the effective
bandwidth of reading the table once per call, `N * D * 4 B / median call time`.
faiss `IndexFlatIP.search` (exact, default settings) runs on the same keys and
queries, same run; below `faiss.cvar.distance_compute_blas_threshold`
({faiss.cvar.distance_compute_blas_threshold} queries here) it uses its own scan, which
splits work over queries, so its `B = 1` search runs on one thread. `keys.sum()` is one plain torch read pass over the same table: our
own measure of the bandwidth available here. The project brief states this machine's
memory bandwidth as ~{STATED_GBPS:g} GB/s; that figure is not measured by us. Tables that
fit in the cache are read from it on repeated calls, so their GB/s can exceed memory
bandwidth. Medians over up to {args.repeats} calls per case after {args.warmup} warm-up calls,
fewer for slow cases (about {args.max_time:g} s of timed calls per `N`, at least 5 per
case); the cases of one `N` are interleaved in {args.rounds} blocks, each after one
untimed call.

{format_table(summary_headers, summary, markdown=True)}

Per case:

{format_table(detail_headers, detail, markdown=True)}

Agreement with faiss over the {BATCH} queries:

{format_table(agree_headers, agreement, markdown=True)}
"""
    if not args.no_write:
        path = write_section("Retrieval", section)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
