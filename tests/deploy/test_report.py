"""`rts deploy` videos (MP4, base | RtS side by side) and `rts report` pages, opened in a real
headless Chromium (tests/_browser.py; the README's test command installs Debian's package)."""

import json
import os
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest
import torch

from rts_torchrl.cli import main
from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.deploy.deployment import run_deployment
from rts_torchrl.deploy.report import REPORT_NAME, json_value, load_records, write_report
from rts_torchrl.deploy.videos import CAPTION_COLORS
from rts_torchrl.envs import read_mp4
from tests._browser import Browser, find_chromium

H, W = 48, 64
BAR = 14  # caption strip of a 48-row video (side_by_side: max(14, 2 round(H / 20)))
#: two short episodes per arm; the paper's pipeline with a fixed open gate, so that the second
#: RtS episode is steered from the first one's (unverified) entries
TINY = {"episodes": 2, "env": {"max_steps": 20}, "progress": False, "logger": "",
        "memory": {"verify": False, "truncate": False}, "guard": {"enabled": False},
        "rts": {"confidence": "paper", "gamma_sim": -1.0, "policy_agreement": False},
        "video": {"episodes": [0, -1], "size": [H, W], "camera": "top"}}


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy") / "out"
    result = run_deployment(DeployConfig.from_dict({**TINY, "out_dir": str(out)}))
    return out, result


def _needs_chromium():
    exe, why = find_chromium()
    if exe is None:
        pytest.skip(why)
    return exe


def _strip_colour(frame: torch.Tensor, x0: int) -> torch.Tensor:
    """The median colour of the caption strip's bottom row (below the text) of one half."""
    return frame[:, BAR - 1, x0 + 1: x0 + W - 1].float().median(dim=1).values


def _close(colour: torch.Tensor, rgb) -> bool:
    return bool((colour - torch.tensor(rgb, dtype=torch.float32)).abs().max() < 30)


def test_deploy_writes_control_rate_mp4s_of_the_episodes_asked_for(deployment):
    out, result = deployment
    records = result["records"]
    videos = result["videos"]
    assert [(v["env"], v["episode"]) for v in videos] == [(0, 0), (0, 1)]  # [0, -1] of 2
    for v in videos:
        for arm in ("base", "rts"):
            rec = next(r for r in records[arm] if r.env_episode == v["episode"])
            frames, fps = read_mp4(out / v[arm]["path"])
            # the initial frame + one per control step, at the control rate (50 Hz)
            assert frames.shape == (rec.control_steps + 1, 3, H, W) and fps == 50.0
            assert v[arm]["frames"] == rec.control_steps + 1 and v[arm]["success"] == rec.success
            side = json.loads((out / v[arm]["path"]).with_suffix(".json").read_text())
            # the sidecar's decisions are the episode's: same mean t0, same steered share
            t0 = [d["t0"] for d in side["decisions"]]
            assert len(t0) == rec.decisions
            assert sum(t0) / len(t0) == pytest.approx(rec.mean_t0, abs=1e-6)
            steered = [d["steered"] for d in side["decisions"]]
            assert sum(steered) / len(steered) == pytest.approx(rec.prior_fraction)
    # the base arm never steers; the second RtS episode is steered from the first one's entries
    assert records["base"][1].prior_fraction == 0 and records["rts"][1].prior_fraction == 1.0
    assert records["rts"][1].mean_t0 < 1.0


def test_side_by_side_video_burns_the_decision_into_the_rts_half(deployment):
    out, result = deployment
    for v in result["videos"]:
        frames, fps = read_mp4(out / v["side_by_side"])
        longest = max(v["base"]["frames"], v["rts"]["frames"])
        assert frames.shape == (longest, 3, H + BAR, 2 * W + 4) and fps == 50.0
        rts = json.loads((out / v["rts"]["path"]).with_suffix(".json").read_text())
        for i in range(longest - 1):  # the final frame shows the outcome instead
            decision = [d for d in rts["decisions"] if d["frame"] <= i][-1]
            want = CAPTION_COLORS["steered" if decision["steered"] else "unsteered"]
            assert _close(_strip_colour(frames[i], W + 4), want), (v["episode"], i)
            assert _close(_strip_colour(frames[i], 0), CAPTION_COLORS["unsteered"])
        done = CAPTION_COLORS["success" if v["rts"]["success"] else "failed"]
        assert _close(_strip_colour(frames[-1], W + 4), done)
        # below the strips: the two arms' own frames, side by side
        base = read_mp4(out / v["base"]["path"])[0]
        left = frames[0, :, BAR:, :W].float()
        assert (left - base[0].float()).abs().mean() < 8
    steered = json.loads((out / result["videos"][1]["rts"]["path"]).with_suffix(".json").read_text())
    assert any(d["steered"] for d in steered["decisions"])  # the green strip was exercised


