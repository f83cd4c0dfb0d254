"""The sampler contract on every shipped checkpoint, on real ALOHA observations.

Each policy kind RtS deploys (the flow ReferenceVLA, the diffusion ReferenceVLA, LeRobot's
DiffusionPolicy trained here) must give: the base sampler bit for bit with an empty memory
(through the deployment's own builders, agreement gate included); the base chain at
``t0 = 1`` / ``n0 = T`` whatever the prior; a steered chunk (prior used, ``t0 < 1``) from a
memory that holds this very situation; and the frozen weights unchanged.
"""

import importlib.util
from pathlib import Path

import pytest
import torch

from rts_torchrl.deploy.build import make_layout, make_memory, make_policy
from rts_torchrl.deploy.config import DeployConfig
from rts_torchrl.envs import AlohaBimanualEnv
from rts_torchrl.modules.samplers import make_sampler
from rts_torchrl.policies import load_policy, parameter_hash

ROOT = Path(__file__).resolve().parents[2]
_LEROBOT = pytest.mark.skipif(importlib.util.find_spec("lerobot") is None,
                              reason="needs the lerobot extra")
SHIPPED = [
    pytest.param(("transfer_cube_ee_flow.pt", "prior_guided_flow", "flow_euler"), id="flow"),
    pytest.param(("insertion_ee_flow.pt", "prior_guided_flow", "flow_euler", "insertion"),
                 id="insertion-flow"),
    pytest.param(("transfer_cube_ee_diffusion.pt", "prior_guided_ddim", "ddim"), id="diffusion"),
    pytest.param(("transfer_cube_ee_lerobot_diffusion", "prior_guided_ddim", "ddim"),
                 id="lerobot-diffusion", marks=[_LEROBOT, pytest.mark.lerobot]),
]


@pytest.fixture(scope="module", params=SHIPPED)
def shipped(request):
    name, sampler, base, task = (*request.param, "transfer_cube")[:4]
    checkpoint = ROOT / "checkpoints" / name
    cfg = DeployConfig(checkpoint=str(checkpoint), sampler={"name": sampler}, episodes=1,
                       env={"task": task, "shift": "none"}, logger="", progress=False)
    frozen = load_policy(checkpoint)
    env = AlohaBimanualEnv(task, cameras=frozen.cameras,
                           **({"image_size": frozen.image_size} if frozen.image_size else {}),
                           seed=7)
    td = env.reset().unsqueeze(0)
    env.close()
    return cfg, frozen, base, td


def _decide(policy, td, noise):
    return policy(td.clone().set(("rts", "noise"), noise))


def test_empty_memory_is_the_base_sampler_bit_for_bit(shipped):
    cfg, frozen, base_name, td = shipped
    memory = make_memory(cfg, frozen, 1)
    noise = torch.randn(1, frozen.chunk_size, frozen.action_dim,
                        generator=torch.Generator().manual_seed(0))
    rts = _decide(make_policy(cfg, frozen, memory, "rts"), td, noise)
    base = _decide(make_policy(cfg, frozen, memory, "base"), td, noise)
    assert type(make_policy(cfg, frozen, memory, "base").sampler).__name__ == {
        "flow_euler": "FlowEulerSampler", "ddim": "DDIMSampler"}[base_name]
    assert torch.equal(rts["vla_action", "chunk"], base["vla_action", "chunk"])
    assert not rts["rts", "has_prior"].any()


def test_t0_one_is_the_base_chain_whatever_the_prior(shipped):
    cfg, frozen, base_name, td = shipped
    cond = frozen.encode(td)
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(1, frozen.chunk_size, frozen.action_dim, generator=gen)
    prior = torch.randn(1, frozen.chunk_size, frozen.action_dim, generator=gen)
    guided = make_sampler(cfg.sampler["name"], kind=frozen.kind)
    out = guided(frozen, cond, noise, prior=prior, t0=torch.ones(1), has_prior=torch.ones(1, dtype=torch.bool))
    assert torch.equal(out, make_sampler(base_name, kind=frozen.kind)(frozen, cond, noise))


def test_a_memory_of_this_situation_steers_and_the_weights_stay_frozen(shipped):
    cfg, frozen, _, td = shipped
    before = parameter_hash(frozen)
    memory = make_memory(cfg, frozen, 1)
    rts = make_policy(cfg, frozen, memory, "rts")
    key = rts.retrieval_key(td)
    # six successful episodes whose chunk is the policy's own mean action here (what the
    # agreement gate measures against): the evidence rule (3..6 episodes) and the gate let it
    noise = torch.randn(1, frozen.chunk_size, frozen.action_dim, generator=torch.Generator().manual_seed(2))
    own = _decide(rts, td, noise)["rts", "mean_action"]
    memory.extend(key.expand(6, -1), own.expand(6, -1, -1), episode=torch.arange(6))
    # the same noise: a DDIM policy's mean-action estimate depends on it (another draw lies
    # about the policy's spread away, beyond the flow policy's fixed gate scale for these)
    out = _decide(rts, td, noise)
    assert out["rts", "has_prior"].item() and out["rts", "t0"].item() < 1.0
    # the elite prior is the stored chunk (every candidate is it), grippers clipped to their
    # range by the task's action layout
    layout = make_layout(cfg.env)
    arm = [d for d in range(frozen.action_dim) if d not in layout.grippers]
    torch.testing.assert_close(out["rts", "prior"][..., arm], own[..., arm])
    lo, hi = layout.gripper_low, layout.gripper_high
    torch.testing.assert_close(out["rts", "prior"][..., layout.grippers],
                               own[..., layout.grippers].clamp(lo, hi))
    assert parameter_hash(frozen) == before
