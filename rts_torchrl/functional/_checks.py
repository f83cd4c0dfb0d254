"""Input checks of the functional API and the modules: NaN/Inf stop at the door.

The check is one reduction per tensor: a float sum is finite only if every summand is
(any NaN gives NaN, any Inf gives Inf or NaN), so ``x.sum()`` answers for the common,
clean case in ~2-4 us; only a non-finite sum (a bad value, a masked-out ``-inf``
placeholder, or an overflow of large finite values) pays for the masked and exact
element-wise tests. ``torch.isfinite(x).all()`` costs 4-30x more on decision-sized
tensors.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def check_finite(
    x: Tensor,
    owner: str,
    name: str,
    *,
    where: Tensor | None = None,
    where_name: str = "mask",
    hint: str = "",
) -> None:
    """Raises ``ValueError`` if ``x`` (where ``where`` is ``True``) holds NaN or Inf.

    The message names ``owner``, ``name``, the NaN and Inf counts and the first bad index,
    then ``hint``. Integer and boolean tensors always pass.
    """
    if not x.is_floating_point() or math.isfinite(x.sum().item()):
        return  # every value is finite, masked or not
    y = x if where is None else torch.where(where, x, x.new_zeros(()))
    if where is not None and math.isfinite(y.sum().item()):
        return
    bad = ~torch.isfinite(y)
    if not bool(bad.any()):
        return  # the sum overflowed; every value is finite
    nan = int(torch.isnan(y).sum())
    inf = int(bad.sum()) - nan
    first = tuple(int(i) for i in bad.nonzero()[0].tolist())
    scope = "" if where is None else f" where {where_name} is True"
    raise ValueError(
        f"{owner}: {name} must be finite{scope}, got {nan} NaN and {inf} Inf among its "
        f"{y.numel()} values (first at index {first}).{(' ' + hint) if hint else ''}"
    )


def check_number(value, owner: str, name: str, *, low: float | None = None,
                 high: float | None = None, low_open: bool = False) -> None:
    """Raises ``ValueError`` unless ``value`` is a finite number in ``[low, high]``
    (``(low, high]`` with ``low_open``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v <= high
    if not ok and low is None and high is None:
        raise ValueError(f"{owner}: {name} must be a finite number, got {value!r}.")
    if not ok:
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        span = f"{'(' if low_open or low is None else '['}{lo}, {hi}{']' if high is not None else ')'}"
        raise ValueError(f"{owner}: {name} must be a finite number in {span}, got {value!r}.")
