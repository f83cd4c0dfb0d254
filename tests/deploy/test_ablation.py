"""`rts ablate`: variants share cached runs, every one is paired with the base of its seed."""

import json

import pytest

from rts_torchrl.cli import load_config, main
from rts_torchrl.deploy.ablation import STUDIES, ablation_table, run_ablation, study_variants


def deploy_config():
    return load_config("deploy", ["env.max_steps=20", "episodes=2", "logger=", "memory=unverified"])


def test_ablation_runs_pairs_and_caches(tmp_path):
    out = tmp_path / "abl"
    variants = ["top-1 retrieval", "full RtS"]
    result = run_ablation(deploy_config(), ["component"], [5, 6], out_dir=out, variants=variants,
                          progress=False)
    summary = result["summary"]["component"]
    assert list(summary) == ["base", "top-1 retrieval", "full RtS"]
    for s in summary.values():
        assert s["pairs"] == 4 and set(s["success_per_seed"]) == {5, 6}
        # the paired difference of success indicators is the difference of the means
        base_mean = sum(summary["base"]["success_per_seed"].values()) / 2
        assert s["paired_difference"] == pytest.approx(s["success_mean"] - base_mean, abs=1e-6)
    # the unverified memory keeps every decision: 2 episodes x 2 decisions
    assert summary["full RtS"]["final_memory_size"] == 4
    runs = sorted(p.parent.name for p in out.glob("runs/*/seed5.json"))
    assert len(runs) == 3 and sum(r.startswith("base-") for r in runs) == 1
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*.json")}
    # the same settings in another study (t0: "adaptive t0" == component "full RtS") reuse
    # the cached run: nothing is re-run
    again = run_ablation(deploy_config(), ["t0"], [5, 6], out_dir=out, variants=["adaptive t0"],
                         progress=False)
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*.json")} == stamps
    assert again["summary"]["t0"]["adaptive t0"] == summary["full RtS"]
    table = ablation_table("component", summary)
    assert table.count("\n") == 4 and "| full RtS | " in table and "(2 seeds)" in table
    # latency: each RtS run's replayed paired ratio (both seeds), the base itself exactly 1;
    # the in-episode ratio of arms run apart is kept beside it, under its own name
    assert summary["full RtS"]["latency_seeds"] == 2 and summary["full RtS"]["latency_ratio"] > 0
    assert summary["base"]["latency_ratio"] == 1.0 and "in_episode_latency_ratio" in summary["base"]
    # runs cached before the replayed latency (no "latency" in their info) still load
    for path in out.glob("runs/rts-*/*.json"):
        data = json.loads(path.read_text())
        assert data["info"].pop("latency")["calls"]["rts"] > 0
        path.write_text(json.dumps(data))
    old = run_ablation(deploy_config(), ["component"], [5, 6], out_dir=out, variants=variants,
                       progress=False, cached_only=True)["summary"]["component"]["full RtS"]
    assert old["latency_ratio"] is None and old["latency_seeds"] == 0
    assert old["paired_difference"] == summary["full RtS"]["paired_difference"]
    assert old["in_episode_latency_ratio"] == summary["full RtS"]["in_episode_latency_ratio"]


def test_cli_writes_tables_and_rejects_unknown_names(tmp_path, capsys):
    out = tmp_path / "abl"
    main(["ablate", "study=[component]", 'variant=["full RtS"]', "seeds=[5]", "episodes=1",
          f"out_dir={out}", "env.max_steps=10", "logger="])
    assert "### component" in (out / "tables_component.md").read_text()
    assert (out / "plot_component_component.png").stat().st_size > 1000
    # tables from the cache alone: nothing runs, the cached variant is reported
    main(["ablate", "study=[component]", "seeds=[5,7]", "episodes=1", f"out_dir={out}",
          "cached_only=true", "name=cached", "env.max_steps=10", "logger="])
    cached = json.loads((out / "ablation_cached.json").read_text())["summary"]["component"]
    assert set(cached) == {"base", "full RtS"} and cached["full RtS"]["pairs"] == 1
    assert json.loads((out / "ablation_component.json").read_text())["seeds"] == [5]
    with pytest.raises(SystemExit, match="valid studies"):
        main(["ablate", "study=[everything]", f"out_dir={out}"])
    with pytest.raises(ValueError, match="valid studies"):
        study_variants("nope")
    assert {"component", "memory", "t0", "capacity", "sensitivity"} <= set(STUDIES)


def test_run_ids_ignore_videos_and_the_report_so_cached_runs_stay_valid():
    from rts_torchrl.deploy.ablation import _run_id
    from rts_torchrl.deploy.config import DeployConfig

    plain = DeployConfig(episodes=4)
    for other in (DeployConfig(episodes=4, report=False),
                  DeployConfig(episodes=4, video={"episodes": [0, -1], "camera": "top"})):
        for arm in ("base", "rts"):
            assert _run_id(other, arm) == _run_id(plain, arm)
    assert _run_id(DeployConfig(episodes=5), "rts") != _run_id(plain, "rts")
    # settings added later (rts.agreement_filter, latency.*) keep the ids runs were cached
    # under at their defaults: these are the ids of before either existed
    assert (_run_id(plain, "rts"), _run_id(plain, "base")) == ("rts-2e03fd98c467",
                                                               "base-a2496f68dd6f")
    off = DeployConfig(episodes=4, latency={"decisions": 0})
    assert _run_id(off, "rts") != _run_id(plain, "rts") and _run_id(off, "base") == _run_id(plain, "base")
