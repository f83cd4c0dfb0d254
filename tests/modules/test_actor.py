"""ChunkExecutionActor: the executed slice, the latency and a fixed set of kept entries."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import MultiAction, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import FlowMatchingPolicy

from rts_torchrl.keys import LATENCY_KEY
from rts_torchrl.keys import LATENCY_KEY as SCHEMA_LATENCY_KEY
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import RetrieveThenSteerPolicy
from rts_torchrl.modules.actor import ChunkExecutionActor
from rts_torchrl.policies import FlowMatchingPolicyAdapter

OBS, H, A = 5, 4, 2
KEPT = {"action", ("vla_action", "chunk"), ("rts", "key"), ("rts", "has_prior"), ("rts", "t0"),
        ("rts", "latency")}


def frozen(obs_dim=OBS, action_dim=A, in_keys=None, seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim + H * action_dim + 1, 32), torch.nn.Tanh(),
                              torch.nn.Linear(32, H * action_dim))
    kwargs = {} if in_keys is None else {"in_keys": in_keys}
    actor = FlowMatchingPolicy(net, action_dim=H * action_dim, num_steps=8, **kwargs)
    return FlowMatchingPolicyAdapter(actor, H, action_dim)


def memory_at(obs, action_dim=A):
    """Five entries near ``obs`` (they pass the gate); the last chunk disagrees (DTW drops it)."""
    base = torch.linspace(-0.8, 0.8, H * action_dim).reshape(H, action_dim)
    chunks = torch.stack([base, base + 0.01, base - 0.01, base + 0.02, -base])
    memory = SuccessMemory(obs.shape[-1], H, action_dim)
    gen = torch.Generator().manual_seed(0)
    memory.extend(obs.expand(5, -1) + 0.01 * torch.randn(5, obs.shape[-1], generator=gen), chunks,
                  episode=torch.arange(5))
    return memory


def rts_actor(memory, execute=3, **kwargs):
    rts = RetrieveThenSteerPolicy(frozen(), memory, k=5, gamma_sim=0.5, **kwargs)
    return ChunkExecutionActor(rts, execute)


def inputs(obs, noise):
    return TensorDict({"observation": obs, ("rts", "noise"): noise}, batch_size=obs.shape[:1])


def test_latency_key_lives_in_the_schema():
    assert LATENCY_KEY is SCHEMA_LATENCY_KEY == ("rts", "latency")


@pytest.mark.parametrize("filled", [True, False])
def test_keeps_the_default_entries_and_drops_the_rest(filled):
    first = torch.randn(OBS)
    obs, noise = torch.stack([first, -first]), torch.randn(2, H, A)  # the second matches nothing
    actor = rts_actor(memory_at(obs[0]) if filled else SuccessMemory(OBS, H, A))
    assert set(actor.out_keys) == KEPT
    # select_out_keys keeps the full list: the action, everything the policy writes, the latency
    assert set(actor.out_keys_source) == KEPT | set(actor.policy.out_keys)
    td = inputs(obs, noise)
    out = actor(td.clone())
    # the inputs stay, the kept entries are added, the intermediates are gone
    assert set(out.keys(True, True)) == KEPT | set(td.keys(True, True))
    reference = actor.policy(td.clone())
    assert torch.equal(out["vla_action", "chunk"], reference["vla_action", "chunk"])
    assert torch.equal(out["action"], reference["vla_action", "chunk"][:, :3])
    assert torch.equal(out["rts", "t0"], reference["rts", "t0"])
    assert torch.equal(out["rts", "has_prior"], reference["rts", "has_prior"])
    assert out["rts", "has_prior"].tolist() == [filled, False]
    assert out["rts", "latency"].dtype == torch.float64 and (out["rts", "latency"] > 0).all()


def test_keep_more_entries():
    obs = torch.randn(1, OBS)
    actor = ChunkExecutionActor(RetrieveThenSteerPolicy(frozen(), memory_at(obs[0]), gamma_sim=0.5),
                                2, keep=(*ChunkExecutionActor.KEEP, "confidence", "dtw_r"))
    out = actor(inputs(obs, torch.randn(1, H, A)))
    assert set(actor.out_keys) == KEPT | {("rts", "confidence"), ("rts", "dtw_r")}
    assert out["rts", "dtw_r"].shape == (1, 10) and ("rts", "sims") not in out.keys(True)


def test_keep_errors():
    rts = RetrieveThenSteerPolicy(frozen(), SuccessMemory(OBS, H, A), use_dtw=False)
    with pytest.raises(ValueError, match="not keys of the actor"):
        ChunkExecutionActor(rts, 2, keep=("action", "plan"))
    with pytest.raises(ValueError, match="dtw_r"):
        ChunkExecutionActor(rts, 2, keep=("action", "dtw_r"))
    with pytest.raises(ValueError, match="execute"):
        ChunkExecutionActor(rts, H + 1)
    with pytest.raises(TypeError, match="RetrieveThenSteerPolicy"):
        ChunkExecutionActor(rts.policy, 2)


def every_key(actor, namespace):
    return {name: (namespace, name) for name, value in dataclasses.asdict(actor.tensor_keys).items()
            if value is not None}


@pytest.mark.parametrize("filled", [True, False])
def test_renaming_every_key(filled):
    obs, noise = torch.randn(2, OBS), torch.randn(2, H, A)
    memory = memory_at(obs[0]) if filled else SuccessMemory(OBS, H, A)
    reference = rts_actor(memory)
    actor = rts_actor(memory)
    renames = every_key(actor, "deploy")
    assert {"action", "latency", "t0", "key", "tokens", "cand_actions"} <= set(renames)
    actor.set_keys(**renames)
    # renames travel: the policy and its stages hold the new names
    assert actor.policy.tensor_keys.t0 == ("deploy", "t0")
    assert actor.policy.guidance.tensor_keys.t0 == ("deploy", "t0")
    assert actor.policy.key_encoder.tensor_keys.key == ("deploy", "key")
    assert set(actor.out_keys) == {("deploy", n) for n in ChunkExecutionActor.KEEP}
    td = TensorDict({"observation": obs, ("deploy", "noise"): noise}, [2])
    out = actor(td.clone())
    assert set(out.keys(True, True)) == set(actor.out_keys) | set(td.keys(True, True))
    assert not any(key[0] in ("rts", "vla_action") for key in out.keys(True, True) if isinstance(key, tuple))
    assert "action" not in out.keys()
    expected = reference(inputs(obs, noise))
    for name in ChunkExecutionActor.KEEP:
        if name != "latency":
            assert torch.equal(out["deploy", name], expected.get(getattr(reference.tensor_keys, name))), name
    assert out["deploy", "latency"].shape == (2,)
    if filled:
        assert out["deploy", "has_prior"][0] and out["deploy", "t0"][0] < 1


def test_renaming_a_dropped_key_keeps_the_selection():
    actor = rts_actor(SuccessMemory(OBS, H, A))
    actor.set_keys(tokens=("scratch", "tokens"), sims=("scratch", "sims"))
    assert set(actor.out_keys) == KEPT
    assert ("scratch", "tokens") in actor.out_keys_source
    out = actor(inputs(torch.randn(2, OBS), torch.randn(2, H, A)))
    assert "scratch" not in out.keys() and ("rts", "tokens") not in out.keys(True)
    actor.set_keys(tokens=None)
    assert actor.policy.tensor_keys.tokens == ("rts", "tokens") and set(actor.out_keys) == KEPT


def test_set_keys_unknown_name_changes_nothing():
    actor = rts_actor(SuccessMemory(OBS, H, A))
    with pytest.raises(ValueError, match="valid keys"):
        actor.set_keys(t0="x", latency="y", nope="z")
    assert actor.tensor_keys.t0 == ("rts", "t0") == actor.policy.tensor_keys.t0
    assert actor.tensor_keys.latency == ("rts", "latency")


@pytest.mark.parametrize("filled", [True, False])
def test_collector_rollouts_hold_the_renamed_entries(filled):
    # TorchRL's Collector on ToyVLAEnv stepping the executed slice with MultiAction
    state_dim, execute = 4, 2
    policy = frozen(obs_dim=state_dim, in_keys=[("observation", "state")])
    memory = (memory_at(torch.randn(state_dim), action_dim=A) if filled
              else SuccessMemory(state_dim, H, A))
    rts = RetrieveThenSteerPolicy(policy, memory, k=5, gamma_sim=-1.0,
                                  generator=torch.Generator().manual_seed(0))
    actor = ChunkExecutionActor(rts, execute)
    actor.set_keys(**every_key(actor, "deploy"))
    env = TransformedEnv(ToyVLAEnv(action_dim=A, state_dim=state_dim, batch_size=[2], seed=0),
                         MultiAction(action_key="action", chunk_key=actor.tensor_keys.action))
    collector = Collector(env, actor, frames_per_batch=6, total_frames=6, trust_policy=True,
                          use_buffers=False, auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    keys = set(batch.keys(True, True))
    assert {("deploy", n) for n in ChunkExecutionActor.KEEP} <= keys
    assert not any(isinstance(k, tuple) and k[0] in ("rts", "vla_action") for k in keys)
    deploy = batch.get("deploy")
    assert set(deploy.keys()) == set(ChunkExecutionActor.KEEP)
    assert deploy["action"].shape[-2:] == (execute, A)
    assert torch.equal(deploy["action"], deploy["action_chunk"][..., :execute, :])
    assert bool(deploy["has_prior"].all()) == filled
    # the env executed the slice: its state echoes the last action of each slice
    torch.testing.assert_close(batch["next", "observation", "state"][..., :A],
                               deploy["action"][..., -1, :])
