"""Which codes the approximate index stores: float32 keys (faiss IVF-Flat, what
:class:`~rts_torchrl.memory.ApproximateKeyIndex` holds) vs float16 keys (faiss IVF-SQfp16, half
the bytes) vs 8-bit scalar-quantised keys (faiss IVF-SQ8, a quarter of the bytes), on the same
cells and the same scan cap.

Issue 12 asks for int8 keys "if it pays". An 8-bit code reads a quarter of the bytes of a
cell, but a query's neighbourhood in a deployment memory is made of near-copies of one key
(the same situation decided again), whose similarities differ by less than the code's
rounding. Measured here on ``--n`` keys of ``d = 256`` (the compact key of the 1M-entry
memory) in three structures:

* *all near*: every key a noisy copy of the query's source key (relative noise uniform in
  [0, 0.6], as ``bench_decision.py``'s synthetic memory): the cells split one neighbourhood;
* *5,000 near*: 5,000 such copies among keys around ``--situations`` random directions (as
  ``bench_decision.py --near-entries 5000``): a fleet memory where most entries come from
  elsewhere;
* *random*: unit Gaussian keys (no structure).

Queries are the source key with 5 % relative noise (random unit queries for *random*). The
scalar-quantised rows (float16, 8-bit) also ask the index for ``4 k`` candidates and rerank
them by their exact float32 similarity (the memory holds the float32 keys, and the
retriever's similarities must be exact); recall@10 is the share of the exact top-10 (faiss ``IndexFlatIP``) found. One query
per call, one faiss thread; the cells (``sqrt(n)``, k-means on 64 points per cell) and the
scan cap (twice what ``nprobe`` balanced cells hold) are the index's.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_key_codes.py`` (writes its section of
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

DIM, K = 256, 10


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def copies(source: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` noisy copies of ``source`` (relative noise uniform in [0, 0.6])."""
    scale = rng.random((n, 1), dtype=np.float32) * 0.6 * np.abs(source).mean()
    return source + scale * rng.standard_normal((n, source.shape[0]), dtype=np.float32)


