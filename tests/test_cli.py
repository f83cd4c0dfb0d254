"""The ``rts`` command: config validation, the bad-input battery, the toy job end to end,
memory inspection / check / repair."""

import csv
import json
import os
from pathlib import Path

import pytest
import torch

from rts_torchrl.cli import main
from rts_torchrl.memory import SuccessMemory

ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------- the battery
# Every entry is ``(argv, fragment)``: ``main(argv)`` must exit with ONE line that starts with
# ``rts <command>: `` and contains ``fragment``, without a traceback and before anything runs
# (nothing is created in the working directory or under the fixtures). ``{name}`` in an
# argument is a path made by ``make_fixtures``. docs/reliability.md reports the count.

#: written by the planted pickles when they are unpickled
MARKER = "PICKLE_RAN"

# short settings, so that an input the CLI wrongly accepts runs for seconds, not hours
_D = ["episodes=1", "env.max_steps=5", "progress=false", "logger=", "out_dir={out}"]
_E = ["episodes=1", "env.max_steps=5", "progress=false", "out={out}/e.json"]
_A = ["episodes=1", "env.max_steps=5", "progress=false", "logger=", "seeds=[1]",
      "study=[component]", "out_dir={out}"]
_T = ["episodes=1", "train_steps=1", "progress=false", "out_dir={out}"]
_M = ["episodes=1", "max_steps=5", "cameras=[top]", "image_size=[24,32]", "out={out}/demos"]
_TR = ["steps=1", "data={demos}", "out={out}/p.pt"]
_TL = ["steps=1", "data={demos}", "out={out}/dp"]
_TC = ["steps=1", "data={demos}", "out={out}/c.pt", "cameras=[top]", "downsample=[1]"]
_EC = ["episodes=1", "rollouts={out}/rollouts", "policy={root}/checkpoints/transfer_cube_ee_flow.pt",
       "critic={root}/checkpoints/transfer_cube_critic.pt"]
_CF = ["episodes=1", "max_steps=5", "out={out}/failures"]


def _cmd(command: str, base: list[str], *bad: str) -> list[str]:
    """``command`` with ``base`` settings, the bad ones last (they override the base)."""
    names = {b.split("=", 1)[0].lstrip("+") for b in bad if "=" in b}
    kept = [b for b in base if b.split("=", 1)[0] not in names]
    return [*command.split(), *kept, *bad]


