"""The files of a persisted :class:`~rts_torchrl.memory.SuccessMemory` and how they are written.

A memory directory holds::

    memory.json            the commit record (written last, atomically): dimensions, counters,
                           FIFO position, generation, commit id and a CRC32 per block of rows
    memory.lock            one writer at a time: an fcntl lock, holding the writer's PID
    memory.journal         only during a commit that overwrites committed rows: their old bytes
    storage_<G>/           generation G of the storage, one raw file per entry field
        <field>.memmap     [max_size, *shape] raw values (no header, nothing to unpickle)
        layout.json        dimensions and size of the generation (written once, never rewritten)

Every file is new-then-renamed or append-only for the rows ``memory.json`` does not count yet,
so a kill at any instant leaves the previous or the next committed state:

* rows past the committed ``length`` are not served, so appends need no journal;
* a commit that overwrites committed rows (FIFO at capacity) first writes the old bytes of
  those rows to ``memory.journal`` (atomically), then the rows, then ``memory.json``, then
  removes the journal; a journal whose commit id is the one ``memory.json`` records is an
  interrupted commit and is rolled back on open;
* a bigger storage (growth of an unlimited memory) is a new generation whose files are hard
  links of the old ones, extended in place (no copy); a rewritten memory (``load_state_dict``,
  repair) is a new generation of new files. ``memory.json`` names the generation to serve.

Nothing here is unpickled: the storage files are raw arrays of the dtypes of :func:`schema`, and
the metadata is JSON.
"""

from __future__ import annotations

import errno
import fcntl
import gc
import json
import mmap
import os
import re
import shutil
import struct
import warnings
import weakref
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from rts_torchrl._io import atomic_write_bytes, atomic_write_json, fsync_dir

__all__ = ["DamagedMemoryError", "schema", "check_directory", "repair_directory"]

META = "memory.json"
LOCK = "memory.lock"
JOURNAL = "memory.journal"
LAYOUT = "layout.json"
BLOCK_ROWS = 1024
_PARALLEL_BLOCKS = 64  # blocks from which a checksum pass runs on several threads
FORMAT_VERSION = 2
LEGACY_STORAGE_FILES = ("storage_metadata.json", "meta.json")  # TorchRL's, never read
_JOURNAL_MAGIC = b"RTSUNDO1"
_STORAGE_RE = re.compile(r"^storage_(\d+)$")
_TMP_RE = re.compile(
    r"^\.(memory\.json|memory\.journal|layout\.json|index\.json|index_\d+\.faiss)\..*\.tmp$")
INDEX_FILES_RE = re.compile(r"^(index\.json|index_\d+\.faiss)$")  # ApproximateKeyIndex's
REQUIRED_META = ("format_version", "key_dim", "horizon", "action_dim", "capacity",
                 "generation", "max_size", "length", "counters", "tasks")


class DamagedMemoryError(ValueError):
    """A memory directory that cannot be served as it is; the message says how to recover."""


def repair_hint(directory: Path) -> str:
    return f"run `rts memory repair dir={directory}` to keep the intact entries"


def damaged(directory: Path, what: str) -> DamagedMemoryError:
    """The one-line error for a damaged directory, with the recovery command."""
    return DamagedMemoryError(f"SuccessMemory: {directory} is damaged: {what}; {repair_hint(directory)}.")


def schema(key_dim: int, horizon: int, action_dim: int) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """``{field: (dtype, per-entry shape)}`` of a memory's entries, in storage order.

    Examples:
        >>> {name: shape for name, (dtype, shape) in schema(4, 3, 2).items()}["actions"]
        (3, 2)
    """
    return {
        "key": (np.dtype(np.float32), (key_dim,)),
        "actions": (np.dtype(np.float32), (horizon, action_dim)),
        "pad_mask": (np.dtype(np.bool_), (horizon,)),
        "episode": (np.dtype(np.int64), ()),
        "step": (np.dtype(np.int64), ()),
        "task": (np.dtype(np.int64), ()),
        "progress": (np.dtype(np.float32), ()),
        "score": (np.dtype(np.float32), ()),
        "time": (np.dtype(np.float64), ()),
    }


