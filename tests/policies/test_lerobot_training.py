"""LeRobot's DiffusionPolicy trained on our demos (``rts train-lerobot``), saved, reloaded and
deployed through :class:`LeRobotDiffusionAdapter` (the optional ``lerobot`` extra)."""

import json
from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot")

pytestmark = pytest.mark.lerobot

from rts_torchrl.envs import AlohaBimanualEnv, record_demos  # noqa: E402
from rts_torchrl.envs.scripted import ScriptedTransferCube  # noqa: E402
from rts_torchrl.modules import DDIMSampler  # noqa: E402
from rts_torchrl.policies import import_lerobot, load_policy, policy_chunk_size  # noqa: E402
from rts_torchrl.policies.lerobot_training import (  # noqa: E402
    LeRobotDiffusionTrainConfig,
    is_lerobot_checkpoint,
    load_lerobot_diffusion,
    train_lerobot_diffusion,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def state_demos(tmp_path_factory):
    """Two short scripted episodes, no camera: state, object poses and actions."""
    out = tmp_path_factory.mktemp("demos") / "state"

    def make_env():
        return AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=24)

    record_demos(make_env, ScriptedTransferCube(), 2, out, keep_failures=True, progress=False)
    return out


def tiny(data, out, **kw):
    return LeRobotDiffusionTrainConfig(data=str(data), out=str(out), horizon=8, n_action_steps=4,
                                       down_dims=[16, 32], n_groups=4, diffusion_step_embed_dim=16,
                                       num_train_timesteps=20, num_inference_steps=5,
                                       batch_size=16, log_every=1, lr=1e-3,
                                       warmup_steps=5, **kw)


