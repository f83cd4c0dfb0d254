"""One schema per command: dataclasses validated on construction, Hydra overrides, one-line errors."""

from dataclasses import asdict

import pytest

from rts_torchrl.cli import build_config, load_config, main
from rts_torchrl.deploy.config import (
    AblateConfig,
    DeployConfig,
    EnvConfig,
    EvaluateConfig,
    MemoryConfig,
    RtSConfig,
)


def test_yaml_holds_no_second_copy_of_the_defaults():
    # the composed default config is the dataclass's defaults, group by group
    # (checkpoint: None there, the task's shipped policy once built)
    assert load_config("deploy", []) == {**asdict(DeployConfig()), "checkpoint": None}
    cfg = build_config("deploy", [])
    assert isinstance(cfg, DeployConfig) and isinstance(cfg.memory, MemoryConfig)
    assert cfg == DeployConfig()
    abl = build_config("ablate", ["study=[component]", "seeds=[5,6]"])
    assert isinstance(abl, AblateConfig) and abl.study == ["component"] and abl.seeds == [5, 6]
    assert abl.episodes == 40 and abl.deploy_config()["episodes"] == 40


def test_a_command_without_checkpoint_runs_the_tasks_shipped_policy():
    assert DeployConfig().checkpoint == "checkpoints/transfer_cube_ee_flow.pt"
    assert build_config("deploy", ["env.task=insertion"]).checkpoint == "checkpoints/insertion_ee_flow.pt"
    assert EvaluateConfig(env={"task": "insertion"}).checkpoint == "checkpoints/insertion_ee_flow.pt"
    with pytest.raises(ValueError, match="in action mode 'joint'"):
        DeployConfig(env={"action_mode": "joint"})
    # another task's policy is refused before anything runs, naming the task's own
    with pytest.raises(ValueError, match=r"trained for \['pick up the red cube.*checkpoint=checkpoints/insertion_ee_flow.pt"):
        EvaluateConfig(env={"task": "insertion"}, checkpoint="checkpoints/transfer_cube_ee_flow.pt")


def test_groups_and_overrides_compose_onto_the_schema():
    cfg = build_config("deploy", ["sampler=output_interpolation", "sampler.lam=0.3",
                                  "memory=unverified", "env.shift={layout:0.1}", "rts.k=5"])
    assert cfg.sampler == {"name": "output_interpolation", "lam": 0.3}
    assert (cfg.memory.verify, cfg.memory.truncate, cfg.memory.estimator) == (False, False, "stage")
    assert cfg.env.resolved_shift() == {"layout": 0.1} and cfg.rts.k == 5
    assert build_config("deploy", ["env.shift=none"]).env.resolved_shift() is None
    toy = build_config("toy", ["sampler=output_interpolation", "sampler.lam=0.25"])
    assert toy.sampler == {"name": "output_interpolation", "lam": 0.25}  # rts toy keeps them


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: DeployConfig(episodes=0), "episodes must be >= 1, got 0"),
        (lambda: DeployConfig(execute=0), "execute must be >= 1"),
        (lambda: DeployConfig(arms=["base", "oracle"]), "arms must be"),
        (lambda: DeployConfig(sampler={"name": "bogus"}), "valid samplers"),
        (lambda: DeployConfig(logger="stdout"), "logger must be one of"),
        (lambda: RtSConfig(k=0), "k must be >= 1"),
        (lambda: RtSConfig(fixed_t0=1.5), r"fixed_t0 must be in \[0.0, 1.0\]"),
        (lambda: RtSConfig(tau=0.0), "tau must be > 0"),
        (lambda: MemoryConfig(eta=2), r"eta must be in \[0.0, 1.0\]"),
        (lambda: MemoryConfig(estimator="magic"), "valid"),
        (lambda: MemoryConfig(estimator="critic"), "needs memory.critic"),
        (lambda: MemoryConfig(float16_search="yes"), "float16_search must be true or false"),
        (lambda: EnvConfig(task="stack_blocks"), "stack_blocks"),
        (lambda: EnvConfig(shift={"fog": 0.5}), "fog"),
        (lambda: EnvConfig(num_envs=0), "num_envs must be >= 1"),
        (lambda: DeployConfig.from_dict({"rts": {"K": 3}}), "unknown settings"),
        (lambda: DeployConfig.from_dict({"episodez": 3}), "unknown settings"),
    ],
)
def test_bad_values_fail_on_construction(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_missing_files_and_out_dir_under_a_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        DeployConfig(checkpoint="nowhere.pt")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="which is a file"):
        DeployConfig(out_dir=str(tmp_path / "file" / "out"))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["deploy", "episodes=abc"], "episodes"),
        (["deploy", "episodes=1.5"], "episodes"),
        (["deploy", "execute=0"], "execute must be >= 1"),
        (["deploy", "memory.eta=2"], "eta must be in"),
        (["deploy", "rts.k=0"], "k must be >= 1"),
        (["deploy", "sampler=bogus"], "valid sampler: .*prior_guided_flow"),
        (["deploy", "sampler.name=bogus"], "valid samplers"),
        (["deploy", "env.task=stack_blocks"], "stack_blocks"),
        (["deploy", "bogus=1"], "valid settings"),
        (["deploy", "--memory", "x"], "key=value"),
        (["evaluate", "episodes=0"], "episodes must be >= 1"),
        (["evaluate", "env.shift={fog:1}"], "fog"),
        (["ablate", "study=[everything]"], "valid studies"),
        (["ablate", "seeds=[]"], "at least one seed"),
        (["memory", "inspect"], "dir=PATH"),
        (["memory", "inspect", "somewhere"], "key=value"),
        (["toy", "+warp=1"], "valid settings"),
    ],
)
def test_cli_bad_input_is_one_line_before_anything_runs(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message) as err:
        main([*argv, f"out_dir={tmp_path / 'out'}"] if argv[0] in ("deploy", "ablate") else argv)
    text = str(err.value)
    assert text.startswith(f"rts {' '.join(argv[:2]) if argv[0] == 'memory' else argv[0]}: ")
    assert "\n" not in text and "Traceback" not in text
    assert not (tmp_path / "out").exists()