def test_report_renders_in_a_real_browser_with_the_numbers_of_results_json(deployment, tmp_path):
    exe = _needs_chromium()
    out, _ = deployment
    page = out / REPORT_NAME
    results = json.loads((out / "results.json").read_text())
    assert page.is_file() and results["run_id"] in page.read_text()
    with Browser(exe, width=1200, height=900) as browser:
        browser.open(page.as_uri())
        browser.wait_for("[...document.querySelectorAll('video')].every(v => v.readyState >= 2)")
        shot = browser.screenshot(tmp_path / "report.png")
        images = browser.evaluate(
            "[...document.images].map(i => ({src: i.src.slice(0, 22), ok: i.complete, "
            "w: i.naturalWidth, h: i.naturalHeight}))")
        videos = browser.evaluate(
            "[...document.querySelectorAll('video')].map(v => ({src: v.currentSrc, "
            "w: v.videoWidth, h: v.videoHeight, d: v.duration, ready: v.readyState}))")
        links = browser.evaluate("[...document.querySelectorAll('a[href]')].map(a => a.href)")
        numbers = browser.evaluate(
            "[...document.querySelectorAll('[data-json]')].map(e => [e.dataset.json, e.textContent])")
        text = browser.evaluate("document.body.innerText")
    from PIL import Image

    with Image.open(shot) as im:
        assert im.width > 1100 and im.height > 1500  # the whole page, not the 900-px viewport
        assert len(set(im.convert("L").resize((60, 120)).tobytes())) > 20  # not a blank page
    # every image is an inline PNG that the browser decoded: no broken image
    assert len(images) == 4 and all(i["ok"] and i["w"] > 100 and i["h"] > 100 for i in images)
    assert all(i["src"] == "data:image/png;base64," for i in images)
    # the video elements point at the side-by-side MP4s, which exist and which Chromium decodes
    expected = {str((out / v["side_by_side"]).resolve()) for v in results["videos"]}
    assert {unquote(urlparse(v["src"]).path) for v in videos} == expected
    assert all(Path(p).is_file() for p in expected)
    assert all(v["w"] == 2 * W + 4 and v["h"] == H + BAR and v["d"] > 0 for v in videos)
    # ... and the links to each arm's video point at existing files
    arm_videos = [unquote(urlparse(a).path) for a in links if a.endswith(".mp4")]
    assert len(arm_videos) == 4 and all(Path(p).is_file() for p in arm_videos)
    # every number on the page is the value of results.json it names
    assert len(numbers) >= 25
    for path, shown in numbers:
        value = json_value(results, path)
        decimals = len(shown.split(".")[1]) if "." in shown else 0
        assert float(shown) == pytest.approx(value, abs=0.5 * 10 ** -decimals + 1e-9), path
    paths = {p for p, _ in numbers}
    assert {"summary.rts.success_rate", "summary.paired.difference", "summary.paired.ci.0",
            "arms.rts.memory.size"} <= paths
    assert "No videos" not in text and "Retrieve-then-Steer" in text


def test_rts_report_rebuilds_the_page_elsewhere_with_working_links(deployment, tmp_path, capsys):
    out, result = deployment
    main(["report", str(out)])  # the positional form
    assert f"wrote {out / REPORT_NAME}" in capsys.readouterr().out
    elsewhere = tmp_path / "pages" / "r.html"
    main(["report", f"dir={out}", f"out={elsewhere}"])
    html = elsewhere.read_text()
    for v in result["videos"]:
        href = Path(os.path.relpath(out / v["side_by_side"], elsewhere.parent)).as_posix()
        assert f'src="{href}"' in html and href.startswith("../")
    # the page reads the episodes of its run from episodes.csv
    recs = load_records(out, result["run_id"])
    assert [len(recs[a]) for a in ("base", "rts")] == [2, 2]
    assert [r.row() for r in recs["rts"]] == [r.row() for r in result["records"]["rts"]]


def test_rts_report_refuses_a_directory_without_results(tmp_path):
    with pytest.raises(SystemExit, match="holds no results.json"):
        main(["report", str(tmp_path)])
    with pytest.raises(SystemExit, match="not a directory"):
        main(["report", str(tmp_path / "nowhere")])
    with pytest.raises(FileNotFoundError, match="holds no results.json"):
        write_report(tmp_path)


def test_ablate_writes_one_page_of_its_tables_and_plots(tmp_path):
    out = tmp_path / "abl"
    main(["ablate", "study=[component]", 'variant=["full RtS"]', "seeds=[5]", "episodes=1",
          f"out_dir={out}", "env.max_steps=10", "logger=", "progress=false"])
    page = out / REPORT_NAME
    data = json.loads((out / "ablation_component.json").read_text())
    summary = data["summary"]["component"]
    assert page.is_file()
    exe = _needs_chromium()
    with Browser(exe, width=1100, height=800) as browser:
        browser.open(page.as_uri())
        images = browser.evaluate("[...document.images].map(i => i.complete && i.naturalWidth)")
        rows = browser.evaluate(
            "[...document.querySelectorAll('table.study tr')].map(r => [...r.cells].map(c => c.textContent))")
        browser.screenshot(tmp_path / "ablate.png")
    assert len(images) == 1 and images[0] > 100
    header, *body = rows
    assert header[0] == "variant" and [r[0] for r in body] == list(summary)
    for row in body:
        s = summary[row[0]]
        lo, hi = s["paired_ci"]
        assert row[1].startswith(f"{s['success_mean']:.3f} ± {s['success_std']:.3f}")
        assert row[2] == f"{s['paired_difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] (n={s['pairs']})"
        assert row[5] == f"{s['final_memory_size']:.0f}"
