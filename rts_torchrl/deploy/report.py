"""``rts report DIR``: one self-contained HTML page of a deployment or of ablation studies.

A deployment directory (``rts deploy``: ``results.json`` + ``episodes.csv``) gives the
summary table with its CIs, the cumulative-success plot, every episode's outcome in both
arms, the replayed (comparable) decision latency, the share of steered decisions and ``t0``
over the deployment, the similarity-gate calibrations and the guard's decisions, the
memory's growth and the videos
(``video.episodes=...``). An ablation directory (``rts ablate``: ``ablation_<name>.json``)
gives every study's and grid's table and plot. Plots are matplotlib PNGs inlined as data
URIs, the page is a Jinja2 template with inline CSS and no script; videos are relative links,
so the page opens from disk with no server and no network. Every number of the deployment
page is the value of ``results.json`` it names (``data-json="summary.rts.success_rate"``).
"""

from __future__ import annotations

import base64
import csv
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rts_torchrl.envs.episodes import EpisodeRecord

__all__ = ["REPORT_NAME", "ReportConfig", "write_report", "deploy_report_html",
           "ablate_report_html", "load_records", "json_value"]

#: the page ``rts deploy``, ``rts ablate`` and ``rts report`` write in their output directory
REPORT_NAME = "report.html"
_LABELS = {"base": "frozen base", "rts": "Retrieve-then-Steer"}


@dataclass
class ReportConfig:
    """``rts report DIR`` (or ``rts report dir=DIR``): writes ``DIR/report.html``.

    Attributes:
        dir: an ``rts deploy`` output directory (``results.json``) or an ``rts ablate`` one
            (``ablation_<name>.json``).
        out: the page to write. Defaults to ``DIR/report.html``.
    """

    dir: str = ""
    out: str | None = None

    def __post_init__(self) -> None:
        owner = "rts report"
        if not self.dir:
            raise ValueError(f"{owner}: pass the output directory of rts deploy or rts ablate, "
                             "e.g. rts report outputs/deploy.")
        path = Path(self.dir)
        if not path.is_dir():
            raise FileNotFoundError(f"{owner}: {self.dir} is not a directory; pass the out_dir of "
                                    "rts deploy or rts ablate.")
        if not (path / "results.json").is_file() and not any(path.glob("ablation_*.json")):
            raise FileNotFoundError(f"{owner}: {self.dir} holds no results.json (rts deploy) and "
                                    "no ablation_*.json (rts ablate); run one of them with "
                                    f"out_dir={self.dir} first.")
        if self.out is not None:
            from rts_torchrl.deploy.config import check_output_path

            check_output_path(owner, "out", self.out, kind="file")


def json_value(data: Any, path: str) -> Any:
    """The entry of nested JSON ``data`` at a dotted ``path`` (list items by index).

    Examples:
        >>> json_value({"summary": {"ci": [0.1, 0.9]}}, "summary.ci.1")
        0.9
    """
    for part in path.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]
    return data


def _png(plot: Callable[..., None], *args, **kwargs) -> str:
    """A plot function's PNG as a ``data:`` URI."""
    buf = io.BytesIO()
    plot(*args, buf, **kwargs)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _env(templates: str = "templates"):
    try:
        import jinja2
    except ImportError as err:  # pragma: no cover - jinja2 comes with torch
        raise ImportError("rts report renders with Jinja2: pip install -c constraints.txt "
                          "jinja2") from err
    return jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).with_name(templates)),
                              autoescape=True, undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True)


def _common(title: str, command: str, footer: str = "") -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("rts_torchrl")
    except PackageNotFoundError:  # pragma: no cover - run from a source tree
        v = "source"
    return {"title": title, "command": command, "version": v, "footer": footer}


