"""Loader for the compiled DTW recursion, with a pure-torch wavefront fallback.

The compiled kernel is built once by :func:`torch.utils.cpp_extension.load` (it needs
a C++ compiler and ``ninja``) and cached by torch. Set ``RTS_TORCHRL_PURE_TORCH_DTW=1``
to force the pure-torch path.
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings
from pathlib import Path

import torch
from torch import Tensor

_KERNEL = None
_KERNEL_FAILED = False


def _cpu_features() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line
    except OSError:
        pass
    return platform.processor()


def _load_kernel():
    global _KERNEL, _KERNEL_FAILED
    if _KERNEL is not None or _KERNEL_FAILED:
        return _KERNEL
    if os.environ.get("RTS_TORCHRL_PURE_TORCH_DTW", "0") == "1":
        _KERNEL_FAILED = True
        return None
    try:
        from torch.utils.cpp_extension import load

        source = Path(__file__).with_name("csrc") / "dtw.cpp"
        flags = ["-O3", "-march=native", "-fopenmp"]
        # The build is cached by name: key it on the source and on this CPU's features,
        # since -march=native code must not be reused on a different processor.
        tag = hashlib.sha1(source.read_bytes() + _cpu_features().encode()).hexdigest()[:10]
        _KERNEL = load(
            name=f"rts_torchrl_dtw_{tag}",
            sources=[str(source)],
            extra_cflags=flags,
            extra_ldflags=["-fopenmp"],
            verbose=False,
        )
    except Exception as err:  # compiler or ninja missing: keep working, slower
        _KERNEL_FAILED = True
        warnings.warn(
            "rts_torchrl: the compiled DTW kernel could not be built "
            f"({type(err).__name__}: {err}); falling back to the pure-torch recursion. "
            "Install a C++ compiler and `pip install ninja` for the fast path.",
            RuntimeWarning,
            stacklevel=3,
        )
    return _KERNEL


def kernel_available() -> bool:
    """Whether the compiled DTW recursion is in use."""
    return _load_kernel() is not None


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


def dtw_pairs(a: Tensor, b: Tensor) -> Tensor:
    """DTW distances of ``P`` pairs ``a [P, H, D]``, ``b [P, W, D]`` -> ``[P]``."""
    kernel = _load_kernel() if a.device.type == "cpu" else None
    if kernel is not None and a.dtype in (torch.float32, torch.float64):
        return kernel.dtw_pairs(a, b)
    return dtw_pairs_torch(a, b)
