"""The shifts grid: base vs RtS paired per point, cached by settings hash, one table."""

import json

import pytest

from rts_torchrl.cli import load_config, main
from rts_torchrl.deploy.ablation import _run_id
from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.deploy.grid import GRIDS, grid_table, run_grid

POINTS = ["none", "layout 0.1 (region 1)"]


def deploy_config():
    return load_config("deploy", ["env.max_steps=20", "episodes=2", "logger=", "memory=unverified"])


def test_grid_covers_the_issue_settings():
    names = [n for n, _ in GRIDS["shifts"]]
    assert names[0] == "none" and "lighting 0.1" in names and "camera 0.05" in names
    for m in (0.1, 0.2, 0.3, 0.5):
        assert f"layout {m} (region 0)" in names and f"layout {m} (region 1)" in names
    assert len(names) == 11


def test_grid_pairs_arms_per_point_and_caches(tmp_path):
    out = tmp_path / "grid"
    res = run_grid(deploy_config(), "shifts", [5, 6], out_dir=out, points=POINTS, progress=False)
    summary = res["summary"]
    assert list(summary) == POINTS
    for s in summary.values():
        assert s["pairs"] == 4 and s["same_initial_states"]
        assert set(s["base_per_seed"]) == {5, 6} and set(s["last_half_difference"]) == {5, 6}
        base = sum(s["base_per_seed"].values()) / 2
        rts = sum(s["rts_per_seed"].values()) / 2
        assert s["paired_difference"] == pytest.approx(rts - base, abs=1e-6)
        assert s["judged"] == (s["base_mean"] >= 0.10)
    # 2 points x 2 arms, each cached once per seed
    runs = sorted(p.parent.name for p in out.glob("runs/*/seed5.json"))
    assert len(runs) == 4 and sum(r.startswith("base-") for r in runs) == 2
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*.json")}
    again = run_grid(deploy_config(), "shifts", [5, 6], out_dir=out, points=POINTS, progress=False)
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*.json")} == stamps
    assert again["summary"] == summary
    table = grid_table(summary)
    assert table.count("\n") == 3 and "| none |" in table


def test_base_runs_do_not_depend_on_the_rts_settings():
    a = DeployConfig.from_dict({"rts": {"k": 5}, "guard": {"explore": 0.3}})
    b = DeployConfig()
    assert _run_id(a, "base") == _run_id(b, "base")
    assert _run_id(a, "rts") != _run_id(b, "rts")


def test_rts_ablate_runs_the_grid_and_writes_its_table(tmp_path):
    out = tmp_path / "abl"
    main(["ablate", "study=[shifts]", 'variant=["none"]', "seeds=[5]", "episodes=1",
          f"out_dir={out}", "env.max_steps=10", "logger="])
    text = (out / "tables_shifts.md").read_text()
    assert "### shifts" in text and "| none |" in text
    saved = json.loads((out / "ablation_shifts.json").read_text())
    assert saved["grids"]["shifts"]["none"]["pairs"] == 1
    assert (out / "plot_shifts_shifts.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="unknown variants"):
        main(["ablate", "study=[shifts]", 'variant=["fog"]', f"out_dir={out}"])
