"""Shared helpers for the benchmark scripts: timing, tables, machine info, report file.

Every benchmark owns one section of ``docs/benchmarks.md``, delimited by
``<!-- begin:{slug} -->`` / ``<!-- end:{slug} -->`` markers; :func:`write_section`
replaces that section in place (or appends it), leaving the others untouched.
"""

from __future__ import annotations

import contextlib
import os
import platform
import re
import shlex
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REPORT = "docs/benchmarks.md"
Key = TypeVar("Key")

_HEADER = """# Benchmarks

Every table below is produced by the command named in its section, run from the
repository root; re-running that command replaces the section in place. Timings
are wall-clock medians (`time.perf_counter`) on the machine named in the section,
which may be shared with other work: read them as orders of magnitude and ratios
measured in the same run, not as absolute guarantees.
"""


@dataclass(frozen=True)
class Timing:
    """Summary of repeated wall-clock measurements, in milliseconds."""

    median: float
    q1: float
    q3: float
    min: float
    max: float
    repeats: int

    @property
    def iqr(self) -> float:
        return self.q3 - self.q1


def _summarize(times: Sequence[float]) -> Timing:
    if len(times) >= 2:
        q1, _, q3 = statistics.quantiles(times, n=4, method="inclusive")
    else:
        q1 = q3 = times[0]
    return Timing(
        median=statistics.median(times),
        q1=q1,
        q3=q3,
        min=min(times),
        max=max(times),
        repeats=len(times),
    )


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def timeit(
    fn: Callable[[], object],
    *,
    repeats: int,
    warmup: int = 3,
    max_time_s: float | None = None,
    min_repeats: int = 5,
) -> Timing:
    """Call ``fn()`` ``warmup`` times untimed, then ``repeats`` times, each timed alone.

    With ``max_time_s``, fewer calls are made for slow functions: about
    ``max_time_s / (time of one warm-up call)``, but at least ``min_repeats``.
    Returns the median, quartiles, min and max of the per-call times in ms.
    """
    return timeit_interleaved(
        {None: fn},
        repeats=repeats,
        warmup=warmup,
        rounds=1,
        settle=0,
        max_time_s=max_time_s,
        min_repeats=min_repeats,
    )[None]


def timeit_interleaved(
    cases: Mapping[Key, Callable[[], object]],
    *,
    repeats: int | Mapping[Key, int],
    warmup: int = 3,
    rounds: int = 10,
    settle: int = 1,
    max_time_s: float | None = None,
    min_repeats: int = 5,
) -> dict[Key, Timing]:
    """Time several callables in interleaved rounds, each call timed alone.

    On a shared machine, load from other processes comes in bursts; interleaving
    spreads those bursts over every case alike. Each case is first called ``warmup``
    times untimed. Its ``repeats`` timed calls (one count for all cases, or one per
    case) are then split into ``rounds`` blocks, run case after case; each block
    starts with ``settle`` untimed calls, so that a case does not pay for switching
    from the previous one (e.g. another library's OpenMP threads still spinning).

    With ``max_time_s``, each case gets about ``max_time_s / len(cases)`` seconds of
    timed calls: its count is lowered to that budget over the time of its last warm-up
    call, but not below ``min_repeats``.
    """
    counts = {key: repeats[key] if isinstance(repeats, Mapping) else repeats for key in cases}
    if any(c < 1 for c in counts.values()) or rounds < 1:
        raise ValueError(f"timeit_interleaved: need repeats >= 1 and rounds >= 1, got {counts}.")
    for key, fn in cases.items():
        elapsed = 0.0
        for _ in range(warmup):
            elapsed = _timed(fn)
        if max_time_s is not None and elapsed > 0:
            budget = max_time_s / len(cases)
            counts[key] = min(counts[key], max(min_repeats, int(budget / elapsed)))
    times: dict[Key, list[float]] = {key: [] for key in cases}
    for r in range(rounds):
        for key, fn in cases.items():
            block = (r + 1) * counts[key] // rounds - r * counts[key] // rounds
            if block == 0:
                continue
            for _ in range(settle):
                fn()
            for _ in range(block):
                times[key].append(_timed(fn) * 1e3)
    return {key: _summarize(t) for key, t in times.items()}


@contextlib.contextmanager
def torch_path(module: object, fused: str) -> Iterator[None]:
    """Inside the block, ``module.<fused>`` (a kernel wrapper that returns ``None`` where it
    does not take the input) declines every call, so its caller runs its torch path: for
    timing or deploying the path a kernel replaced, in the same process."""
    kernel = getattr(module, fused)
    setattr(module, fused, lambda *args, **kwargs: None)
    try:
        yield
    finally:
        setattr(module, fused, kernel)


