"""Autograd modes for state a process keeps across RtS decisions."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def kept_state() -> Iterator[None]:
    """Builds tensors that outlive the call as ordinary ones, whatever mode the caller is in.

    An RtS decision runs under :func:`torch.inference_mode`; a cache, a copy or a
    projection first built there would be an inference tensor, which later in-place updates
    or autograd outside inference mode refuse. ``inference_mode(False)`` alone turns gradient
    tracking back on, so gradients stay off here too.

    Examples:
        >>> with torch.inference_mode():
        ...     with kept_state():
        ...         t = torch.zeros(2)
        >>> t.is_inference(), t.requires_grad
        (False, False)
    """
    with torch.inference_mode(False), torch.no_grad():
        yield
