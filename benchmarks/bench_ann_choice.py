"""Which approximate index: faiss IVF-Flat vs faiss HNSW on the same keys (the choice behind
:class:`~rts_torchrl.memory.ApproximateKeyIndex`).

``--n`` unit Gaussian keys of ``d = 256`` (the structure-free worst case; deployment keys are
far easier, see bench_ann.py) and 200 queries; one query per call, recall@10 against the
exact inner-product search, build time (train + add for IVF, add for HNSW, 2 faiss threads).
What else decides: the memory's FIFO eviction needs removal by id, which faiss IVF supports
(``remove_ids`` with a hashed direct map) and faiss HNSW does not.

Run: ``python benchmarks/bench_ann_choice.py [--n 200000]`` (writes its section of
docs/benchmarks.md; ``--no-write`` prints only).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, write_section  # noqa: E402


def main() -> int:
    import faiss

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=200_000)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    faiss.omp_set_num_threads(2)
    info = machine_info()
    d, k, n = 256, 10, args.n
    rng = np.random.default_rng(0)
    x = rng.standard_normal((n, d), dtype=np.float32)
    faiss.normalize_L2(x)
    q = rng.standard_normal((200, d), dtype=np.float32)
    faiss.normalize_L2(q)
    exact = faiss.IndexFlatIP(d)
    exact.add(x)
    truth = exact.search(q, k)[1]

    def measure(index, label, setting, build_s):
        t = time.perf_counter()
        for i in range(q.shape[0]):
            index.search(q[i:i + 1], k)
        ms = 1e3 * (time.perf_counter() - t) / q.shape[0]
        found = index.search(q, k)[1]
        recall = float(np.mean([len(set(a) & set(b)) / k for a, b in zip(found, truth)]))
        return [label, setting, f"{ms:.2f}", f"{recall:.3f}", f"{build_s:.1f}"]

    rows = []
    nlist = round(math.sqrt(n))
    ivf = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, nlist, faiss.METRIC_INNER_PRODUCT)
    t = time.perf_counter()
    ivf.train(x[rng.choice(n, min(n, 64 * nlist), replace=False)])
    ivf.add(x)
    build = time.perf_counter() - t
    for nprobe in (16, 32, 64, 128):
        ivf.nprobe = nprobe
        rows.append(measure(ivf, f"faiss IVF{nlist},Flat", f"nprobe={nprobe}", build))
    hnsw = faiss.IndexHNSWFlat(d, 32, faiss.METRIC_INNER_PRODUCT)
    t = time.perf_counter()
    hnsw.add(x)
    build = time.perf_counter() - t
    for ef in (64, 128, 256, 512):
        hnsw.hnsw.efSearch = ef
        rows.append(measure(hnsw, "faiss HNSW32,Flat", f"efSearch={ef}", build))
    headers = ["index", "setting", "ms/query", "recall@10", "build s"]
    print(info)
    print(format_table(headers, rows))
    section = f"""\
Command: `{command_line()}`

Machine: {info}

{n:,} unit Gaussian keys of `d = 256`, 200 queries, one per call; recall@10 against the exact
search; build = train + add (IVF) or add (HNSW) on 2 faiss threads.

{format_table(headers, rows, markdown=True)}

Neither reaches recall@10 0.95 on structure-free keys within a few ms (their top-10 are barely
closer than the rest); at equal time they find about as much. IVF builds an order of
magnitude faster (a memory is retrained as it grows) and supports removal by id, which the
memory's FIFO eviction needs and faiss HNSW lacks: `ApproximateKeyIndex` is IVF-Flat.
"""
    if not args.no_write:
        print(f"wrote {write_section('Approximate index choice', section)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
