"""The ``rts`` command: config validation, the toy job end to end, memory inspection."""

import csv
import json

import pytest
import torch

from rts_torchrl.cli import main
from rts_torchrl.memory import SuccessMemory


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


def test_memory_inspect(tmp_path, capsys):
    memory = SuccessMemory(3, 2, 1, capacity=10, directory=tmp_path / "mem")
    memory.extend(torch.randn(4, 3), torch.zeros(4, 2, 1), episode=torch.tensor([0, 0, 1, 1]))
    assert main(["memory", "inspect", f"dir={tmp_path / 'mem'}"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["size"] == 4 and stats["capacity"] == 10
    with pytest.raises(SystemExit, match="no success memory"):
        main(["memory", "inspect", f"dir={tmp_path}"])
