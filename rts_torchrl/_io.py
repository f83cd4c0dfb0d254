"""Small file helpers shared by every layer (no torch, no TensorDict)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_json", "atomic_write_bytes", "fsync_dir"]


def fsync_dir(path: str | os.PathLike) -> None:
    """fsyncs a directory, so that renames and unlinks in it survive a power loss (a no-op
    where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` so that a kill at any instant leaves the old or the new file.

    The bytes go to a temporary file unique to this writer in the same directory, are
    fsynced, then renamed over ``path``; the directory is fsynced so the rename survives a
    power loss.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> atomic_write_bytes(d / "x.bin", b"abc")
        >>> (d / "x.bin").read_bytes(), sorted(p.name for p in d.iterdir())
        (b'abc', ['x.bin'])
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: str | os.PathLike, data: Any, *, indent: int | None = 2) -> None:
    """Writes ``data`` as JSON to ``path`` atomically (see :func:`atomic_write_bytes`).

    Examples:
        >>> import json, tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "meta.json"
        >>> atomic_write_json(p, {"length": 3})
        >>> json.loads(p.read_text())
        {'length': 3}
    """
    atomic_write_bytes(path, json.dumps(data, indent=indent).encode())