BATTERY: list[tuple[list[str], str]] = [
    # ---------------------------------------------------------------- deploy
    (_cmd("deploy", _D, "episodes=abc"), "episodes"),
    (_cmd("deploy", _D, "episodes=1.5"), "episodes"),
    (_cmd("deploy", _D, "episodes=0"), "episodes must be >= 1"),
    (_cmd("deploy", _D, "episodes=-3"), "episodes must be >= 1"),
    (_cmd("deploy", _D, "execute=0"), "execute must be >= 1"),
    (_cmd("deploy", _D, "execute=51"), "chunk"),
    (_cmd("deploy", _D, "execute=ten"), "execute"),
    (_cmd("deploy", _D, "seed=abc"), "seed"),
    (_cmd("deploy", _D, "seed=-1"), "seed must be"),
    (_cmd("deploy", _D, "seed=99999999999999"), "seed must be"),
    (_cmd("deploy", _D, "memory.eta=2"), "eta must be in"),
    (_cmd("deploy", _D, "memory.eta=nan"), "eta must be"),
    (_cmd("deploy", _D, "memory.capacity=-1"), "capacity must be"),
    (_cmd("deploy", _D, "memory.interval=0"), "interval must be >= 1"),
    (_cmd("deploy", _D, "memory.estimator=magic"), "valid"),
    (_cmd("deploy", _D, "memory.estimator=critic"), "needs memory.critic"),
    (_cmd("deploy", _D, "memory.estimator=critic", "memory.critic={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("deploy", _D, "memory.estimator=critic", "memory.critic={garbage}"), "garbage.pt"),
    (_cmd("deploy", _D, "memory.dir={file}"), "not a directory"),
    (_cmd("deploy", _D, "memory.dir={file}/mem"), "is a file"),
    (_cmd("deploy", _D, "memory=bogus"), "valid memory"),
    (_cmd("deploy", _D, "sampler=bogus"), "valid sampler"),
    (_cmd("deploy", _D, "sampler.name=bogus"), "valid samplers"),
    (_cmd("deploy", _D, "base_sampler=bogus"), "valid samplers"),
    (_cmd("deploy", _D, "rts.k=0"), "k must be >= 1"),
    (_cmd("deploy", _D, "rts.tau=0"), "tau must be > 0"),
    (_cmd("deploy", _D, "rts.tau=inf"), "tau must be"),
    (_cmd("deploy", _D, "rts.t_min=2"), "t_min must be in"),
    (_cmd("deploy", _D, "rts.fixed_t0=1.5"), "fixed_t0 must be in"),
    (_cmd("deploy", _D, "rts.gamma_sim=2"), "gamma_sim must be in"),
    (_cmd("deploy", _D, "rts.s_scale=-1"), "s_scale must be > 0"),
    (_cmd("deploy", _D, "rts.gate_quantile=1.5"), "gate_quantile must be in"),
    (_cmd("deploy", _D, "rts.recalibrate_every=0"), "recalibrate_every must be >= 1"),
    (_cmd("deploy", _D, "rts.kappa=-1"), "kappa must be >= 0"),
    (_cmd("deploy", _D, "rts.alpha=nan"), "alpha must be"),
    (_cmd("deploy", _D, "env.task=stack_blocks"), "stack_blocks"),
    (_cmd("deploy", _D, "env.action_mode=torque"), "torque"),
    (_cmd("deploy", _D, "env.max_steps=abc"), "max_steps"),
    (_cmd("deploy", _D, "env.shift={{fog:1}}"), "fog"),
    (_cmd("deploy", _D, "env.shift=fog"), "fog"),
    (_cmd("deploy", _D, "env.shift={{layout:7}}"), "layout"),
    (_cmd("deploy", _D, "env.max_steps=0"), "max_steps must be >= 1"),
    (_cmd("deploy", _D, "env.num_envs=0"), "num_envs must be >= 1"),
    (_cmd("deploy", _D, "env.shift_seed=-2"), "shift_seed must be"),
    (_cmd("deploy", _D, "arms=[oracle]"), "arms must be"),
    (_cmd("deploy", _D, "arms=[]"), "arms must be"),
    (_cmd("deploy", _D, "arms=[base,base]"), "arms must be"),
    (_cmd("deploy", _D, "arms=[base"), "bad setting"),
    (_cmd("deploy", _D, "logger=stdout"), "logger must be one of"),
    (_cmd("deploy", _D, "video=true"), "video.<name>=value"),
    (_cmd("deploy", _D, "video=maybe"), "video"),
    (_cmd("deploy", _D, "video.episodes=[0,1]"), "out of range for 1 episodes"),
    (_cmd("deploy", _D, "video.episodes=[abc]"), "video.episodes"),
    (_cmd("deploy", _D, "video.camera=fisheye"), "valid cameras"),
    (_cmd("deploy", _D, "video.size=[4,4]"), "size must be [H, W]"),
    (_cmd("deploy", _D, "video.side_by_side=maybe"), "side_by_side"),
    (_cmd("deploy", _D, "report=maybe"), "report"),
    (_cmd("deploy", _D, "checkpoint={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("deploy", _D, "checkpoint={garbage}"), "garbage.pt"),
    (_cmd("deploy", _D, "checkpoint={empty}"), "empty"),
    (_cmd("deploy", _D, "out_dir={file}/out"), "which is a file"),
    (_cmd("deploy", _D, "out_dir={file}"), "which is a file"),
    (_cmd("deploy", _D, "out_dir="), "out_dir"),
    (_cmd("deploy", _D, "bogus=1"), "valid settings"),
    (_cmd("deploy", _D, "+warp=1"), "unknown settings"),
    (_cmd("deploy", _D, "rts.K=3"), "bad setting"),
    (_cmd("deploy", _D, "--memory", "x"), "key=value"),
    (_cmd("deploy", _D, "positional"), "key=value"),
    # ---------------------------------------------------------------- ablate
    (_cmd("ablate", _A, "study=[everything]"), "valid studies"),
    (_cmd("ablate", _A, "seeds=[]"), "at least one seed"),
    (_cmd("ablate", _A, "seeds=[abc]"), "seeds"),
    (_cmd("ablate", _A, "seeds=[-1]"), "seed"),
    (_cmd("ablate", _A, "seeds=[5,5]"), "distinct"),
    (_cmd("ablate", _A, "variant=[nonexistent]"), "unknown variants"),
    (_cmd("ablate", _A, "name=a/b"), "name"),
    (_cmd("ablate", _A, "execute=51"), "chunk"),
    (_cmd("ablate", _A, "episodes=0"), "episodes must be >= 1"),
    (_cmd("ablate", _A, "cached_only=maybe"), "cached_only"),
    (_cmd("ablate", _A, "out_dir={file}/x"), "which is a file"),
    (_cmd("ablate", _A, "video.episodes=[0]"), "records no videos"),
    # ---------------------------------------------------------------- evaluate
    (_cmd("evaluate", _E, "episodes=0"), "episodes must be >= 1"),
    (_cmd("evaluate", _E, "episodes=abc"), "episodes"),
    (_cmd("evaluate", _E, "execute=0"), "execute must be >= 1"),
    (_cmd("evaluate", _E, "execute=51"), "chunk"),
    (_cmd("evaluate", _E, "seed=-5"), "seed must be"),
    (_cmd("evaluate", _E, "checkpoint={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("evaluate", _E, "checkpoint={garbage}"), "garbage.pt"),
    (_cmd("evaluate", _E, "env.shift={{fog:1}}"), "fog"),
    (_cmd("evaluate", _E, "out={file}/e.json"), "which is a file"),
    (_cmd("evaluate", _E, "out={empty}"), "is a directory"),
    (_cmd("evaluate", _E, "progress=maybe"), "progress"),
    # ---------------------------------------------------------------- toy
    (_cmd("toy", _T, "episodes=0"), "episodes must be >= 1"),
    (_cmd("toy", _T, "k=0"), "k must be >= 1"),
    (_cmd("toy", _T, "success_tol=1"), "success_tol must be in"),
    (_cmd("toy", _T, "sampler=warp_drive"), "valid sampler"),
    (_cmd("toy", _T, "tau=0"), "tau must be > 0"),
    (_cmd("toy", _T, "gamma_sim=2"), "gamma_sim must be in"),
    (_cmd("toy", _T, "s_scale=-1"), "s_scale must be > 0"),
    (_cmd("toy", _T, "seed=-1"), "seed must be"),
    (_cmd("toy", _T, "eta=nan"), "eta must be"),
    (_cmd("toy", _T, "out_dir={file}/toy"), "which is a file"),
    # ---------------------------------------------------------------- demos
    (_cmd("demos", _M, "episodes=0"), "episodes must be >= 1"),
    (_cmd("demos", _M, "task=stack"), "stack"),
    (_cmd("demos", _M, "cameras=[side]"), "cameras must name"),
    (_cmd("demos", _M, "image_size=[4,4]"), "image_size must be"),
    (_cmd("demos", _M, "image_size=abc"), "image_size"),
    (_cmd("demos", _M, "shift=fog"), "shift"),
    (_cmd("demos", _M, "seed=-1"), "seed must be"),
    (_cmd("demos", _M, "out="), "out must name"),
    (_cmd("demos", _M, "out={file}/demos"), "which is a file"),
    (_cmd("demos", _M, "out={nonempty}"), "overwrite=true"),
    # ---------------------------------------------------------------- train
    (_cmd("train", _TR, "data={tmp}/nowhere"), "nowhere"),
    (_cmd("train", _TR, "data={file}"), "manifest.json"),
    (_cmd("train", _TR, "data={empty}"), "manifest.json"),
    (_cmd("train", _TR, "data={pickled_demos}"), "other.pickle"),
    (_cmd("train", _TR, "steps=-1"), "steps must be"),
    (_cmd("train", _TR, "batch_size=0"), "batch_size must be"),
    (_cmd("train", _TR, "lr=0"), "lr must be > 0"),
    (_cmd("train", _TR, "lr=abc"), "lr"),
    (_cmd("train", _TR, "kind=gan"), "kind must be"),
    (_cmd("train", _TR, "cameras=[]"), "cameras must name"),
    (_cmd("train", _TR, "cameras=[side]"), "side"),
    (_cmd("train", _TR, "out={file}/p.pt"), "which is a file"),
    (_cmd("train", _TR, "init_from={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("train", _TR, "eval_shift=fog"), "eval_shift must be"),
    (_cmd("train", _TR, "max_minutes=0"), "max_minutes must be > 0"),
    # ---------------------------------------------------------------- train-lerobot
    (_cmd("train-lerobot", _TL, "data={tmp}/nowhere"), "nowhere"),
    (_cmd("train-lerobot", _TL, "data={pickled_demos}"), "other.pickle"),
    (_cmd("train-lerobot", _TL, "horizon=30"), "multiple of"),
    (_cmd("train-lerobot", _TL, "steps=-1"), "steps must be"),
    (_cmd("train-lerobot", _TL, "lr=0"), "lr must be > 0"),
    (_cmd("train-lerobot", _TL, "noise_scheduler_type=PNDM"), "noise_scheduler_type must be"),
    (_cmd("train-lerobot", _TL, "out={file}/dp"), "which is a file"),
    (_cmd("train-lerobot", _TL), "records no object poses"),  # the battery's demos have none
    # ---------------------------------------------------------------- train-critic
    (_cmd("train-critic", _TC, "data={tmp}/nowhere"), "nowhere"),
    (_cmd("train-critic", _TC, "steps=0"), "steps must be >= 1"),
    (_cmd("train-critic", _TC, "far_fraction=2"), "far_fraction must be in"),
    (_cmd("train-critic", _TC, "failures=[{tmp}/nowhere]"), "nowhere"),
    (_cmd("train-critic", _TC, "out={file}/c.pt"), "which is a file"),
    (_cmd("train-critic", _TC, "lr=-1"), "lr must be > 0"),
    # ---------------------------------------------------------------- eval-critic
    (_cmd("eval-critic", _EC, "rollouts="), "rollouts must name"),
    (_cmd("eval-critic", _EC, "critic={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("eval-critic", _EC, "critic={garbage}"), "garbage.pt"),
    (_cmd("eval-critic", _EC, "eta=1.5"), "eta must be in"),
    (_cmd("eval-critic", _EC, "episodes=0"), "episodes must be >= 1"),
    (_cmd("eval-critic", _EC, "policy={tmp}/nowhere.pt"), "nowhere.pt"),
    (_cmd("eval-critic", _EC, "rollouts={empty}", "policy=null"), "policy=CHECKPOINT"),
    (_cmd("eval-critic", _EC, "out={file}/r.json"), "which is a file"),
    # ---------------------------------------------------------------- critic-failures
    (_cmd("critic-failures", _CF, "out="), "out must name"),
    (_cmd("critic-failures", _CF, "episodes=0"), "episodes must be >= 1"),
    (_cmd("critic-failures", _CF, "max_steps=0"), "max_steps must be >= 1"),
    (_cmd("critic-failures", _CF, "seed=-1"), "seed must be"),
    (_cmd("critic-failures", _CF, "out={file}/f"), "which is a file"),
    (_cmd("critic-failures", _CF, "out={nonempty}"), "overwrite=true"),
    # ---------------------------------------------------------------- memory inspect
    (["memory", "inspect"], "dir=PATH"),
    (["memory", "inspect", "somewhere"], "key=value"),
    (["memory", "inspect", "dir={tmp}/nowhere"], "nowhere"),
    (["memory", "inspect", "dir={file}"], "not a directory"),
    (["memory", "inspect", "dir={empty}"], "no success memory"),
    (["memory", "inspect", "dir={bad_memory}"], "memory.json"),
    (["memory", "inspect", "dir={empty}", "bogus=1"], "valid settings"),
    # ---------------------------------------------------------------- report
    (["report"], "pass the output directory"),
    (["report", "{tmp}/nowhere"], "not a directory"),
    (["report", "{file}"], "not a directory"),
    (["report", "{empty}"], "holds no results.json"),
    (["report", "dir={empty}", "bogus=1"], "valid settings"),
    (["report", "{empty}", "{empty}"], "key=value"),
]


def command_of(argv: list[str]) -> str:
    return " ".join(argv[:2]) if argv[0] == "memory" else argv[0]


def make_fixtures(tmp: Path) -> dict[str, str]:
    """The files the battery names: a plain file, an empty and a non-empty directory, a
    garbage checkpoint, a demo dataset with a planted pickle and a damaged memory."""
    tmp = Path(tmp)
    (tmp / "afile").write_text("not a directory\n")
    (tmp / "empty").mkdir()
    (tmp / "nonempty").mkdir()
    (tmp / "nonempty" / "keep.txt").write_text("x")
    (tmp / "garbage.pt").write_bytes(b"this is not a checkpoint")
    clean, demos = tmp / "demos", tmp / "pickled_demos"
    for d in (clean, demos):
        write_tiny_dataset(d)
    plant_pickle(demos / "storage" / "other.pickle", tmp / MARKER)
    bad_memory = tmp / "bad_memory"
    bad_memory.mkdir()
    (bad_memory / "memory.json").write_text("")  # a 0-byte file, as a kill left it
    return {"root": str(ROOT), "tmp": str(tmp), "out": str(tmp / "out"), "file": str(tmp / "afile"),
            "empty": str(tmp / "empty"), "nonempty": str(tmp / "nonempty"),
            "garbage": str(tmp / "garbage.pt"), "pickled_demos": str(demos),
            "demos": str(clean), "bad_memory": str(bad_memory)}


def write_tiny_dataset(path: Path, steps: int = 4) -> None:
    """A minimal demo dataset (one episode of ``steps`` rows, camera ``top``), without an env."""
    from tensordict import TensorDict

    (path / "storage").mkdir(parents=True)
    rows = TensorDict({"observation": {"image": {"top": torch.zeros(steps, 3, 32, 32, dtype=torch.uint8)},
                                       "state": torch.zeros(steps, 14)},
                       "action": torch.zeros(steps, 14)}, batch_size=[steps])
    rows.memmap(path / "storage")
    (path / "manifest.json").write_text(json.dumps({
        "format_version": 1, "task": "transfer_cube", "action_mode": "ee", "cameras": ["top"],
        "image_size": [32, 32], "instruction": "x", "num_steps": steps, "num_episodes": 1,
        "episodes": [{"seed": 0, "start": 0, "length": steps, "success": True}]}))


class _RunsCode:
    """Unpickling this runs ``os.system("touch MARKER")``."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def plant_pickle(path: Path, marker: Path) -> None:
    """Writes a pickle at ``path`` that creates ``marker`` when it is loaded."""
    import pickle

    path.write_bytes(pickle.dumps({"x": _RunsCode(marker)}))


def snapshot(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in Path(root).rglob("*")}


def test_battery_is_large_and_covers_every_command():
    assert len(BATTERY) >= 58
    commands = {command_of(argv) for argv, _ in BATTERY}
    assert commands == {"deploy", "ablate", "evaluate", "toy", "demos", "train", "train-lerobot",
                        "train-critic",
                        "eval-critic", "critic-failures", "memory inspect", "report"}


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    return make_fixtures(tmp_path_factory.mktemp("battery"))


@pytest.mark.parametrize("argv, fragment", BATTERY, ids=[" ".join(a[:1] + a[-1:]) for a, _ in BATTERY])
def test_bad_input_is_one_line_before_anything_runs(fixtures, argv, fragment, tmp_path,
                                                    monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)  # a default output path would land here
    root = Path(fixtures["tmp"])
    before = snapshot(root)
    args = [a.format(**fixtures) for a in argv]
    with pytest.raises(SystemExit) as err:
        main(args)
    text = str(err.value.code)
    assert text.startswith(f"rts {command_of(argv)}: "), text
    assert "\n" not in text and "Traceback" not in text, text
    assert fragment in text, text
    captured = capfd.readouterr()
    assert "Traceback" not in captured.out + captured.err
    # nothing ran: no output directory, no file anywhere, no pickle unpickled
    assert snapshot(root) == before and not any(tmp_path.iterdir())
    assert not (root / MARKER).exists()



def test_unknown_sampler_fails_before_running_and_lists_valid_names(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        main(["toy", "sampler=warp_drive", f"out_dir={tmp_path}"])
    message = str(err.value)
    assert "prior_guided_flow" in message and "direct_replay" in message
    assert not any(tmp_path.iterdir())


def test_unknown_setting_is_rejected(tmp_path):
    with pytest.raises(SystemExit, match="unknown settings"):
        main(["toy", "+warp=1", f"out_dir={tmp_path}"])
    assert not any(tmp_path.iterdir())


def test_toy_job_end_to_end(tmp_path, capsys):
    out = tmp_path / "toy"
    code = main(["toy", "episodes=4", "train_steps=30", "seed=3", f"out_dir={out}"])
    assert code == 0
    result = json.loads((out / "results.json").read_text())
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8  # 4 base + 4 RtS episodes
    for arm in ("base", "rts"):
        successes = [int(r["success"]) for r in rows if r["arm"] == arm]
        assert result["summary"][arm]["success_rate"] == pytest.approx(sum(successes) / 4)
    # paired on the same seeded episodes (the env's seeded stream, as rts deploy)
    assert [r["env_episode"] for r in rows if r["arm"] == "base"] == ["0", "1", "2", "3"]
    assert result["summary"]["paired"]["pairs"] == 4
    assert result["summary"]["paired"]["same_initial_states"] is True
    assert result["policy_unchanged"] is True
    printed = capsys.readouterr().out
    assert "paired diff" in printed
    assert {r["run_id"] for r in rows} == {result["run_id"]}
    # a rerun into the same out_dir appends its rows; results.json is the rerun's
    assert main(["toy", "episodes=2", "train_steps=30", "seed=3", f"out_dir={out}"]) == 0
    again = json.loads((out / "results.json").read_text())
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["run_id"] for r in rows] == [result["run_id"]] * 8 + [again["run_id"]] * 4
    assert again["summary"]["base"]["episodes"] == 2


def test_memory_inspect(tmp_path, capsys):
    memory = SuccessMemory(3, 2, 1, capacity=10, directory=tmp_path / "mem")
    memory.extend(torch.randn(4, 3), torch.zeros(4, 2, 1), episode=torch.tensor([0, 0, 1, 1]))
    assert main(["memory", "inspect", f"dir={tmp_path / 'mem'}"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["size"] == 4 and stats["capacity"] == 10
    with pytest.raises(SystemExit, match="no success memory"):
        main(["memory", "inspect", f"dir={tmp_path}"])


def test_memory_check_and_repair(tmp_path, capsys):
    """``rts memory check`` reports (exit 1 when damaged), ``repair`` salvages what is intact.
    Needs ``SuccessMemory.check`` / ``.repair`` (issue 11)."""
    directory = tmp_path / "mem"
    with SuccessMemory(4, 2, 1, capacity=8, directory=directory) as memory:
        memory.extend(torch.ones(3, 4), torch.zeros(3, 2, 1))
    assert main(["memory", "check", f"dir={directory}"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is True and report["entries"] == 3
    (directory / "memory.json").unlink()  # the commit record is lost
    assert main(["memory", "check", f"dir={directory}"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["problems"]
    assert main(["memory", "repair", f"dir={directory}"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["repaired"] is True and report["kept"] == 3
    assert main(["memory", "check", f"dir={directory}"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True
    assert main(["memory", "inspect", f"dir={directory}"]) == 0
    assert json.loads(capsys.readouterr().out)["size"] == 3
    for command in ("check", "repair"):
        with pytest.raises(SystemExit, match=f"^rts memory {command}: no directory"):
            main(["memory", command, f"dir={tmp_path / 'nowhere'}"])