def machine_info() -> str:
    """One line: CPU model, cores, last-level cache, memory, Python, load, torch and threads."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    mem = f", {int(line.split()[1]) / 2**20:.0f} GiB RAM"
                    break
    except (OSError, ValueError, IndexError):
        pass
    cache = ""
    try:
        index = Path("/sys/devices/system/cpu/cpu0/cache")
        levels = sorted(index.glob("index*"), key=lambda p: int((p / "level").read_text()))
        if levels:
            last = levels[-1]
            size = (last / "size").read_text().strip()
            if size.endswith("K") and int(size[:-1]) % 1024 == 0:
                size = f"{int(size[:-1]) // 1024} MiB"
            cache = f", L{(last / 'level').read_text().strip()} {size}"
    except (OSError, ValueError):
        pass
    parts = [
        f"{cpu}, nproc={os.cpu_count()}{cache}{mem}",
        f"Python {platform.python_version()}",
    ]
    try:
        parts.append(f"1-min load average {os.getloadavg()[0]:.2f} at start")
    except OSError:
        pass
    try:
        import torch

        parts.append(f"torch {torch.__version__} ({torch.get_num_threads()} threads)")
    except ImportError:
        pass
    return "; ".join(parts)


def format_table(
    headers: Sequence[str], rows: Sequence[Sequence[object]], *, markdown: bool = False
) -> str:
    """Render rows as aligned plain text, or as a GitHub markdown table.

    Cells are ``str()``-ed; columns whose non-empty cells all look numeric are
    right-aligned.
    """
    cells = [[str(c) for c in row] for row in rows]
    heads = [str(h) for h in headers]
    ncol = len(heads)
    if any(len(row) != ncol for row in cells):
        raise ValueError("format_table: every row needs one cell per header.")
    # A markdown delimiter cell needs a hyphen beside its colon: 3 characters at least.
    least = 3 if markdown else 1
    widths = [max([least, len(heads[c])] + [len(row[c]) for row in cells]) for c in range(ncol)]
    number = re.compile(r"[-+]?[\d.,]+(e[-+]?\d+)?\s*[a-zA-Z%/]*")
    numeric = []
    for c in range(ncol):
        filled = [row[c] for row in cells if row[c]]
        numeric.append(bool(filled) and all(number.fullmatch(v) for v in filled))

    def fmt(row: Sequence[str]) -> list[str]:
        return [
            row[c].rjust(widths[c]) if numeric[c] else row[c].ljust(widths[c]) for c in range(ncol)
        ]

    if markdown:
        rule = [
            ("-" * (widths[c] - 1) + ":") if numeric[c] else "-" * widths[c] for c in range(ncol)
        ]
        lines = [fmt(heads), rule] + [fmt(row) for row in cells]
        return "\n".join("| " + " | ".join(line) + " |" for line in lines)
    lines = [fmt(heads), ["-" * w for w in widths]] + [fmt(row) for row in cells]
    return "\n".join("  ".join(line).rstrip() for line in lines)


def print_table(
    headers: Sequence[str], rows: Sequence[Sequence[object]], *, markdown: bool = False
) -> None:
    """Print :func:`format_table` to stdout."""
    print(format_table(headers, rows, markdown=markdown))
    sys.stdout.flush()


def slugify(title: str) -> str:
    """``"Pairwise DTW"`` -> ``"pairwise-dtw"``."""
    slug = re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")
    if not slug:
        raise ValueError(f"slugify: title {title!r} has no usable characters.")
    return slug


def write_section(title: str, markdown: str, path: str | Path = DEFAULT_REPORT) -> Path:
    """Create or replace the ``## {title}`` section of the report file.

    The section lives between ``<!-- begin:{slug} -->`` and ``<!-- end:{slug} -->``;
    if those markers are absent, the section is appended. A relative ``path`` is
    taken from the repository root. Returns the path written.
    """
    path = Path(path)
    if not path.is_absolute():
        path = REPO_ROOT / path
    slug = slugify(title)
    begin, end = f"<!-- begin:{slug} -->", f"<!-- end:{slug} -->"
    block = f"{begin}\n## {title}\n\n{markdown.strip()}\n{end}"
    text = path.read_text() if path.exists() else _HEADER
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text, count=1)
    else:
        text = text.rstrip("\n") + "\n\n" + block
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text.rstrip("\n") + "\n")
    return path


def command_line() -> str:
    """The command that launched this script, as ``python <script> <args>`` (arguments
    quoted for a shell where they need it)."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(REPO_ROOT)
    except ValueError:
        pass
    return shlex.join(["python", str(script), *sys.argv[1:]])
