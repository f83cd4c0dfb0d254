"""Critic rollouts: the episodes of ``rts evaluate`` for the same seed, with their frames."""

from pathlib import Path

import torch

from rts_torchrl.critic.evaluation import load_rollouts, record_rollouts, rollout_frames
from rts_torchrl.deploy.evaluate import evaluate_checkpoint

ROOT = Path(__file__).resolve().parents[2]
CKPT = str(ROOT / "checkpoints" / "transfer_cube_ee_flow.pt")


def test_recorded_rollouts_are_the_evaluated_episodes_with_every_frame(tmp_path):
    summary = record_rollouts(CKPT, tmp_path, seed=77, episodes=2, max_steps=30,
                              cameras=("top", "left_wrist"), progress=False)
    record = load_rollouts(tmp_path)
    evaluated = evaluate_checkpoint(CKPT, seed=77, episodes=2, max_steps=30, progress=False)
    assert record["success"].tolist() == [r["success"] for r in evaluated["results"]]
    assert record["steps"].tolist() == [r["control_steps"] for r in evaluated["results"]] == [30, 30]
    assert record["episodes"].tolist() == [0, 1] and record["meta"]["seed"] == 77
    # 30 control steps at 10 per decision: 3 decisions, 4 frames (reset + after each decision)
    assert record["offsets"].tolist() == [0, 4, 8] and record["stages"].shape == (8,)
    frames = rollout_frames(record, 1)
    assert len(frames) == 4 and frames[0]["left_wrist"].shape == (3, 96, 128)
    assert frames[0]["top"].dtype == torch.uint8
    # the two episodes start from different layouts, so their first frames differ
    assert not torch.equal(rollout_frames(record, 0)[0]["top"], frames[0]["top"])
    assert summary["episodes"] == 2 and summary["frames"] == 8
