"""Loader for the compiled kernels, with their pure-torch fallbacks.

One library holds the DTW recursion and the DTW consistency filter (``csrc/dtw.cpp``), the
weighted SO(3) Karcher mean (``csrc/so3.cpp``) and the whole elite aggregation around it
(``csrc/aggregate.cpp``), and the float16 pre-scan of the memory's exact search
(``csrc/scan.cpp``). It is a plain C ABI, without torch or Python headers: the system
C++ compiler builds it in about a second on first use and it is loaded with :mod:`ctypes`. The build can never leave a stale
lock or a half-written library behind, and never waits on another process:

- the compiler writes into a private temporary directory inside the cache directory,
  under a time limit; the finished library is fsynced and moved into place with one
  atomic :func:`os.replace`. A kill at any instant leaves either no library (the next
  process builds it) or a complete one; no lock file is taken, so none can go stale.
  Two processes building at once both finish and the second rename wins (same bytes).
- the file name is a hash of everything the library depends on or was made for: the
  source, the compiler and its flags, this CPU's features (``-march=native``), the
  platform, the Python version/ABI and the torch version/build. Two checkouts or
  virtual environments sharing the cache therefore never overwrite each other's kernel.
- a loaded library must report the expected ABI version and reproduce the pure-torch
  recursion, filter, Karcher mean and aggregation on small self-tests; otherwise it is
  rebuilt once, and if that fails too, everything runs on the pure-torch paths with a
  :class:`RuntimeWarning`.

Environment variables:

- ``RTS_DTW_CACHE_DIR``: where built kernels are kept. Defaults to
  ``$XDG_CACHE_HOME/rts_torchrl/dtw`` (``~/.cache/rts_torchrl/dtw``).
- ``RTS_DTW_BUILD_TIMEOUT``: seconds the compiler may run before it is killed and the
  pure-torch recursion is used. Defaults to ``120``.
- ``CXX``: the C++ compiler. Defaults to ``c++``.
- ``RTS_TORCHRL_PURE_TORCH_DTW=1``: never build or load the library (DTW, the Karcher
  mean and the aggregation all run on their torch paths).

Build ahead of time (an image, an install step) with
``python -c "from rts_torchrl.functional._dtw_kernel import kernel_info; print(kernel_info())"``.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
import warnings
from pathlib import Path

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite
from rts_torchrl.functional._modes import kept_state

__all__ = ["kernel_available", "kernel_info", "kernel_threads", "small_problem_threads",
           "cache_key", "dtw_pairs", "dtw_pairs_torch", "fused_consistency_filter",
           "fused_karcher_mean", "fused_elite_aggregate", "fused_steer_one", "steer_one_call",
           "SteerCall", "float16_scores",
           "float16_topk"]

SOURCES = tuple(Path(__file__).with_name("csrc") / name for name in ("dtw.cpp", "so3.cpp",
                                                                       "aggregate.cpp",
                                                                       "scan.cpp",
                                                                       "steer.cpp"))
ABI_VERSION = 7
FLAGS = ("-O3", "-march=native", "-pthread", "-shared", "-fPIC", "-std=c++17")
DEFAULT_BUILD_TIMEOUT = 120.0
# A private build directory older than this belongs to a killed build (a live one is
# bounded by the build timeout) and is removed by the next build.
_STALE_BUILD_S = 3600.0

_LOCK = threading.Lock()
_STATE: dict = {"loaded": False, "lib": None, "info": None}


# ---------------------------------------------------------------------- key and paths
def _cpu_features() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.strip()
    except OSError:
        pass
    return platform.processor()


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "c++"))


def _key_material() -> dict[str, str]:
    return {
        "source_sha256": hashlib.sha256(b"".join(
            source.name.encode() + b"\0" + source.read_bytes() for source in SOURCES)).hexdigest(),
        "abi": str(ABI_VERSION),
        "compiler": str(_compiler()),
        "flags": " ".join(FLAGS),
        "cpu": _cpu_features(),
        "platform": f"{sys.platform} {platform.machine()}",
        "python": f"{sys.implementation.cache_tag} {sysconfig.get_config_var('SOABI')}",
        "torch": f"{torch.__version__} {torch.version.git_version}",
    }


def cache_key() -> str:
    """The kernel's cache key: a hash of the sources, compiler and flags, CPU features,
    platform, Python version/ABI and torch version/build (see the module docstring).

    Examples:
        >>> len(cache_key())
        24
    """
    blob = json.dumps(_key_material(), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


def _cache_dir() -> Path:
    env = os.environ.get("RTS_DTW_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "rts_torchrl" / "dtw"


def _build_timeout() -> float:
    raw = os.environ.get("RTS_DTW_BUILD_TIMEOUT", str(DEFAULT_BUILD_TIMEOUT))
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ValueError(
            f"rts_torchrl DTW kernel: RTS_DTW_BUILD_TIMEOUT must be a positive number of "
            f"seconds, got {raw!r}."
        )
    return value


# ---------------------------------------------------------------------- build and load
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_stale_builds(cache_dir: Path) -> None:
    now = time.time()
    for entry in cache_dir.glob(".build-*"):
        try:
            if now - entry.stat().st_mtime > _STALE_BUILD_S:
                shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            pass


def _compile(out: Path, timeout: float) -> None:
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError(
            f"no C++ compiler found ({os.environ.get('CXX', 'c++')!r} is not on PATH; install "
            "g++ or set CXX)"
        )
    cmd = [compiler, *FLAGS, *map(str, SOURCES), "-o", str(out)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(
            f"the compiler ran past RTS_DTW_BUILD_TIMEOUT={timeout:g} s and was killed"
        ) from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"`{' '.join(cmd)}` failed: {' | '.join(tail)}")


def _private_dir(cache_dir: Path, stem: str) -> Path | None:
    """A fresh private build directory inside ``cache_dir``; ``None`` if it is not writable."""
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        _remove_stale_builds(cache_dir)
        return Path(tempfile.mkdtemp(prefix=f".build-{stem}-", dir=cache_dir))
    except OSError:
        return None


def _build_into(build: Path, target: Path, timeout: float) -> ctypes.CDLL:
    """Compiles in the private directory ``build``, loads and checks the result there (a
    library that fails its self-test is never published), then renames it to ``target``."""
    try:
        out = build / target.name
        _compile(out, timeout)
        with open(out, "rb") as f:
            os.fsync(f.fileno())
        lib = _open(out)
        os.replace(out, target)  # the loaded mapping follows the renamed file
        _fsync_dir(target.parent)
        return lib
    finally:
        shutil.rmtree(build, ignore_errors=True)


def _self_test(lib: ctypes.CDLL) -> None:
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(9, 5, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(9, 7, 3, generator=gen, dtype=torch.float64)
    ref = dtw_pairs_torch(a, b)
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        got = _call(lib, a.to(dtype), b.to(dtype))
        if not torch.allclose(got.double(), ref, rtol=tol, atol=tol):
            raise RuntimeError(f"its self-test disagrees with the pure-torch recursion ({dtype})")
    # the fused filter against its definition on the kernel's own distances: five chunks,
    # one far away (dropped), one invalid
    chunks = torch.randn(1, 6, 4, 2, generator=gen, dtype=torch.float32)
    chunks[0, 4] += 5.0
    mask = torch.tensor([[True, True, True, True, True, False]])
    valid = [0, 1, 2, 3, 4]
    dist = {(i, j): float(_call(lib, chunks[0, i:i + 1], chunks[0, j:j + 1])[0])
            for i in valid for j in valid if i < j}

    def median(values):
        values = sorted(values)
        return 0.5 * (values[(len(values) - 1) // 2] + values[len(values) // 2])

    r = [median([dist[min(i, j), max(i, j)] for j in valid if j != i]) for i in valid]
    med = median(r)
    mad = median([abs(x - med) for x in r])
    keep = [x <= med + 2.0 * mad for x in r] + [False]
    got_r = torch.empty(1, 6, dtype=torch.float32)
    got_keep = torch.empty(1, 6, dtype=torch.uint8)
    mask = mask.to(torch.uint8)  # held: the kernel reads it through a raw pointer
    lib.rts_dtw_consistency_filter_f32(chunks.data_ptr(), mask.data_ptr(), 1, 6, 4, 2, 2.0,
                                       got_r.data_ptr(), got_keep.data_ptr())
    if (not torch.allclose(got_r[0, :5], torch.tensor(r, dtype=torch.float32), rtol=1e-5, atol=1e-6)
            or float(got_r[0, 5]) != 0.0 or got_keep[0].tolist() != keep or keep[4]):
        raise RuntimeError("its consistency filter's self-test disagrees with its definition")
    # the Karcher mean against the torch iteration: spread rotations, a zero-weight row
    from rts_torchrl.functional.so3 import _karcher_mean_torch

    rotvecs = torch.randn(6, 5, 3, generator=gen, dtype=torch.float32)
    weights = torch.rand(6, 5, generator=gen, dtype=torch.float32)
    weights[2] = 0.0
    got, _ = _karcher_call(lib, rotvecs, weights, 1e-6, 100)
    if not torch.allclose(got, _karcher_mean_torch(rotvecs, weights, 1e-6, 100), atol=1e-5):
        raise RuntimeError("its Karcher mean's self-test disagrees with the torch iteration")
    # the aggregation against its definition: two euclidean columns, a rotation block and a
    # clipped continuous gripper; one row with no kept candidate
    from rts_torchrl.functional.aggregation import softmax_weights

    actions = torch.randn(2, 4, 3, 6, generator=gen, dtype=torch.float32)
    sims = torch.rand(2, 4, generator=gen, dtype=torch.float32)
    mask = torch.tensor([[True, True, False, True], [False] * 4])
    got = _aggregate_call(lib, actions, sims, mask, 0.1, [0, 4], [1], [5], "continuous", 0.7,
                          -0.5, 0.5, 1e-6, 100)
    w = softmax_weights(sims, mask, 0.1)
    want = torch.zeros(2, 3, 6)
    want[..., [0, 4]] = torch.einsum("bk,bkhd->bhd", w, actions[..., [0, 4]])
    rot = actions[..., 1:4].transpose(1, 2)  # [b, h, k, 3]
    want[..., 1:4] = _karcher_mean_torch(rot, w.unsqueeze(1).expand(rot.shape[:-1]), 1e-6, 100)
    want[..., 5] = (torch.einsum("bk,bkh->bh", w, actions[..., 5]) / w.sum(-1, keepdim=True)
                    .clamp_min(1e-30)).clamp(-0.5, 0.5)
    want[1] = 0.0
    if (got is None or not torch.allclose(got[1], w, atol=1e-6)
            or not torch.allclose(got[0], want, atol=1e-5)):
        raise RuntimeError("its elite aggregation's self-test disagrees with its definition")


    # the float16 scores against their definition (a tail past the 16 lanes, a subnormal)
    codes = torch.randn(5, 37, generator=gen).half()
    codes[0, 3] = 1e-6
    query = torch.randn(37, generator=gen)
    want = codes.float() @ query
    got = torch.empty(5)
    lib.rts_f16_scores(codes.data_ptr(), query.data_ptr(), 5, 37, got.data_ptr())
    if not torch.allclose(got, want, rtol=1e-5, atol=1e-5):
        raise RuntimeError("its float16 scores' self-test disagrees with their definition")
    # and its top-k search against the float32 ranking (row 2 copied to row 4: a tie)
    keys = torch.nn.functional.normalize(torch.randn(6, 37, generator=gen), dim=-1)
    keys[4] = keys[2]
    codes = keys.half()
    errors = (keys - codes.float()).norm(dim=-1) * 1.001
    norms, query = keys.norm(dim=-1) * 1.001, keys[2].clone()  # held across the call
    sims, rows = torch.empty(2), torch.empty(2, dtype=torch.long)
    lib.rts_f16_topk(codes.data_ptr(), errors.data_ptr(), norms.data_ptr(), keys.data_ptr(), None,
                     query.data_ptr(), 6, 37, 1.001, 2, 6, sims.data_ptr(), rows.data_ptr())
    if rows.tolist() != [2, 4] or not torch.allclose(sims, torch.ones(2), atol=1e-5):
        raise RuntimeError("its float16 search's self-test disagrees with the float32 ranking")


def _open(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.rts_dtw_abi_version.restype = ctypes.c_int
    version = lib.rts_dtw_abi_version()
    if version != ABI_VERSION:
        raise RuntimeError(f"{path} has ABI version {version}, expected {ABI_VERSION}")
    args = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 4 + [ctypes.c_int]
    for name in ("rts_dtw_pairs_f32", "rts_dtw_pairs_f64"):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None
    lib.rts_dtw_workers.argtypes = [ctypes.c_int64] * 4
    lib.rts_dtw_workers.restype = ctypes.c_int64
    fn = lib.rts_dtw_consistency_filter_f32
    fn.argtypes = ([ctypes.c_void_p] * 2 + [ctypes.c_int64] * 4 + [ctypes.c_float]
                   + [ctypes.c_void_p] * 2)
    fn.restype = None
    fn = lib.rts_so3_karcher_mean_f32
    fn.argtypes = ([ctypes.c_void_p] * 2 + [ctypes.c_int64] * 2 + [ctypes.c_float, ctypes.c_int64]
                   + [ctypes.c_void_p])
    fn.restype = ctypes.c_int64
    fn = lib.rts_elite_aggregate_f32
    fn.argtypes = ([ctypes.c_void_p] * 3 + [ctypes.c_int64] * 4 + [ctypes.c_float]
                   + [ctypes.c_void_p, ctypes.c_int64] * 3
                   + [ctypes.c_int64, ctypes.c_float, ctypes.c_int64, ctypes.c_float,
                      ctypes.c_int64, ctypes.c_float, ctypes.c_float, ctypes.c_int64]
                   + [ctypes.c_void_p] * 2)
    fn.restype = ctypes.c_int64
    steer_args = ([ctypes.c_void_p] * 7 + [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 2
                  + [ctypes.c_void_p, ctypes.c_int64] * 3 + [ctypes.c_void_p] * 6)
    fn = lib.rts_steer_one_f32
    fn.argtypes, fn.restype = steer_args, ctypes.c_int64
    fn = lib.rts_f16_scores
    fn.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_int64] * 2 + [ctypes.c_void_p]
    fn.restype = None
    fn = lib.rts_f16_topk
    fn.argtypes = ([ctypes.c_void_p] * 6 + [ctypes.c_int64] * 2 + [ctypes.c_float]
                   + [ctypes.c_int64] * 2 + [ctypes.c_void_p] * 2)
    fn.restype = ctypes.c_int64
    # the first use may come inside an RtS decision (inference mode): the self-test's torch
    # references run as they would anywhere else, and leave nothing behind under that mode
    with kept_state():
        _self_test(lib)
    return lib


def _load(info: dict) -> ctypes.CDLL:
    cache_dir = _cache_dir()
    target = cache_dir / f"rts_dtw_{info['key']}.so"
    info["path"] = str(target)
    timeout = _build_timeout()
    if target.exists():
        try:
            return _open(target)
        except (OSError, RuntimeError, AttributeError) as err:
            # damaged or foreign file under our name: rebuild it once
            info["rebuilt_because"] = f"{type(err).__name__}: {err}"
    start = time.perf_counter()
    build = _private_dir(cache_dir, target.stem)
    if build is None:
        # the cache directory is not writable: build for this process only
        info["not_cached_because"] = f"{cache_dir} is not writable"
        with tempfile.TemporaryDirectory(prefix="rts_dtw_") as private:
            path = Path(private) / target.name
            _compile(path, timeout)
            lib = _open(path)  # the mapping outlives the deleted file
        info["path"] = None
        info["build_seconds"] = time.perf_counter() - start
        return lib
    lib = _build_into(build, target, timeout)
    info["build_seconds"] = time.perf_counter() - start
    return lib


def _load_kernel() -> ctypes.CDLL | None:
    if _STATE["loaded"]:
        return _STATE["lib"]
    with _LOCK:
        if _STATE["loaded"]:
            return _STATE["lib"]
        info = {"available": False, "path": None, "cache_dir": str(_cache_dir()),
                "key": None, "build_seconds": None, "reason": None}
        lib = None
        if os.environ.get("RTS_TORCHRL_PURE_TORCH_DTW", "0") == "1":
            info["reason"] = "RTS_TORCHRL_PURE_TORCH_DTW=1"
        else:
            try:
                info["key"] = cache_key()
                lib = _load(info)
            except ValueError:
                raise
            except Exception as err:  # no compiler, a build error or timeout: keep working
                lib = None
                info["reason"] = f"{type(err).__name__}: {err}"
                warnings.warn(
                    "rts_torchrl: the compiled DTW / Karcher-mean / aggregation kernels are "
                    f"unavailable ({info['reason']}); DTW runs on the pure-torch recursion "
                    "(same values, slower), the Karcher mean and the aggregation on their torch "
                    "paths (slower). Install a C++ compiler (g++) or set CXX; see "
                    "rts_torchrl.functional._dtw_kernel for RTS_DTW_CACHE_DIR and "
                    "RTS_DTW_BUILD_TIMEOUT.",
                    RuntimeWarning,
                    stacklevel=4,
                )
        info["available"] = lib is not None
        _STATE.update(loaded=True, lib=lib, info=info)
        return lib


def kernel_available() -> bool:
    """Whether the compiled library (DTW recursion, DTW filter, Karcher mean) is in use
    (builds or loads it on first call)."""
    return _load_kernel() is not None


#: DTW cells (pairs x rows x cols) per thread, as in csrc/dtw.cpp (CELLS_PER_THREAD)
CELLS_PER_THREAD = 1 << 21


@contextlib.contextmanager
def small_problem_threads(pairs: int, rows: int, cols: int):
    """Runs the block with one torch intra-op thread when the DTW problem is small.

    One decision's DTW (``K <= 20`` chunks of ``H = 50`` steps) is a few hundred thousand
    cells: the compiled kernel runs it on the calling thread, but the torch ops around it
    (gathering the pairs, the finiteness check) would still split their ~10^5 elements over
    torch's threads, and with another process on the other core such a split waits for a
    descheduled thread: ~20 ms instead of ~0.3 ms (bench_dtw's "other core busy" rows).
    Above :data:`CELLS_PER_THREAD` cells per thread nothing changes.

    Examples:
        >>> with small_problem_threads(45, 50, 50):
        ...     torch.get_num_threads()
        1
    """
    threads = torch.get_num_threads()
    if threads == 1 or pairs * rows * cols >= CELLS_PER_THREAD:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def kernel_threads(pairs: int, rows: int, cols: int, threads: int | None = None) -> int:
    """Threads the compiled kernel uses for ``pairs`` pairs of ``rows x cols`` steps.

    The kernel splits work over threads only above about two million DTW cells
    (``pairs * rows * cols``) per thread, so one decision's candidates (``K <= 20``,
    ``H = 50``: 475,000 cells) run on the calling thread whatever the thread setting: a
    second process busy on the other cores cannot stall them.

    Args:
        pairs (int): number of sequence pairs.
        rows (int): steps of the first sequences.
        cols (int): steps of the second sequences.
        threads (int, optional): the cap (what :func:`dtw_pairs` passes:
            ``torch.get_num_threads()``). Defaults to ``torch.get_num_threads()``.

    Returns:
        the number of threads, ``>= 1``; ``1`` when the compiled kernel is unavailable (the
        pure-torch fallback then follows torch's own intra-op threading).

    Examples:
        >>> kernel_threads(190, 50, 50, threads=2)
        1
    """
    lib = _load_kernel()
    if threads is None:
        threads = torch.get_num_threads()
    if lib is None:
        return 1
    return int(lib.rts_dtw_workers(int(pairs), int(rows), int(cols), int(threads)))


def kernel_info() -> dict:
    """What the loader did in this process (builds or loads the kernel on first call).

    Returns:
        a dict with ``available`` (bool), ``path`` (the cached library, or ``None``),
        ``cache_dir``, ``key`` (:func:`cache_key`), ``build_seconds`` (``None`` when an
        existing library was loaded) and ``reason`` (why the pure-torch recursion is used,
        or ``None``); ``rebuilt_because`` / ``not_cached_because`` when those happened.

    Examples:
        >>> sorted(kernel_info())[:4]
        ['available', 'build_seconds', 'cache_dir', 'key']
    """
    _load_kernel()
    return dict(_STATE["info"])


# ---------------------------------------------------------------------- the recursion
def _squared_distances(a: Tensor, b: Tensor) -> Tensor:
    """``||a_i - b_j||^2`` for ``a [..., H, D]`` and ``b [..., W, D]`` -> ``[..., H, W]``.

    Computed from the differences (not ``|a|^2 + |b|^2 - 2ab``), which would lose the
    precision of near-identical chunks, the DTW filter's normal input.
    """
    diff = a.unsqueeze(-2) - b.unsqueeze(-3)
    return (diff * diff).sum(-1)


def dtw_pairs_torch(a: Tensor, b: Tensor) -> Tensor:
    """Anti-diagonal wavefront DTW in plain torch: ``[P, H, D], [P, W, D] -> [P]``."""
    cost = _squared_distances(a, b)
    pairs, rows, cols = cost.shape
    acc = cost.new_full((pairs, rows + 1, cols + 1), float("inf"))
    acc[:, 0, 0] = 0.0
    for diag in range(2, rows + cols + 1):
        i = torch.arange(max(1, diag - cols), min(rows, diag - 1) + 1, device=cost.device)
        j = diag - i
        best = torch.minimum(torch.minimum(acc[:, i - 1, j], acc[:, i, j - 1]), acc[:, i - 1, j - 1])
        acc[:, i, j] = cost[:, i - 1, j - 1] + best
    return acc[:, rows, cols].sqrt()


def _call(lib: ctypes.CDLL, a: Tensor, b: Tensor) -> Tensor:
    a, b = a.contiguous(), b.contiguous()
    pairs, rows, dims = a.shape
    out = torch.empty(pairs, dtype=a.dtype)
    if pairs:
        fn = lib.rts_dtw_pairs_f32 if a.dtype == torch.float32 else lib.rts_dtw_pairs_f64
        fn(a.data_ptr(), b.data_ptr(), out.data_ptr(), pairs, rows, b.shape[1], dims,
           torch.get_num_threads())
    return out


def dtw_pairs(a: Tensor, b: Tensor) -> Tensor:
    """DTW distances of ``P`` pairs ``a [P, H, D]``, ``b [P, W, D]`` -> ``[P]``."""
    if a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0] or a.shape[2] != b.shape[2]:
        raise ValueError(
            "dtw_pairs: expected a [P, H, D] and b [P, W, D], got "
            f"{tuple(a.shape)} and {tuple(b.shape)}."
        )
    if a.shape[1] == 0 or b.shape[1] == 0:
        raise ValueError("dtw_pairs: sequences must hold at least one step.")
    if a.dtype != b.dtype:
        dtype = torch.promote_types(a.dtype, b.dtype)
        a, b = a.to(dtype), b.to(dtype)
    if (
        a.device.type == "cpu"
        and b.device.type == "cpu"
        and a.dtype in (torch.float32, torch.float64)
    ):
        lib = _load_kernel()
        if lib is not None:
            return _call(lib, a, b)
    return dtw_pairs_torch(a, b)


def fused_consistency_filter(chunks: Tensor, mask: Tensor,
                             kappa: float) -> tuple[Tensor, Tensor] | None:
    """``(r, keep)`` of :func:`rts_torchrl.functional.dtw.consistency_filter` in one kernel
    call (its pairs, medians and outlier rule, the same float arithmetic), or ``None`` where
    the kernel does not take the input (no compiled kernel, not float32 on the CPU): the
    torch path then runs, as it does for batches large enough that the pairwise kernel
    would use threads (this call runs on the caller's). ``chunks [..., K, H, D]``, ``mask
    [..., K]`` boolean; a NaN/Inf in a valid chunk raises ``ValueError`` (as the torch
    path's :func:`~rts_torchrl.functional.dtw.pairwise_dtw` does) before the kernel runs."""
    if (chunks.dtype != torch.float32 or chunks.device.type != "cpu" or chunks.shape[-2] == 0
            or chunks.numel() == 0):
        return None
    lib = _load_kernel()
    *batch, k, rows, dims = chunks.shape
    if lib is None or kernel_threads(math.prod(batch) * k * (k - 1) // 2, rows, rows) > 1:
        return None  # no kernel, or a batch large enough for the pairwise kernel's threads
    check_finite(chunks, "pairwise_dtw", "chunks", where=mask[..., None, None])
    flat = chunks.reshape(-1, k, rows, dims).contiguous()
    valid = mask.reshape(-1, k).to(torch.uint8).contiguous()
    r = torch.empty(valid.shape, dtype=torch.float32)
    keep = torch.empty(valid.shape, dtype=torch.uint8)
    lib.rts_dtw_consistency_filter_f32(flat.data_ptr(), valid.data_ptr(), flat.shape[0], k, rows,
                                       dims, kappa, r.data_ptr(), keep.data_ptr())
    return r.reshape(*batch, k), keep.view(torch.bool).reshape(*batch, k)  # 0/1 bytes


def _karcher_call(lib: ctypes.CDLL, rotvecs: Tensor, weights: Tensor, tol: float,
                  max_iter: int) -> tuple[Tensor, int]:
    """``(mean [n, 3], steps taken)`` of float32 ``rotvecs [n, K, 3]`` and ``weights [n, K]``."""
    flat = rotvecs.contiguous()
    w = weights.to(torch.float32).contiguous()
    out = torch.empty(flat.shape[0], 3, dtype=torch.float32)
    steps = lib.rts_so3_karcher_mean_f32(flat.data_ptr(), w.data_ptr(), flat.shape[0],
                                         flat.shape[1], tol, min(int(max_iter), 1 << 62),
                                         out.data_ptr())
    if steps < 0:
        raise MemoryError("rts_torchrl Karcher mean kernel: could not allocate its work buffers")
    return out, int(steps)


def fused_karcher_mean(rotvecs: Tensor, weights: Tensor, tol: float,
                       max_iter: int) -> Tensor | None:
    """:func:`rts_torchrl.functional.so3.so3_weighted_mean` of checked input in one kernel
    call (the torch iteration's start, steps and stopping rule, in float; the C library's
    transcendentals instead of torch's, so values agree with the torch path to float
    rounding, below 1e-6 rad, not bit for bit), or ``None`` where the kernel does not take
    the input: no compiled kernel, not float32 on the CPU, shapes other than ``rotvecs
    [..., K, 3]`` with ``weights [..., K]``, an empty batch or ``K = 0``, or autograd
    recording a graph through either input (the kernel has no backward). The torch path
    then runs. ``weights`` must be finite and ``>= 0`` (the caller checks)."""
    if (rotvecs.dtype != torch.float32 or rotvecs.device.type != "cpu"
            or weights.device.type != "cpu" or rotvecs.ndim < 2 or rotvecs.shape[-1] != 3
            or tuple(weights.shape) != tuple(rotvecs.shape[:-1]) or rotvecs.numel() == 0):
        return None
    if torch.is_grad_enabled() and (rotvecs.requires_grad or weights.requires_grad):
        return None
    lib = _load_kernel()
    if lib is None:
        return None
    *batch, k, _ = rotvecs.shape
    out, _ = _karcher_call(lib, rotvecs.reshape(-1, k, 3), weights.reshape(-1, k), tol, max_iter)
    return out.reshape(*batch, 3)


def _columns(columns) -> tuple[ctypes.Array, int]:
    values = [int(c) for c in columns]
    return (ctypes.c_int64 * max(len(values), 1))(*values), len(values)


_COLUMNS: dict[tuple[int, ...], tuple[ctypes.Array, int]] = {}


def _cached_columns(columns) -> tuple[ctypes.Array, int]:
    """:func:`_columns` of a layout's column list, kept (a layout has a few)."""
    key = tuple(columns)
    found = _COLUMNS.get(key)
    if found is None:
        if len(_COLUMNS) > 64:
            _COLUMNS.clear()
        found = _COLUMNS[key] = _columns(key)
    return found


def _aggregate_call(lib: ctypes.CDLL, actions: Tensor, sims: Tensor, mask: Tensor, tau: float,
                    euclidean, rotations, grippers, gripper_mode: str, contested: float,
                    low: float | None, high: float | None, tol: float,
                    max_iter: int) -> tuple[Tensor, Tensor] | None:
    """``(prior [B, H, A], weights [B, K])`` of float32 ``actions [B, K, H, A]``, ``sims``
    and boolean ``mask [B, K]``; ``None`` for a NaN/Inf action or kept similarity."""
    flat = actions.contiguous()
    s = sims.contiguous()
    m = mask.contiguous().view(torch.uint8)  # bool: one byte per entry
    b, k, h, a = flat.shape
    prior = torch.empty(b, h, a, dtype=torch.float32)
    weights = torch.empty(b, k, dtype=torch.float32)
    eu, rot, grip = (_cached_columns(euclidean), _cached_columns(rotations),
                     _cached_columns(grippers))
    code = lib.rts_elite_aggregate_f32(
        flat.data_ptr(), s.data_ptr(), m.data_ptr(), b, k, h, a, tau, eu[0], eu[1], rot[0],
        rot[1], grip[0], grip[1], int(gripper_mode == "discrete"), contested,
        int(low is not None), 0.0 if low is None else low, int(high is not None),
        0.0 if high is None else high, tol, min(int(max_iter), 1 << 62), prior.data_ptr(),
        weights.data_ptr())
    if code < 0:
        raise MemoryError("rts_torchrl aggregation kernel: could not allocate its work buffers")
    return None if code else (prior, weights)


def _aggregation_takes(tau: float, contested: float, gripper_mode: str, euclidean, rotations,
                       grippers, size: int) -> bool:
    """Whether the aggregation kernel takes these settings and layout columns: otherwise the
    torch path's checks say what is wrong, or (a column outside an action of ``size``, a
    layout edited after its checks) the kernel would read out of bounds."""
    if not (0.0 < tau < math.inf and 0.0 <= contested <= 1.0) or gripper_mode not in (
            "continuous", "discrete"):
        return False
    columns = [*euclidean, *grippers, *(c + i for c in rotations for i in range(3))]
    return all(0 <= c < size for c in columns)


def fused_elite_aggregate(actions: Tensor, sims: Tensor, mask: Tensor, tau: float, euclidean,
                          rotations, grippers, gripper_mode: str, contested: float,
                          low: float | None, high: float | None, tol: float = 1e-6,
                          max_iter: int = 100) -> tuple[Tensor, Tensor] | None:
    """``(prior, weights)`` of :meth:`rts_torchrl.modules.EliteAggregator.aggregate` in one
    kernel call: the softmax weights, the euclidean weighted sum, the Karcher mean of every
    rotation block (the torch iteration's steps and stopping rule) and the gripper rule, in
    float, summing over the candidates in order with the C library's ``exp``; values agree
    with the torch path to float rounding, not bit for bit. ``None`` where the kernel does
    not take the input, and the torch path then runs: no compiled kernel, not float32 on the
    CPU, shapes other than ``actions [B, K, H, A]`` with ``sims`` and ``mask [B, K]``, an
    empty input, autograd recording a graph through ``actions`` or ``sims``, a mask that is
    not boolean, a ``tau`` that is not a finite number ``> 0``, a ``contested`` outside
    ``[0, 1]``, an unknown ``gripper_mode``, a column outside the action, or a NaN/Inf action
    or kept similarity (the torch path's checks raise for those). A discrete vote whose winning share lies within
    float rounding of ``contested`` may pick the other rule than the torch path. The columns
    (``euclidean``, the first column of each ``rotations`` block, ``grippers``) partition
    the action (the caller's :class:`~rts_torchrl.modules.ActionLayout` checks it)."""
    if (actions.dtype != torch.float32 or sims.dtype != torch.float32 or actions.ndim != 4
            or actions.device.type != "cpu" or sims.device.type != "cpu"
            or mask.device.type != "cpu" or tuple(sims.shape) != tuple(actions.shape[:2])
            or tuple(mask.shape) != tuple(sims.shape) or actions.numel() == 0):
        return None
    if torch.is_grad_enabled() and (actions.requires_grad or sims.requires_grad):
        return None
    if mask.dtype != torch.bool or not _aggregation_takes(
            tau, contested, gripper_mode, euclidean, rotations, grippers, actions.shape[-1]):
        return None
    lib = _load_kernel()
    if lib is None:
        return None
    return _aggregate_call(lib, actions, sims, mask, float(tau), euclidean, rotations, grippers,
                           gripper_mode, float(contested), low, high, tol, max_iter)


_NAN = float("nan")
class SteerCall:
    """One prepared call of ``rts_steer_one_f32`` (see :func:`steer_one_call`), holding every
    buffer the kernel reads or writes; :meth:`run` runs it."""

    def __init__(self, lib: ctypes.CDLL, args: tuple, keep: tuple, outputs: tuple) -> None:
        self._lib, self._args, self._keep, self._outputs = lib, args, keep, outputs

    def run(self) -> tuple[Tensor, ...] | None:
        """``(keep [K] bool, dtw_r [K], weights [K], prior [H, A], confidence [1], t0 [1],
        evidence [1], has_prior [1] bool, source_episodes)``, or ``None`` for a NaN/Inf window
        or kept similarity (nothing was written)."""
        code = self._lib.rts_steer_one_f32(*self._args)
        if code == -1:
            raise MemoryError("rts_torchrl steering kernel: could not allocate its work buffers")
        if code < 0:
            return None
        return (*self._outputs, int(code))


def steer_one_call(actions: Tensor, dtw_actions: Tensor | None, spread_actions: Tensor | None,
                   sims: Tensor, mask: Tensor, episodes: Tensor | None, counted: Tensor | None,
                   *, schedule: tuple[float, ...], fixed_t0: float | None, kappa: float | None,
                   evidence: tuple[int, int, float, float] | None, num_steps: int | None,
                   tau: float, euclidean, rotations, grippers, gripper_mode: str,
                   contested: float, low: float | None, high: float | None, tol: float = 1e-6,
                   max_iter: int = 100) -> SteerCall | None:
    """What :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` runs after retrieval for
    one decision whose candidates can still give a prior, prepared as one kernel call
    (``csrc/steer.cpp``; ``None`` without the compiled library or for settings or layout
    columns the aggregation kernel does not take): the DTW consistency filter
    (``kappa``; ``None``: no filter), the guidance's start time (``schedule`` = ``s_ref,
    s_scale, c_max, alpha, beta, gamma, t_min`` of
    :class:`~rts_torchrl.modules.AdaptiveGuidance`, with ``evidence`` = ``min_episodes,
    full_episodes, spread_low, spread_high`` the strengths of
    :class:`~rts_torchrl.modules.EvidenceGuidance`), the agreement gate's step rule over
    ``num_steps`` and the elite aggregation of the kept candidates (the layout's columns, as
    :func:`fused_elite_aggregate`).

    ``actions`` ``[K, H, A]`` float32 (environment space), ``dtw_actions`` /
    ``spread_actions`` the same windows in the filter's / the spread's space (``None``: the
    actions themselves), ``sims`` ``[K]``, ``mask`` ``[K]`` bool (the candidates kept so
    far), ``episodes`` ``[K]`` int64 with ``counted`` ``[K]`` bool (the rows whose source
    episode counts; with ``evidence``). All float32 / int64 / bool on the CPU, C-contiguous
    (the caller checks).

    The filter and the aggregation are the stages' kernels; the guidance sums in candidate
    order, so ``t0`` agrees with the stages' to float rounding, not bit for bit."""
    lib = _load_kernel()
    k, h, a = actions.shape
    if lib is None or not _aggregation_takes(tau, contested, gripper_mode, euclidean, rotations,
                                             grippers, a):
        return None
    tail = 2 * k + h * a
    out = torch.empty(tail + 3, dtype=torch.float32)
    flags = torch.empty(k + 1, dtype=torch.uint8)
    m = mask.view(torch.uint8)
    dtw_actions = actions if dtw_actions is None else dtw_actions
    spread_actions = actions if spread_actions is None else spread_actions
    params = (ctypes.c_double * 16)(
        *schedule, _NAN if fixed_t0 is None else fixed_t0, 0.0 if kappa is None else kappa,
        *((0.0, 1.0) if evidence is None else evidence[2:]), tau, contested,
        _NAN if low is None else low, _NAN if high is None else high, tol)
    ints = (ctypes.c_int64 * 7)(
        kappa is not None, evidence is not None, *((1, 1) if evidence is None else evidence[:2]),
        num_steps or 0, gripper_mode == "discrete", min(int(max_iter), 1 << 62))
    eu, rot, grip = (_cached_columns(euclidean), _cached_columns(rotations),
                     _cached_columns(grippers))
    base, bits = out.data_ptr(), flags.data_ptr()
    args = (actions.data_ptr(), dtw_actions.data_ptr(), spread_actions.data_ptr(),
            sims.data_ptr(), m.data_ptr(), None if episodes is None else episodes.data_ptr(),
            None if counted is None else counted.view(torch.uint8).data_ptr(), k, h, a, params,
            ints, eu[0], eu[1], rot[0], rot[1], grip[0], grip[1], bits, base, base + 4 * k,
            base + 8 * k, base + 4 * tail, bits + k)
    outputs = (flags[:k].view(torch.bool), out[:k], out[k:2 * k], out[2 * k:tail].view(h, a),
               out[tail:tail + 1], out[tail + 1:tail + 2], out[tail + 2:],
               flags[k:].view(torch.bool))
    held = (actions, dtw_actions, spread_actions, sims, m, episodes, counted, params, ints, eu,
            rot, grip, out, flags)
    return SteerCall(lib, args, held, outputs)


def fused_steer_one(*args, **kwargs) -> tuple[Tensor, ...] | None:
    """:func:`steer_one_call` run: its :meth:`SteerCall.run`, or ``None`` without the
    compiled library or for a NaN/Inf window or kept similarity."""
    call = steer_one_call(*args, **kwargs)
    return None if call is None else call.run()


def float16_scores(codes: Tensor, query: Tensor) -> Tensor | None:
    """``[N]`` float32 scores ``<float(codes[i]), query>`` of float16 key codes ``[N, D]``
    (rows contiguous) against one float32 query ``[D]``, in one kernel call
    (``csrc/scan.cpp``; summed in float, 16 lanes then the lanes: each score is within
    ``D * 2**-24 * sum_j |codes[i, j] * query[j]|`` of the exact sum). ``None`` where the
    kernel does not take the input: no compiled kernel, other dtypes or devices,
    non-contiguous tensors or mismatched shapes."""
    if (codes.dtype != torch.float16 or query.dtype != torch.float32 or codes.ndim != 2
            or query.ndim != 1 or codes.shape[1] != query.shape[0]
            or any(t.device.type != "cpu" or not t.is_contiguous() for t in (codes, query))):
        return None
    lib = _load_kernel()
    if lib is None:
        return None
    n, d = codes.shape
    out = torch.empty(n)
    lib.rts_f16_scores(codes.data_ptr(), query.data_ptr(), n, d, out.data_ptr())
    return out


def float16_topk(codes: Tensor, errors: Tensor, norms: Tensor, keys: Tensor, query: Tensor,
                 k: int, max_rerank: int, valid: Tensor | None = None,
                 query_norm: float | None = None) -> tuple[Tensor, Tensor, int] | None:
    """``(sims [k], rows [k], reranked)``: the top ``k`` of one float32 query ``[D]`` over
    float32 ``keys [N, D]`` by their float32 similarities, found through their float16 copy
    ``codes [N, D]`` in one kernel call (``csrc/scan.cpp``): each float16 score is bounded by
    :func:`~rts_torchrl.functional.retrieval.float16_score_bound` from ``errors [N]`` and
    ``norms [N]`` (upper bounds of ``|key - codes|`` and ``|key|``) and only the rows whose
    upper bound reaches the ``k``-th best lower bound (``reranked`` of them) get their float32
    similarity; equal similarities rank the lower row first. ``valid [N]`` (bool) restricts
    the rows. ``None`` where the kernel does not take the input (no compiled kernel, other
    dtypes, devices or shapes, non-contiguous tensors), where more than ``max_rerank`` rows
    would be reranked, fewer than ``k`` rows are valid, or a score is not finite: the float32
    scan then runs."""
    n = keys.shape[0] if keys.ndim == 2 else -1
    if (codes.dtype != torch.float16 or keys.dtype != torch.float32 or query.dtype != torch.float32
            or errors.dtype != torch.float32 or norms.dtype != torch.float32
            or codes.ndim != 2 or tuple(codes.shape) != tuple(keys.shape) or query.ndim != 1
            or query.shape[0] != codes.shape[1] or tuple(errors.shape) != (n,)
            or tuple(norms.shape) != (n,) or not 1 <= k <= n
            or (valid is not None and (valid.dtype != torch.bool or tuple(valid.shape) != (n,)))
            or any(t.device.type != "cpu" or not t.is_contiguous()
                   for t in (codes, errors, norms, keys, query)
                   + (() if valid is None else (valid,)))):
        return None
    lib = _load_kernel()
    if lib is None:
        return None
    if query_norm is None:
        query_norm = float(query.norm()) * (1.0 + 1e-5)
    sims = torch.empty(k)
    rows = torch.empty(k, dtype=torch.long)
    mask = None if valid is None else valid.view(torch.uint8)
    code = lib.rts_f16_topk(codes.data_ptr(), errors.data_ptr(), norms.data_ptr(),
                            keys.data_ptr(), None if mask is None else mask.data_ptr(),
                            query.data_ptr(), n, codes.shape[1], float(query_norm), int(k),
                            int(max_rerank), sims.data_ptr(), rows.data_ptr())
    if code == -4:
        raise MemoryError("rts_torchrl float16 search kernel: could not allocate its work buffers")
    if code < 0:
        return None
    return sims, rows, int(code)
