"""One worker thread per process for work that runs beside the frozen policy's evaluation."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import torch

_WORKER: tuple[int, ThreadPoolExecutor] | None = None


def background_worker() -> ThreadPoolExecutor:
    """The process's single background thread (a new one after a fork: a forked child has
    the parent's executor object but not its thread)."""
    global _WORKER
    if _WORKER is None or _WORKER[0] != os.getpid():
        _WORKER = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="rts-search"))
    return _WORKER[1]


def spare_core() -> bool:
    """Whether torch's intra-op threads leave a core of this process's CPU set free (a
    background scan then runs beside them instead of taking their core)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return torch.get_num_threads() < cores