def key_sets(n: int, queries: int, situations: int, seed: int):
    """``{name: (keys [n, d], queries [q, d])}``, unit float32."""
    rng = np.random.default_rng(seed)
    source = rng.standard_normal(DIM, dtype=np.float32)
    near_q = unit(source + 0.05 * np.abs(source).mean()
                  * rng.standard_normal((queries, DIM), dtype=np.float32))
    out = {"all near": (unit(copies(source, n, rng)), near_q)}
    near = min(5000, n)
    per = -(-(n - near) // situations)
    parts = [copies(source, near, rng)]
    for _ in range(situations):
        parts.append(copies(rng.standard_normal(DIM, dtype=np.float32), per, rng))
    out[f"{near:,} near"] = (unit(np.concatenate(parts)[:n]), near_q)
    out["random"] = (unit(rng.standard_normal((n, DIM), dtype=np.float32)),
                     unit(rng.standard_normal((queries, DIM), dtype=np.float32)))
    return out


def build(faiss, keys: np.ndarray, codes: str, nlist: int, seed: int):
    quantizer = faiss.IndexFlatIP(DIM)
    if codes == "float32":
        index = faiss.IndexIVFFlat(quantizer, DIM, nlist, faiss.METRIC_INNER_PRODUCT)
    else:
        qtype = {"float16": faiss.ScalarQuantizer.QT_fp16,
                 "8-bit": faiss.ScalarQuantizer.QT_8bit}[codes]
        index = faiss.IndexIVFScalarQuantizer(quantizer, DIM, nlist, qtype,
                                              faiss.METRIC_INNER_PRODUCT)
    index.own_fields = True
    quantizer.this.disown()
    index.cp.min_points_per_centroid = 1
    rng = np.random.default_rng(seed)
    sample = min(keys.shape[0], 64 * nlist)
    index.train(keys[np.sort(rng.choice(keys.shape[0], size=sample, replace=False))])
    index.add(keys)
    return index


def measure(faiss, index, keys, queries, truth, nprobe: int, rerank: bool, repeats: int):
    """(median ms per query, recall@10)."""
    cap = max(4 * K, 2 * nprobe * -(-index.ntotal // index.nlist))
    params = faiss.SearchParametersIVF(nprobe=nprobe, max_codes=cap)
    fetch = 4 * K if rerank else K

    def one(q):
        _, rows = index.search(q, fetch, params=params)
        rows = rows[0][rows[0] >= 0]
        if rerank:  # exact float32 similarities of the candidates, best K kept
            rows = rows[np.argsort(-(keys[rows] @ q[0]), kind="stable")[:K]]
        return rows

    found = [one(queries[i:i + 1]) for i in range(queries.shape[0])]
    recall = float(np.mean([len(set(f.tolist()) & set(t.tolist())) / K
                            for f, t in zip(found, truth)]))
    times = []
    for r in range(repeats):
        q = queries[r % queries.shape[0]][None]
        t = time.perf_counter()
        one(q)
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times)), recall


def main() -> int:
    import faiss

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--situations", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=200, help="timed queries per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    info = machine_info()
    nlist = max(1, round(math.sqrt(args.n)))
    rows = []
    for name, (keys, queries) in key_sets(args.n, args.queries, args.situations,
                                          args.seed).items():
        faiss.omp_set_num_threads(2)
        exact = faiss.IndexFlatIP(DIM)
        exact.add(keys)
        truth = exact.search(queries, K)[1]
        del exact
        for codes in ("float32", "float16", "8-bit"):
            faiss.omp_set_num_threads(2)
            t = time.perf_counter()
            index = build(faiss, keys, codes, nlist, args.seed)
            build_s = time.perf_counter() - t
            faiss.omp_set_num_threads(1)
            bytes_per = DIM * {"float32": 4, "float16": 2, "8-bit": 1}[codes]
            for nprobe in (8, 32):
                for rerank in ((False,) if codes == "float32" else (False, True)):
                    ms, recall = measure(faiss, index, keys, queries, truth, nprobe, rerank,
                                         args.repeats)
                    label = codes + (", 4k reranked in float32" if rerank else "")
                    rows.append([name, label, bytes_per, nprobe, f"{ms:.2f}", f"{recall:.3f}",
                                 f"{build_s:.0f}"])
                    print(" | ".join(str(c) for c in rows[-1]), flush=True)
            del index
    headers = ["keys", "codes in the cells", "code bytes / entry", "nprobe", "ms / query",
               "recall@10", "build s"]
    print(format_table(headers, rows))
    # per key set at nprobe 32: the SQ rows (reranked) against float32
    verdicts = []
    for codes in ("float16", "8-bit"):
        summary = []
        for name in dict.fromkeys(r[0] for r in rows):
            flat = next(r for r in rows if r[0] == name and r[1] == "float32" and r[3] == 32)
            sq = next(r for r in rows
                      if r[0] == name and r[1].startswith(f"{codes},") and r[3] == 32)
            summary.append(f"{name}: recall@10 {flat[5]} -> {sq[5]} at "
                           f"{float(sq[4]) / float(flat[4]):.2f}x the time")
        verdicts.append(f"{codes} codes reranked in float32, against float32 codes "
                        "(nprobe 32): " + "; ".join(summary) + ".")
    verdict = "\n\n".join(verdicts)
    print(verdict)
    if not args.no_write:
        md = (f"Command: `{command_line()}` (seed {args.seed}, {args.n:,} keys of d = {DIM}, "
              f"{nlist} cells, {args.queries} queries, {args.repeats} timed calls per row, one "
              f"faiss thread).\n\nMachine: {info}\n\n"
              f"{format_table(headers, rows, markdown=True)}\n\n{verdict}\n")
        write_section("Index codes: float32 vs float16 vs 8-bit", md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