@pytest.fixture(scope="module")
def trained(state_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("policy") / "dp"
    summary = train_lerobot_diffusion(tiny(state_demos, out, steps=200, save_every=90), progress=False)
    return out, summary


def test_demos_record_the_object_poses(state_demos):
    from rts_torchrl.envs import DemoDataset

    data = DemoDataset(state_demos)
    assert data.steps["observation", "env_state"].shape == (len(data), 7)
    assert "image" not in data.steps["observation"].keys() or not data.steps["observation", "image"].keys()


def _dataset_loss(path, demos):
    """LeRobot's loss on every demo step, with one fixed draw of noise and timesteps."""
    from rts_torchrl.envs import DemoDataset
    from rts_torchrl.policies.lerobot_training import _chunks

    dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
    processor = import_lerobot("lerobot.processor")
    policy = dp.DiffusionPolicy.from_pretrained(str(path))
    pre = processor.PolicyProcessorPipeline.from_pretrained(str(path), config_filename="policy_preprocessor.json")
    rows = _chunks(DemoDataset(demos), policy.config.horizon)
    batch = pre({"observation.state": rows["observation.state"],
                 "observation.environment_state": rows["observation.environment_state"],
                 "action": rows["action"]})
    batch = {"observation.state": batch["observation.state"].unsqueeze(1),
             "observation.environment_state": batch["observation.environment_state"].unsqueeze(1),
             "action": batch["action"], "action_is_pad": rows["action_is_pad"]}
    torch.manual_seed(0)
    with torch.no_grad():
        return float(policy.forward(batch)[0])


def test_training_lowers_lerobots_own_loss_and_saves_a_pretrained_directory(trained, state_demos,
                                                                            tmp_path):
    out, summary = trained
    assert summary["steps"] == 200
    train_lerobot_diffusion(tiny(state_demos, tmp_path / "untrained", steps=0), progress=False)
    assert _dataset_loss(out, state_demos) < 0.9 * _dataset_loss(tmp_path / "untrained", state_demos)
    assert is_lerobot_checkpoint(out) and policy_chunk_size(out) == 8
    assert json.loads((out / "rts_training.json").read_text())["steps"] == 200
    assert not out.with_name(out.name + ".tmp").exists()
    # LeRobot reads it back by itself
    dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
    policy = dp.DiffusionPolicy.from_pretrained(str(out))
    assert policy.config.horizon == 8 and policy.config.clip_sample is False


def lerobot_select_actions(path, td, noise):
    """LeRobot's own path on a saved policy: its preprocessor, ``select_action`` called
    ``n_action_steps`` times (one chunk), its postprocessor; ``[B, n_action_steps, A]``."""
    dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
    processor = import_lerobot("lerobot.processor")
    policy = dp.DiffusionPolicy.from_pretrained(str(path))
    pre = processor.PolicyProcessorPipeline.from_pretrained(str(path), config_filename="policy_preprocessor.json")
    post = processor.PolicyProcessorPipeline.from_pretrained(
        str(path), config_filename="policy_postprocessor.json",
        to_transition=processor.converters.policy_action_to_transition,
        to_output=processor.converters.transition_to_policy_action)
    policy.reset()
    batch = pre({"observation.state": td["observation", "state"],
                 "observation.environment_state": td["observation", "env_state"]})
    steps = policy.config.n_action_steps
    return torch.stack([post(policy.select_action(dict(batch), noise=noise.clone()))
                        for _ in range(steps)], 1)


def assert_adapter_is_select_action(path, seed):
    frozen = load_policy(path)
    assert type(frozen).__name__ == "LeRobotDiffusionAdapter"
    assert frozen.cameras == () and frozen.image_size is None
    assert frozen.token_shape == (1, 1, 1, 14 + 7)
    env = AlohaBimanualEnv("transfer_cube", cameras=(), seed=seed)
    td = env.reset().unsqueeze(0)
    env.close()
    noise = torch.randn(1, frozen.chunk_size, 14, generator=torch.Generator().manual_seed(seed))
    ours = frozen.unnormalize(DDIMSampler(num_inference_steps=frozen.num_steps)(
        frozen, frozen.encode(td), noise))
    reference = lerobot_select_actions(path, td, noise)
    torch.testing.assert_close(reference, ours[:, :reference.shape[1]], rtol=1e-5, atol=1e-5)


def test_the_adapter_is_lerobots_select_action_on_the_trained_weights(trained):
    assert_adapter_is_select_action(trained[0], seed=3)


def test_the_adapter_is_lerobots_select_action_on_the_shipped_weights():
    # checkpoints/transfer_cube_ee_lerobot_diffusion: docs/lerobot.md, docs/policy.md
    assert_adapter_is_select_action(ROOT / "checkpoints" / "transfer_cube_ee_lerobot_diffusion", seed=5)


def test_rts_deploy_runs_the_lerobot_policy(trained, tmp_path):
    from rts_torchrl.deploy.config import DeployConfig
    from rts_torchrl.deploy.deployment import run_deployment

    out, _ = trained
    cfg = DeployConfig(checkpoint=str(out), episodes=2, execute=4, sampler={"name": "prior_guided_ddim"},
                       env={"max_steps": 16, "shift": "none"}, memory={"verify": False},
                       out_dir=str(tmp_path / "run"), logger="", progress=False,
                       latency={"decisions": 0})
    result = run_deployment(cfg)
    assert set(result["summary"]) >= {"base", "rts"}
    assert result["summary"]["base"]["episodes"] == 2
    import csv

    from rts_torchrl.envs.episodes import EpisodeRecord

    with open(tmp_path / "run" / "episodes.csv") as fh:
        rows = {(r.arm, r.env_episode): r for r in map(EpisodeRecord.from_row, csv.DictReader(fh))}
    base, rts = rows["base", 0], rows["rts", 0]
    # the first episode: an empty memory, the same initial state and sampler noise -> the RtS
    # arm is the base arm decision for decision; the unverified memory then holds its entries
    assert rts.prior_fraction == 0.0 and rts.mean_t0 == 1.0
    assert (rts.success, rts.max_stage, rts.completion, rts.decisions, rts.control_steps) == (
        base.success, base.max_stage, base.completion, base.decisions, base.control_steps)
    assert rts.committed and rts.memory_size > 0 and base.memory_size == 0


def test_bad_settings_and_paths(tmp_path):
    with pytest.raises(ValueError, match="horizon"):
        LeRobotDiffusionTrainConfig(horizon=12, down_dims=[16, 32, 64])
    with pytest.raises(ValueError, match="n_action_steps"):
        LeRobotDiffusionTrainConfig(horizon=8, n_action_steps=9, down_dims=[16])
    with pytest.raises(ValueError, match="noise_scheduler_type"):
        LeRobotDiffusionTrainConfig(noise_scheduler_type="PNDM")
    with pytest.raises(ValueError, match="not a LeRobot pretrained-policy directory"):
        load_lerobot_diffusion(tmp_path)
    with pytest.raises(FileNotFoundError, match="no policy at"):
        load_policy(tmp_path / "missing")