def test_agreement_scale_is_fixed_or_online_and_keeps_cached_run_ids():
    from rts_torchrl.deploy.ablation import _run_id
    from rts_torchrl.deploy.config import DeployConfig, RtSConfig

    with pytest.raises(ValueError, match="agreement_scale must be 'fixed' or 'online'"):
        RtSConfig(agreement_scale="median")
    fixed = DeployConfig(logger="", progress=False)
    online = DeployConfig(logger="", progress=False, rts={"agreement_scale": "online"})
    # the default leaves the ids of runs cached before it existed unchanged; online is new
    assert _run_id(fixed, "rts") != _run_id(online, "rts")
    assert _run_id(fixed, "base") == _run_id(online, "base")


def test_background_search_reaches_the_policy_and_keeps_cached_run_ids():
    from pathlib import Path

    from rts_torchrl.deploy.ablation import _run_id
    from rts_torchrl.deploy.build import make_memory, make_policy
    from rts_torchrl.deploy.config import DeployConfig, RtSConfig
    from rts_torchrl.policies import ReferenceVLA

    with pytest.raises(ValueError, match="background_search must be true, false or null"):
        RtSConfig(background_search="yes")
    with pytest.raises(ValueError, match="background_search must be true, false or null"):
        RtSConfig(background_search=0)
    auto = DeployConfig(logger="", progress=False)
    never = DeployConfig(logger="", progress=False, rts={"background_search": False})
    # the default keeps the ids of runs cached before the setting (tests/deploy/test_ablation.py
    # pins them); another value changes the latency the run records, not its chunks
    assert _run_id(auto, "rts") != _run_id(never, "rts")
    assert _run_id(auto, "base") == _run_id(never, "base")
    frozen = ReferenceVLA.load(Path(__file__).resolve().parents[2] / never.checkpoint)
    memory = make_memory(never, frozen, 1)
    assert make_policy(never, frozen, memory, "rts").background_search is False
    assert make_policy(auto, frozen, memory, "rts").background_search is None
    memory.close()


def test_base_steps_during_search_reaches_the_policy_and_keeps_cached_run_ids():
    from pathlib import Path

    from rts_torchrl.deploy.ablation import _run_id
    from rts_torchrl.deploy.build import make_memory, make_policy
    from rts_torchrl.deploy.config import DeployConfig, RtSConfig
    from rts_torchrl.policies import ReferenceVLA

    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="base_steps_during_search must be true or false"):
            RtSConfig(base_steps_during_search=bad)
    stepping = DeployConfig(logger="", progress=False)
    waiting = DeployConfig(logger="", progress=False, rts={"base_steps_during_search": False})
    # the default keeps the ids of runs cached before the setting; false changes the latency
    assert _run_id(stepping, "rts") != _run_id(waiting, "rts")
    assert _run_id(stepping, "base") == _run_id(waiting, "base")
    frozen = ReferenceVLA.load(Path(__file__).resolve().parents[2] / waiting.checkpoint)
    memory = make_memory(waiting, frozen, 1)
    assert make_policy(waiting, frozen, memory, "rts").base_steps_during_search is False
    assert make_policy(stepping, frozen, memory, "rts").base_steps_during_search is True
    memory.close()


def test_float16_search_reaches_the_memory_and_keeps_cached_run_ids():
    from pathlib import Path

    from rts_torchrl.deploy.ablation import _run_id
    from rts_torchrl.deploy.build import make_memory
    from rts_torchrl.deploy.config import DeployConfig
    from rts_torchrl.policies import ReferenceVLA

    on = DeployConfig(logger="", progress=False)
    off = DeployConfig.from_dict({"logger": "", "progress": False,
                                  "memory": {"float16_search": False}})
    # the default keeps the ids of runs cached before the setting (tests/deploy/test_ablation.py
    # pins them); off changes the run's id
    # (the candidates are the same, its latency is not)
    assert _run_id(on, "rts") != _run_id(off, "rts")
    frozen = ReferenceVLA.load(Path(__file__).resolve().parents[2] / on.checkpoint)
    assert make_memory(on, frozen, 1).float16_search is True
    assert make_memory(off, frozen, 1).float16_search is False
