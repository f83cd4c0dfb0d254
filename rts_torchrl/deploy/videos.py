"""Side-by-side videos of a deployment: the frozen base and RtS from the same initial state.

Each arm's :class:`~rts_torchrl.envs.EpisodeVideo` writes ``{arm}_env{b}_ep{k:04d}.mp4`` and
its sidecar (per-decision ``t0`` and whether the decision was steered); :func:`side_by_side`
puts the two arms of one pairing index next to each other, with a caption strip above each
half: the RtS strip shows the ``t0`` of the decision in force and is green while that
decision was steered (grey for the base sampler); when an arm's episode has ended its last
frame is held under "done: success" (blue) or "done: failed" (red).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["side_by_side", "side_by_side_path", "pair_videos", "CAPTION_COLORS"]

#: caption strip colours (RGB): a steered decision, the base sampler, an ended episode
CAPTION_COLORS = {"steered": (30, 130, 70), "unsteered": (70, 70, 70),
                  "success": (40, 80, 170), "failed": (170, 40, 40)}
_GAP = 4  # pixels between the halves


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def _load(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    from rts_torchrl.envs import read_mp4

    frames, _ = read_mp4(path)
    meta = json.loads(path.with_suffix(".json").read_text())
    return frames.permute(0, 2, 3, 1).numpy(), meta


def _decision_at(meta: Mapping[str, Any], frame: int) -> dict[str, Any] | None:
    """The decision in force at ``frame`` (the last one that started at or before it)."""
    current = None
    for d in meta["decisions"]:
        if d["frame"] <= frame:
            current = d
        else:
            break
    return current


def _caption(arm: str, meta: Mapping[str, Any], frame: int) -> tuple[str, tuple[int, int, int]]:
    if frame >= meta["frames"] - 1 and frame > 0:  # the final state, held past the end
        ok = bool(meta["success"])
        return (f"done: {'success' if ok else 'failed'} ({meta['control_steps']} steps)",
                CAPTION_COLORS["success" if ok else "failed"])
    if arm == "base":
        return "frozen base", CAPTION_COLORS["unsteered"]
    d = _decision_at(meta, frame)
    if d is None:
        return "RtS", CAPTION_COLORS["unsteered"]
    explore = " explore" if meta.get("guard_steered") is False else ""
    if d["steered"]:
        return f"RtS t0={d['t0']:.2f} steered", CAPTION_COLORS["steered"]
    return f"RtS t0={d['t0']:.2f}{explore}", CAPTION_COLORS["unsteered"]


def side_by_side(base: str | Path, rts: str | Path, out: str | Path) -> Path:
    """Writes ``out``: the base video (left) and the RtS video (right) of one initial state.

    Both inputs are :class:`~rts_torchrl.envs.EpisodeVideo` files (each with its ``.json``
    sidecar) of the same size and frame rate. The result has ``max`` of their frame counts
    (the shorter episode holds its last frame), is ``2 W + 4`` wide and ``H + bar`` high, the
    caption strip (``bar = max(14, 2 round(H / 20))`` rows) above each half as described in the module docstring.

    Raises:
        ValueError: the two videos differ in size or frame rate.
    """
    from PIL import Image, ImageDraw

    from rts_torchrl.envs import Mp4Writer

    (fb, mb), (fr, mr) = _load(Path(base)), _load(Path(rts))
    if fb.shape[1:] != fr.shape[1:] or mb["fps"] != mr["fps"]:
        raise ValueError(f"side_by_side: {Path(base).name} ({fb.shape[1:3]}, {mb['fps']} fps) and "
                         f"{Path(rts).name} ({fr.shape[1:3]}, {mr['fps']} fps) must have one size "
                         "and frame rate.")
    h, w = fb.shape[1:3]
    bar = max(14, 2 * round(h / 20))  # 24 rows for 240-row frames
    font = _font(bar - 4)
    with Mp4Writer(out, fps=mb["fps"]) as writer:
        for i in range(max(len(fb), len(fr))):
            canvas = Image.new("RGB", (2 * w + _GAP, h + bar), (255, 255, 255))
            draw = ImageDraw.Draw(canvas)
            for x0, arm, frames, meta in ((0, "base", fb, mb), (w + _GAP, "rts", fr, mr)):
                canvas.paste(Image.fromarray(frames[min(i, len(frames) - 1)]), (x0, bar))
                text, color = _caption(arm, meta, i)
                draw.rectangle([x0, 0, x0 + w - 1, bar - 1], fill=color)
                draw.text((x0 + 3, 1), text, fill=(255, 255, 255), font=font)
            writer.write(np.asarray(canvas))
    return Path(out)


def pair_videos(infos: Mapping[str, Mapping[str, Any]], video_dir: str | Path, *,
                relative_to: str | Path, compose: bool = True) -> list[dict[str, Any]]:
    """The recorded episodes of a deployment, one entry per ``(env, episode)``: each arm's
    video (paths relative to ``relative_to``, the report's directory), its outcome, and the
    side-by-side video when both arms recorded it (written here by :func:`side_by_side` when
    ``compose``)."""
    video_dir, root = Path(video_dir), Path(relative_to)
    pairs: dict[tuple[int, int], dict[str, Any]] = {}
    for arm, info in infos.items():
        for v in info.get("videos", []):
            entry = pairs.setdefault((v["env"], v["episode"]), {"env": v["env"],
                                                                 "episode": v["episode"]})
            entry[arm] = {"path": (video_dir / v["path"]).relative_to(root).as_posix(),
                          "success": v["success"], "frames": v["frames"],
                          "control_steps": v["control_steps"]}
    for (b, k), entry in sorted(pairs.items()):
        if compose and "base" in entry and "rts" in entry:
            path = side_by_side_path(video_dir, b, k)
            side_by_side(root / entry["base"]["path"], root / entry["rts"]["path"], path)
            entry["side_by_side"] = path.relative_to(root).as_posix()
    return [pairs[key] for key in sorted(pairs)]


def side_by_side_path(video_dir: str | Path, env: int, episode: int) -> Path:
    """Where :func:`pair_videos` writes the side-by-side video of ``(env, episode)``."""
    return Path(video_dir) / f"side_by_side_env{env}_ep{episode:04d}.mp4"