def field_bytes(dtype: np.dtype, shape: tuple[int, ...]) -> int:
    return int(dtype.itemsize * int(np.prod(shape, dtype=np.int64)))


def storage_dir(directory: Path, generation: int) -> Path:
    return directory / f"storage_{generation}"


# ----------------------------------------------------------------------------- lock
_HELD: weakref.WeakSet = weakref.WeakSet()


class DirectoryLock:
    """An exclusive ``fcntl.flock`` on ``memory.lock``, holding this process's PID.

    The lock is released by :meth:`release` or when the process ends (a SIGKILL included);
    forked children (e.g. a ``ParallelEnv`` worker) drop their copy of it.
    """

    def __init__(self, directory: Path) -> None:
        self.path = directory / LOCK
        self.fd: int | None = None
        for attempt in range(2):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                holder = self.holder()
                if attempt == 0 and holder == os.getpid():
                    gc.collect()  # an unreachable memory of this process may still hold it
                    continue
                raise RuntimeError(
                    f"SuccessMemory: {directory} is in use by process {holder} (it holds "
                    f"{self.path}); one writer at a time: stop that process or close its memory, "
                    "or open the directory with SuccessMemory.open(dir, read_only=True)."
                ) from None
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            _HELD.add(self)
            return

    def holder(self) -> int | str:
        try:
            text = self.path.read_text().strip()
        except OSError:
            return "unknown"
        return int(text) if text.isdigit() else "unknown"

    def release(self, _close=os.close) -> None:
        # ``os.close`` bound at definition: a memory collected at interpreter exit (its
        # ``__del__``) may run after the ``os`` module's globals are cleared
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                _close(fd)  # closing the last descriptor releases the flock
            except OSError:
                pass

    def _forget_in_child(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                os.close(fd)  # the parent's descriptor keeps the lock
            except OSError:
                pass


def _after_fork_in_child() -> None:
    for lock in list(_HELD):
        lock._forget_in_child()


os.register_at_fork(after_in_child=_after_fork_in_child)


# --------------------------------------------------------------------------- files
def write_layout(path: Path, layout: dict[str, Any]) -> None:
    atomic_write_json(path / LAYOUT, layout)


def create_generation(path: Path, fields: dict, max_size: int, layout: dict[str, Any]) -> None:
    """New files for ``max_size`` rows (sparse, zero) under a fresh ``path``."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    for name, (dtype, shape) in fields.items():
        with open(path / f"{name}.memmap", "wb") as f:
            f.truncate(max_size * field_bytes(dtype, shape))
            f.flush()
            os.fsync(f.fileno())
    write_layout(path, layout)
    fsync_dir(path)
    fsync_dir(path.parent)


def extend_generation(old: Path, new: Path, fields: dict, max_size: int, layout: dict[str, Any]) -> None:
    """Generation ``new`` of ``max_size`` rows sharing the rows of ``old`` (hard links, no copy)."""
    if new.exists():
        shutil.rmtree(new)
    new.mkdir(parents=True)
    for name, (dtype, shape) in fields.items():
        src, dst = old / f"{name}.memmap", new / f"{name}.memmap"
        try:
            os.link(src, dst)
        except OSError:  # a filesystem without hard links: copy once
            shutil.copyfile(src, dst)
        size = max_size * field_bytes(dtype, shape)
        if dst.stat().st_size < size:
            os.truncate(dst, size)  # the committed prefix is untouched
    write_layout(new, layout)
    fsync_dir(new)
    fsync_dir(new.parent)


def file_problem(path: Path, fields: dict, max_size: int) -> str | None:
    """What is wrong with the files of a generation of ``max_size`` rows (``None``: sizes fine)."""
    if not path.is_dir():
        return f"its storage {path.name}/ is missing"
    for name, (dtype, shape) in fields.items():
        file = path / f"{name}.memmap"
        if not file.is_file():
            return f"{path.name}/{file.name} is missing"
        need = max_size * field_bytes(dtype, shape)
        have = file.stat().st_size
        if have < need:
            return f"{path.name}/{file.name} holds {have} bytes, {need} expected ({max_size} rows)"
    return None


def map_generation(path: Path, fields: dict, max_size: int, *, writable: bool) -> dict[str, np.memmap]:
    """The raw arrays of a generation (``r+`` for the writer, copy-on-write for readers)."""
    mode = "r+" if writable else "c"
    return {
        name: np.memmap(path / f"{name}.memmap", dtype=dtype, mode=mode, shape=(max_size, *shape))
        for name, (dtype, shape) in fields.items()
    }


def _mapping(arr: np.ndarray):
    """The ``mmap`` under a memmap of a whole file (``None`` otherwise)."""
    mm = getattr(arr, "_mmap", None)
    return mm if isinstance(arr, np.memmap) and mm is not None and arr.offset == 0 else None


def flush(arrays: dict[str, np.ndarray], blocks=None) -> None:
    """Writes the arrays' dirty pages to their files (``msync``): all of them, or only the
    rows of ``blocks`` (block indices of :data:`BLOCK_ROWS` rows) — a commit of one episode
    into a memory of millions of rows then syncs a few MB, not a walk over every page."""
    for arr in arrays.values():
        if not isinstance(arr, np.memmap):
            continue
        mm = _mapping(arr)
        if blocks is None or mm is None:
            arr.flush()
            continue
        row = arr.strides[0] if arr.ndim else arr.itemsize
        total = len(mm)
        for b in sorted(blocks):
            start = (b * BLOCK_ROWS * row) // mmap.PAGESIZE * mmap.PAGESIZE
            stop = min(total, (b + 1) * BLOCK_ROWS * row)
            if stop > start:
                mm.flush(start, stop - start)


def _release_rows(arrays: dict[str, np.ndarray], r0: int, r1: int) -> None:
    """``MADV_DONTNEED`` on the whole pages of rows ``[r0, r1)`` of every mapped field: the
    files stay in the page cache, this process's resident set no longer counts those pages,
    and later reads fault in only what they touch."""
    for arr in arrays.values():
        mm = _mapping(arr)
        if mm is None or not hasattr(mm, "madvise"):
            continue
        row = arr.strides[0] if arr.ndim else arr.itemsize
        start = -(-(r0 * row) // mmap.PAGESIZE) * mmap.PAGESIZE
        stop = min(len(mm), (r1 * row) // mmap.PAGESIZE * mmap.PAGESIZE)
        if stop > start:
            try:
                mm.madvise(mmap.MADV_DONTNEED, start, stop - start)
            except (OSError, ValueError):  # pragma: no cover
                return


def block_checksums(arrays: dict[str, np.ndarray], length: int, blocks=None,
                    previous: list[int] | None = None, *, previous_length: int | None = None,
                    release: bool = False) -> list[int]:
    """CRC32 of each block of :data:`BLOCK_ROWS` rows of ``[0, length)`` over every field.

    Only ``blocks`` are recomputed when ``previous`` is given (the others are kept), and
    the last block, whose row range ends at ``length``, unless ``previous_length`` (the
    length ``previous`` was computed at) says the length has not changed. With
    ``release``, the pages of each block are unmapped from this process once read (a full
    pass over a large memory then never holds it all resident).
    """
    count = -(-length // BLOCK_ROWS)
    if previous is None or blocks is None:
        out, todo = [0] * count, list(range(count))
    else:
        kept = min(len(previous), count)
        out = list(previous[:kept]) + [0] * (count - kept)
        last = {count - 1} if count and previous_length != length else set()
        todo = sorted({b for b in blocks if b < count} | set(range(kept, count)) | last)
    def one(b: int) -> int:
        r0, r1 = b * BLOCK_ROWS, min((b + 1) * BLOCK_ROWS, length)
        crc = 0
        for arr in arrays.values():
            crc = zlib.crc32(np.ascontiguousarray(arr[r0:r1]).view(np.uint8), crc)
        if release:
            _release_rows(arrays, r0, r1)
        return crc

    if len(todo) >= _PARALLEL_BLOCKS and (os.cpu_count() or 1) > 1:
        # zlib releases the GIL on large buffers: a full pass (reopen) uses the cores
        with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
            for b, crc in zip(todo, pool.map(one, todo)):
                out[b] = crc
    else:
        for b in todo:
            out[b] = one(b)
    return out


def bad_blocks(arrays: dict[str, np.ndarray], length: int, recorded: list[int], *,
               release: bool = False) -> list[int]:
    actual = block_checksums(arrays, length, release=release)
    if len(recorded) != len(actual):
        return list(range(len(actual)))
    return [b for b, (x, y) in enumerate(zip(actual, recorded)) if x != y]


# ------------------------------------------------------------------------- journal
def write_journal(directory: Path, commit: int, generation: int, positions: np.ndarray,
                  arrays: dict[str, np.ndarray]) -> None:
    """Saves the current bytes of rows ``positions`` before a commit overwrites them."""
    payload = b"".join(np.ascontiguousarray(arr[positions]).tobytes() for arr in arrays.values())
    header = json.dumps({"commit": commit, "generation": generation,
                         "positions": positions.tolist(), "crc": zlib.crc32(payload)}).encode()
    atomic_write_bytes(directory / JOURNAL, _JOURNAL_MAGIC + struct.pack("<Q", len(header))
                       + header + payload)


def read_journal(directory: Path, fields: dict) -> dict[str, Any] | None:
    """The undo journal of ``directory`` (``None`` if there is none); raises if it is corrupt."""
    path = directory / JOURNAL
    if not path.exists():
        return None
    raw = path.read_bytes()
    try:
        if raw[:8] != _JOURNAL_MAGIC:
            raise ValueError("bad magic")
        (size,) = struct.unpack("<Q", raw[8:16])
        header = json.loads(raw[16:16 + size])
        payload = raw[16 + size:]
        if zlib.crc32(payload) != header["crc"]:
            raise ValueError("checksum mismatch")
        positions = np.asarray(header["positions"], dtype=np.int64)
        rows, offset = {}, 0
        for name, (dtype, shape) in fields.items():
            n = positions.size * field_bytes(dtype, shape)
            rows[name] = np.frombuffer(payload[offset:offset + n], dtype=dtype).reshape(
                positions.size, *shape)
            offset += n
        if offset != len(payload):
            raise ValueError("size mismatch")
    except (ValueError, KeyError, TypeError, struct.error, json.JSONDecodeError) as err:
        raise damaged(directory, f"{JOURNAL} is corrupt ({err})") from None
    return {"commit": int(header["commit"]), "generation": int(header["generation"]),
            "positions": positions, "rows": rows}


def apply_journal(arrays: dict[str, np.ndarray], journal: dict[str, Any]) -> None:
    """Restores the rows an interrupted commit had started to overwrite."""
    positions = journal["positions"]
    if positions.size and positions.max() >= next(iter(arrays.values())).shape[0]:
        raise ValueError("journal positions out of range")
    for name, arr in arrays.items():
        arr[positions] = journal["rows"][name]


def remove_journal(directory: Path) -> None:
    try:
        os.unlink(directory / JOURNAL)
    except FileNotFoundError:
        pass


# ------------------------------------------------------------------------ metadata
def read_meta(directory: Path) -> dict[str, Any] | None:
    """``memory.json`` of ``directory``, checked; ``None`` when there is none."""
    path = directory / META
    if not path.exists():
        return None
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise damaged(directory, f"{META} is not valid JSON ({err})") from None
    missing = [] if not isinstance(meta, dict) else [k for k in REQUIRED_META if k not in meta]
    if not isinstance(meta, dict) or missing:
        raise damaged(directory, f"{META} is not a success memory's metadata (missing "
                                 f"{missing or list(REQUIRED_META)})")
    if meta["format_version"] not in (1, FORMAT_VERSION):
        raise DamagedMemoryError(
            f"SuccessMemory: {path} has format_version {meta['format_version']!r}; this version "
            f"of rts_torchrl reads 1 and {FORMAT_VERSION}."
        )
    ints = ("key_dim", "horizon", "action_dim", "generation", "max_size", "length")
    bad = [k for k in ints if not isinstance(meta[k], int) or isinstance(meta[k], bool) or meta[k] < 0]
    if bad or meta["max_size"] < 1 or meta["length"] > meta["max_size"] or min(
            meta["key_dim"], meta["horizon"], meta["action_dim"]) < 1:
        raise damaged(directory, f"{META} is inconsistent ({', '.join(f'{k}={meta[k]!r}' for k in ints)})")
    return meta


def storage_generations(directory: Path) -> list[int]:
    """Generation numbers of the ``storage_<G>`` directories present, in increasing order."""
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _STORAGE_RE.match(p.name)
        if m and p.is_dir():
            found.append(int(m.group(1)))
    return sorted(found)


def unknown_files(directory: Path, generation: int, fields: dict) -> list[str]:
    """Files in ``directory`` that no success memory writes (they are never read)."""
    known = {META, LOCK, JOURNAL}
    out = []
    for p in sorted(directory.iterdir()):
        if (p.name in known or _TMP_RE.match(p.name) or INDEX_FILES_RE.match(p.name)
                or (_STORAGE_RE.match(p.name) and p.is_dir())):
            continue
        out.append(p.name)
    current = storage_dir(directory, generation)
    if current.is_dir():
        allowed = {f"{name}.memmap" for name in fields} | {LAYOUT, *LEGACY_STORAGE_FILES}
        out += [f"{current.name}/{p.name}" for p in sorted(current.iterdir())
                if p.name not in allowed and not _TMP_RE.match(p.name)]
    return out


def warn_unknown(directory: Path, names: list[str]) -> None:
    if names:
        warnings.warn(
            f"SuccessMemory: ignoring {names} in {directory}: not files of a success memory "
            "(they are never read).",
            stacklevel=3,
        )


def remove_stale(directory: Path, generation: int) -> list[str]:
    """Removes what an interrupted write left: other generations and temporary files."""
    removed = []
    for g in storage_generations(directory):
        if g != generation:
            shutil.rmtree(storage_dir(directory, g), ignore_errors=True)
            removed.append(f"storage_{g}")
    for p in list(directory.iterdir()) + list(storage_dir(directory, generation).glob(".*.tmp")):
        if _TMP_RE.match(p.name):
            p.unlink(missing_ok=True)
            removed.append(p.name)
    return removed


# ------------------------------------------------------------------- check / repair
def _infer_layout(path: Path) -> dict[str, Any] | None:
    """Dimensions of a generation from its ``layout.json`` or, failing that, its file sizes."""
    try:
        layout = json.loads((path / LAYOUT).read_text())
        if all(isinstance(layout.get(k), int) for k in ("key_dim", "horizon", "action_dim", "max_size")):
            return layout
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        pass
    try:
        sizes = {n: (path / f"{n}.memmap").stat().st_size for n in ("episode", "key", "pad_mask", "actions")}
    except OSError:
        return None
    rows = sizes["episode"] // 8
    if rows < 1 or sizes["key"] % (4 * rows) or sizes["pad_mask"] % rows:
        return None
    horizon = sizes["pad_mask"] // rows
    if horizon < 1 or sizes["actions"] % (4 * rows * horizon):
        return None
    return {"key_dim": sizes["key"] // (4 * rows), "horizon": horizon,
            "action_dim": sizes["actions"] // (4 * rows * horizon), "max_size": rows, "capacity": None}


def _chronological_rows(meta: dict[str, Any]) -> np.ndarray:
    """Storage rows of the committed entries, oldest first."""
    length, max_size, rows = meta["length"], meta["max_size"], meta.get("rows", meta["length"])
    if meta["format_version"] == 1:
        start = meta.get("cursor", 0) if length == max_size else 0
    else:
        start = rows % max_size if rows > max_size else 0
    return (np.arange(length) + start) % max(length, 1)


def analyse(directory: Path) -> dict[str, Any]:
    """Everything :func:`check_directory` reports, plus what :func:`repair_directory` needs."""
    directory = Path(directory)
    report: dict[str, Any] = {"directory": str(directory), "ok": False, "problems": [],
                              "notes": [], "entries": 0, "recorded": None, "lost": 0}
    if not directory.is_dir():
        report["problems"].append(f"{directory} is not a directory")
        return report
    try:
        meta = read_meta(directory)
    except DamagedMemoryError as err:
        meta = None
        report["problems"].append(str(err).split(": ", 1)[1].split(f"; {repair_hint(directory)}")[0])
    gens = storage_generations(directory)
    if meta is None:
        if not report["problems"]:
            if not gens:
                report["problems"].append(f"{directory} holds no success memory (no {META})")
                return report
            report["problems"].append(f"{META} is missing but storage_{gens[-1]}/ remains")
        return _salvage_without_meta(directory, gens, report)
    report["recorded"] = meta["length"]
    report["meta"] = meta
    fields = schema(meta["key_dim"], meta["horizon"], meta["action_dim"])
    gen, max_size, length = meta["generation"], meta["max_size"], meta["length"]
    path = storage_dir(directory, gen)
    report["unknown"] = unknown_files(directory, gen, fields)
    if report["unknown"]:
        report["notes"].append(f"ignored files that are not part of a memory: {report['unknown']}")
    stale = [g for g in gens if g != gen]
    if stale:
        report["notes"].append(f"left over by an interrupted write (removed by the next writer): "
                               f"{[f'storage_{g}' for g in stale]}")
    if length == 0:
        report.update(ok=not report["problems"], entries=0)
        return report
    problem = file_problem(path, fields, max_size)
    if problem is not None:
        report["problems"].append(problem)
        report["lost"] = length
        report["salvage"] = _partial_salvage(path, fields, max_size, meta)
        report["entries"] = len(report["salvage"][1]) if report["salvage"] else 0
        report["lost"] = length - report["entries"]
        return report
    arrays = map_generation(path, fields, max_size, writable=False)
    try:
        journal = read_journal(directory, fields)
    except DamagedMemoryError as err:
        journal = None
        report["problems"].append(f"{JOURNAL} is corrupt ({str(err).split('corrupt (')[-1].split(')')[0]})")
    if journal is not None:
        if journal["commit"] == meta.get("commit", 0) and journal["generation"] == gen:
            apply_journal(arrays, journal)
            report["notes"].append(f"an interrupted commit was rolled back ({JOURNAL})")
        else:
            report["notes"].append(f"stale {JOURNAL} of a finished commit (removed by the next writer)")
    recorded = meta.get("checksums")
    covered = recorded.get("length", length) if isinstance(recorded, dict) else length
    if covered != length and isinstance(covered, int) and 0 <= covered <= max_size:
        report["problems"].append(f"{META} records {length} entries but its checksums cover {covered}")
        rows = meta.get("rows", length)
        meta = {**meta, "length": covered, "rows": covered if rows <= max_size else rows}
        length = covered
        report["meta"] = meta
    if recorded is None:
        report["notes"].append("no checksums recorded (written by an older version): sizes checked only")
        good = np.ones(length, dtype=bool)
    else:
        blocks = recorded.get("blocks", []) if isinstance(recorded, dict) else []
        if not isinstance(recorded, dict) or recorded.get("block_rows") != BLOCK_ROWS:
            report["problems"].append(f"{META} records checksums in an unknown layout")
            blocks = []
        bad = bad_blocks(arrays, length, blocks)
        good = np.ones(length, dtype=bool)
        for b in bad:
            good[b * BLOCK_ROWS:(b + 1) * BLOCK_ROWS] = False
        if bad:
            rows = int((~good).sum())
            report["problems"].append(
                f"{rows} of {length} entries in {path.name}/ do not match the checksums {META} "
                f"records (blocks {bad[:5]}{'...' if len(bad) > 5 else ''} of {BLOCK_ROWS} rows)")
    order = _chronological_rows(meta)
    keep = order[good[order]]
    report["salvage"] = (arrays, keep)
    report["entries"] = int(keep.size)
    report["lost"] = length - int(keep.size)
    report["ok"] = not report["problems"]
    return report


def _partial_salvage(path: Path, fields: dict, max_size: int, meta: dict[str, Any]):
    """Rows still whole when some files are missing or short: none if a field is missing."""
    avail = max_size
    for name, (dtype, shape) in fields.items():
        file = path / f"{name}.memmap"
        if not file.is_file():
            return None
        rows = file.stat().st_size // max(1, field_bytes(dtype, shape))
        avail = min(avail, rows)
    if avail < 1:
        return None
    arrays = map_generation(path, fields, avail, writable=False)
    order = _chronological_rows(meta)
    return arrays, order[order < avail]


def _salvage_without_meta(directory: Path, gens: list[int], report: dict[str, Any]) -> dict[str, Any]:
    """``memory.json`` is lost: the newest generation's rows that hold an entry, by time."""
    for gen in reversed(gens):
        path = storage_dir(directory, gen)
        layout = _infer_layout(path)
        if layout is None:
            continue
        fields = schema(layout["key_dim"], layout["horizon"], layout["action_dim"])
        if file_problem(path, fields, layout["max_size"]) is not None:
            continue
        arrays = map_generation(path, fields, layout["max_size"], writable=False)
        key = arrays["key"]
        norms = np.linalg.norm(key.astype(np.float64), axis=-1) if key.size else np.zeros(0)
        whole = (arrays["time"] > 0) & np.isfinite(arrays["time"]) & (np.abs(norms - 1) < 1e-3)
        whole &= np.isfinite(key).all(-1) & np.isfinite(arrays["actions"].reshape(len(key), -1)).all(-1)
        rows = np.nonzero(whole)[0]
        order = np.lexsort((arrays["step"][rows], arrays["episode"][rows], arrays["time"][rows]))
        keep = rows[order]
        report["salvage"] = (arrays, keep)
        report["layout"] = {**layout, "generation": gen}
        report["entries"] = int(keep.size)
        report["notes"].append(
            f"{keep.size} entries found in storage_{gen}/ without a commit record (counters are "
            "rebuilt from them; task names are lost, their ids kept)")
        return report
    report["notes"].append("no storage generation is readable")
    return report


def check_directory(directory: str | os.PathLike) -> dict[str, Any]:
    """A report on a memory directory; reads only, needs no lock.

    Returns:
        ``{"ok", "directory", "entries" (intact committed entries), "recorded" (entries
        memory.json records), "lost", "problems" (what is wrong), "notes"}``.
    """
    for _ in range(3):
        report = analyse(Path(directory))
        if report["ok"] or "meta" not in report:
            break
        try:  # a writer committed while this check read: check the new state
            again = read_meta(Path(directory))
        except DamagedMemoryError:
            break
        if again is None or again.get("commit") == report["meta"].get("commit"):
            break
    return {k: report[k] for k in ("ok", "directory", "entries", "recorded", "lost", "problems", "notes")}


def repair_directory(directory: str | os.PathLike) -> dict[str, Any]:
    """Keeps the intact committed entries of a damaged directory as a new generation.

    Takes the writer lock. The entries that verify (oldest first) are rewritten into a new
    storage generation and a new ``memory.json``; the report says what was lost.
    """
    directory = Path(directory)
    lock = DirectoryLock(directory) if directory.is_dir() else None
    try:
        report = analyse(directory)
        out = {k: report[k] for k in ("directory", "entries", "recorded", "lost", "problems", "notes")}
        out["ok_before"] = report["ok"]
        if report["ok"]:
            out.update(repaired=False, kept=report["entries"])
            return out
        salvage = report.get("salvage")
        meta = report.get("meta")
        if meta is None and "layout" not in report:
            out.update(repaired=False, kept=0)
            out["notes"] = [*out["notes"], "nothing to salvage"]
            return out
        arrays, keep = salvage if salvage is not None else ({}, np.zeros(0, dtype=np.int64))
        if meta is not None:
            dims = (meta["key_dim"], meta["horizon"], meta["action_dim"])
            capacity, counters, tasks = meta["capacity"], dict(meta["counters"]), dict(meta["tasks"])
            lost = meta["length"] - int(keep.size)
            counters["evicted"] = counters.get("evicted", 0) + lost
            counters["lost"] = counters.get("lost", 0) + lost
            generation = max([meta["generation"], *storage_generations(directory)]) + 1
            commit = int(meta.get("commit", 0)) + 1
        else:
            layout = report["layout"]
            dims = (layout["key_dim"], layout["horizon"], layout["action_dim"])
            capacity = layout.get("capacity")
            episodes = np.unique(arrays["episode"][keep]) if keep.size else np.zeros(0)
            counters = {"next_episode": int(episodes.max()) + 1 if episodes.size else 0,
                        "committed": int(episodes.size), "discarded": 0, "rejected": 0,
                        "written": int(keep.size), "evicted": 0, "lost": 0}
            tasks = {}
            generation = max(storage_generations(directory)) + 1
            commit = 1
        if capacity is not None and keep.size > capacity:
            counters["evicted"] += int(keep.size) - capacity
            keep = keep[keep.size - capacity:]
        fields = schema(*dims)
        max_size = max(1, capacity) if capacity is not None else max(1024, int(keep.size))
        path = storage_dir(directory, generation)
        layout = {"format_version": FORMAT_VERSION, "key_dim": dims[0], "horizon": dims[1],
                  "action_dim": dims[2], "capacity": capacity, "max_size": max_size,
                  "generation": generation}
        create_generation(path, fields, max_size, layout)
        new = map_generation(path, fields, max_size, writable=True)
        n = int(keep.size)
        for name in fields:
            if n:
                new[name][:n] = arrays[name][keep]
        flush(new)
        new_meta = {
            "format_version": FORMAT_VERSION, "key_dim": dims[0], "horizon": dims[1],
            "action_dim": dims[2], "capacity": capacity, "generation": generation,
            "max_size": max_size, "length": n, "rows": n,
            "writer": {"_cursor": n % max_size, "_write_count": n},
            "counters": counters, "tasks": tasks, "commit": commit,
            # the producers' last commits (exactly-once of SuccessMemory.append_episode)
            "sources": dict(meta.get("sources", {})) if meta is not None else {},
            "checksums": {"block_rows": BLOCK_ROWS, "blocks": block_checksums(new, n)},
        }
        atomic_write_json(directory / META, new_meta)
        remove_journal(directory)
        remove_stale(directory, generation)
        out.update(repaired=True, kept=n, lost=(report["recorded"] or n) - n if meta is not None else 0,
                   generation=generation)
        return out
    finally:
        if lock is not None:
            lock.release()
