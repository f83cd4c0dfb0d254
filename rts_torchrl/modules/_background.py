"""One worker thread per process for work that runs beside the frozen policy's evaluation."""

from __future__ import annotations

import os
import sys
from concurrent.futures import Future, ThreadPoolExecutor

import torch

_WORKER: tuple[int, ThreadPoolExecutor] | None = None


def background_worker() -> ThreadPoolExecutor:
    """The process's single background thread (a new one after a fork: a forked child has
    the parent's executor object but not its thread)."""
    global _WORKER
    if _WORKER is None or _WORKER[0] != os.getpid():
        _WORKER = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="rts-search"))
    return _WORKER[1]


def submit(fn, *args) -> Future:
    """``fn(*args)`` on the background thread, with the caller's torch thread count (a
    thread keeps the count it had at its first parallel op, so a later
    ``torch.set_num_threads`` would not reach it) and, where faiss is loaded, as many faiss
    OpenMP threads (its setting is per thread)."""
    return background_worker().submit(_with_threads, torch.get_num_threads(), fn, *args)


def _with_threads(threads: int, fn, *args):
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    faiss = sys.modules.get("faiss")
    if faiss is not None:
        faiss.omp_set_num_threads(threads)
    return fn(*args)


def spare_core() -> bool:
    """Whether this process's CPU set holds a second set of torch's intra-op threads: the
    background thread runs its work on that many threads beside the caller's instead of
    taking their cores (one torch thread on two cores: yes; torch's default on two: no)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return 2 * torch.get_num_threads() <= cores