def load_records(out_dir: str | Path, run_id: str) -> dict[str, list[EpisodeRecord]]:
    """The episodes of run ``run_id`` in ``out_dir/episodes.csv``, per arm, in file order.

    Raises:
        ValueError: the file has no row of ``run_id``.
    """
    records: dict[str, list[EpisodeRecord]] = {}
    with open(Path(out_dir) / "episodes.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            if row.get("run_id") != run_id:
                continue
            rec = EpisodeRecord.from_row(row)
            records.setdefault(rec.arm, []).append(rec)
    if not records:
        raise ValueError(f"rts report: {Path(out_dir) / 'episodes.csv'} has no row of run "
                         f"{run_id} (results.json's run_id); rerun rts deploy there.")
    return records


def _href(target: Path, page_dir: Path) -> str:
    return Path(os.path.relpath(target, page_dir)).as_posix()


def deploy_report_html(out_dir: str | Path, *, page_dir: str | Path | None = None) -> str:
    """The page of the deployment in ``out_dir`` (``results.json``, ``episodes.csv``); video
    links are relative to ``page_dir`` (default ``out_dir``)."""
    from markupsafe import Markup

    from rts_torchrl.deploy.config import ARMS
    from rts_torchrl.deploy.plots import (
        plot_cumulative_success,
        plot_episode_outcomes,
        plot_memory_growth,
        plot_steering,
    )

    out = Path(out_dir)
    page_dir = Path(page_dir) if page_dir is not None else out
    result = json.loads((out / "results.json").read_text())
    records = load_records(out, result["run_id"])
    cfg = result["config"]
    arms = [a for a in ARMS if a in records]
    title = f"rts deploy: {cfg['env']['task']}, shift {result['shift']}"

    def num(path: str, fmt: str = ".3f") -> Markup:
        try:
            value = json_value(result, path)
        except (KeyError, IndexError, TypeError):
            return Markup('<span class="note">n/a</span>')
        return Markup('<span class="num" data-json="{}">{}</span>').format(path, format(value, fmt))

    pairs: dict[tuple[int, int], dict[str, Any]] = {}
    for arm in arms:
        for r in records[arm]:
            pairs.setdefault((r.env, r.env_episode), {"env": r.env, "episode": r.env_episode,
                                                      **{a: None for a in arms}})[arm] = r
    rts = records.get("rts", [])
    plots = {
        "cumulative": _png(plot_cumulative_success, {a: records[a] for a in arms},
                           title=f"{cfg['env']['task']}, shift {result['shift']}"),
        "outcomes": _png(plot_episode_outcomes, {a: records[a] for a in arms}),
    }
    if rts:
        plots["steering"] = _png(plot_steering, rts)
        plots["memory"] = _png(plot_memory_growth, rts)
    videos = []
    for v in result.get("videos", []):
        v = dict(v)
        for arm in arms:
            if v.get(arm):
                v[arm] = {**v[arm], "href": _href(out / v[arm]["path"], page_dir)}
            else:
                v[arm] = None
        if v.get("side_by_side"):
            v["side_by_side_href"] = _href(out / v["side_by_side"], page_dir)
        videos.append(v)
    fps = None
    for info in result["arms"].values():
        for v in info.get("videos", []):
            fps = f"{v['fps']:g}"
    rts_info = result["arms"].get("rts", {})
    summary = result["summary"]
    latency = result.get("latency")
    # results.json written before the replayed latency: the arm means under other names, and
    # their ratio (then summary.latency_ratio) is the in-episode one
    arm_latency = {arm: f"summary.{arm}.in_episode_latency_ms"
                   if "in_episode_latency_ms" in summary.get(arm, {})
                   else f"summary.{arm}.latency_ms" for arm in arms}
    in_episode_ratio = ("summary.in_episode_latency_ratio" if "in_episode_latency_ratio" in summary
                        else "summary.latency_ratio" if latency is None and "latency_ratio" in summary
                        else None)
    context = {
        **_common(title, f"rts report {out}", "; videos are relative links: keep the page beside "
                  "its videos/ folder" if result.get("videos") else ""),
        "r": result, "cfg": cfg, "shift": result["shift"], "arms": arms, "labels": _LABELS,
        "paired": "paired" in result["summary"], "num": num, "plots": plots,
        "pairs": [pairs[k] for k in sorted(pairs)], "videos": videos, "fps": fps,
        "gate": rts_info.get("gate_history", []), "guard": rts_info.get("guard"),
        "memory": rts_info.get("memory"), "latency": latency, "arm_latency": arm_latency,
        "in_episode_ratio": in_episode_ratio,
        "config_json": json.dumps(cfg, indent=2),
    }
    return _env().get_template("deploy.html").render(**context)


def _markdown_table(text: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a markdown pipe table (the one format of the study tables)."""
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip().startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    body = [row for row in cells[1:] if not all(set(c) <= set("-: ") for c in row)]
    return cells[0], body


def ablate_report_html(out_dir: str | Path) -> str:
    """The page of every ``ablation_<name>.json`` in ``out_dir``: each study's table
    (:func:`~rts_torchrl.deploy.ablation.ablation_table`) and plot, each grid's table
    (:func:`~rts_torchrl.deploy.grid.grid_table`) and plot, the tables formatted exactly as
    in ``tables_<name>.md``."""
    from rts_torchrl.deploy.ablation import ablation_table
    from rts_torchrl.deploy.grid import grid_table, plot_grid
    from rts_torchrl.deploy.plots import plot_study

    out = Path(out_dir)
    sets = []
    for path in sorted(out.glob("ablation_*.json")):
        name = path.stem[len("ablation_"):]
        data = json.loads(path.read_text())
        tables = []
        for study, summary in data.get("summary", {}).items():
            header, rows = _markdown_table(ablation_table(study, summary))
            tables.append({"kind": "study", "name": study, "header": header, "rows": rows,
                           "plot": _png(plot_study, study, summary)})
        for grid, summary in data.get("grids", {}).items():
            header, rows = _markdown_table(grid_table(summary))
            tables.append({"kind": "grid", "name": grid, "header": header, "rows": rows,
                           "plot": _png(plot_grid, summary,
                                        title=f"{grid}: paired difference per setting")})
        command = None
        md = out / f"tables_{name}.md"
        if md.is_file():
            first = md.read_text().splitlines()[:1]
            if first and first[0].startswith("Command:"):
                command = first[0][len("Command:"):].strip().strip("`")
        sets.append({"name": name, "file": path.name, "seeds": data.get("seeds"),
                     "episodes": data.get("episodes"), "tables": tables, "command": command})
    context = {**_common(f"rts ablate: {out.name}", f"rts report {out}"), "sets": sets}
    return _env().get_template("ablate.html").render(**context)


def write_report(out_dir: str | Path, path: str | Path | None = None) -> Path:
    """Writes the report of ``out_dir`` (a deployment when it holds ``results.json``, else
    its ablation studies) to ``path`` (default ``out_dir/report.html``), atomically; returns
    the path.

    Raises:
        FileNotFoundError: ``out_dir`` holds neither.
    """
    from rts_torchrl._io import atomic_write_bytes

    out = Path(out_dir)
    path = Path(path) if path is not None else out / REPORT_NAME
    if (out / "results.json").is_file():
        html = deploy_report_html(out, page_dir=path.parent)
    elif any(out.glob("ablation_*.json")):
        html = ablate_report_html(out)
    else:
        raise FileNotFoundError(f"rts report: {out} holds no results.json (rts deploy) and no "
                                "ablation_*.json (rts ablate).")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, html.encode("utf-8"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)  # a page to share: readable like any file written here
    return path

