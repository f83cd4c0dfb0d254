"""Reference-policy training and checkpoints: loss goes down, round trip, malformed files."""

import pickle

import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.envs import AlohaBimanualEnv, record_demos
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import RetrieveThenSteerPolicy
from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig, parameter_hash
from rts_torchrl.policies.training import TrainConfig, build_training_buffer, train_reference_policy


class Wiggle:
    def reset(self, td, *, seed=None):
        self.pose, self.t = td["observation", "state"].clone(), 0

    def __call__(self, td):
        a = self.pose.clone()
        a[0] += 0.2 * torch.sin(torch.tensor(self.t / 3.0))
        self.t += 1
        return a


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "tiny"

    def make_env():
        return AlohaBimanualEnv("transfer_cube", cameras=("top",), image_size=(32, 32), max_steps=16)

    record_demos(make_env, Wiggle(), 2, out, keep_failures=True, progress=False)
    return out


def tiny_config(data, out, **kw):
    return TrainConfig(data=str(data), out=str(out), cameras=["top"], chunk_size=4, d_model=32,
                       num_layers=1, channels=8, batch_size=16, lr=3e-3, log_every=1, save_every=1000,
                       **kw)


def test_chunk_targets_follow_the_demo_actions(tiny_dataset, tmp_path):
    from rts_torchrl.envs import DemoDataset

    data = DemoDataset(tiny_dataset)
    buffer, stats = build_training_buffer(data, tiny_config(tiny_dataset, tmp_path / "p.pt"))
    rows = buffer.storage.get(slice(0, len(buffer)))
    actions = data.episode(0)["action"]
    # row t of episode 0 holds a[t:t+4], the last action repeated past the end (and flagged)
    assert torch.equal(rows["chunk"][3], actions[3:7])
    assert torch.equal(rows["chunk"][14], torch.stack([actions[14], actions[15], actions[15], actions[15]]))
    assert rows["pad"][14].tolist() == [False, False, True, True]
    assert torch.allclose(stats["action_mean"], torch.cat([data.episode(i)["action"] for i in range(2)]).mean(0))


def _fixed_loss(policy, rows):
    """The loss on every sample with one fixed draw of noise and times."""
    with torch.no_grad():
        return float(policy.loss(rows, rows["chunk"], rows["pad"], generator=torch.Generator().manual_seed(0)))


def test_training_reduces_the_loss(tiny_dataset, tmp_path):
    from rts_torchrl.envs import DemoDataset

    cfg = tiny_config(tiny_dataset, tmp_path / "p.pt", steps=0)
    train_reference_policy(cfg, progress=False)  # saves the untrained, normalised policy
    before = ReferenceVLA.load(tmp_path / "p.pt")
    buffer, _ = build_training_buffer(DemoDataset(tiny_dataset), cfg)
    rows = buffer.storage.get(slice(0, len(buffer)))
    summary = train_reference_policy(tiny_config(tiny_dataset, tmp_path / "p.pt", steps=80), progress=False)
    after = ReferenceVLA.load(tmp_path / "p.pt")
    assert summary["steps"] == 80
    assert _fixed_loss(after, rows) < 0.5 * _fixed_loss(before, rows)


def test_checkpoint_round_trip_gives_identical_actions(tiny_dataset, tmp_path):
    train_reference_policy(tiny_config(tiny_dataset, tmp_path / "p.pt", steps=3), progress=False)
    a, b = ReferenceVLA.load(tmp_path / "p.pt"), ReferenceVLA.load(tmp_path / "p.pt")
    assert parameter_hash(a) == parameter_hash(b)
    env = AlohaBimanualEnv("transfer_cube", cameras=("top",), image_size=(32, 32), seed=0)
    td = env.reset().unsqueeze(0)
    noise = torch.randn(1, 4, 14)
    outs = []
    for policy in (a, b):
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(8, 4, 14), sampler="flow_euler")
        outs.append(rts(td.clone().set(("rts", "noise"), noise))["vla_action", "chunk"])
    assert torch.equal(outs[0], outs[1])


def test_malformed_checkpoints_fail_clearly_and_load_nothing(tmp_path):
    good = ReferenceVLA(ReferenceVLAConfig(image_size=(32, 32), chunk_size=4, d_model=32, num_heads=2))
    ckpt = good.checkpoint()
    missing = dict(ckpt)
    del missing["state_dict"]
    torch.save(missing, tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="lacks the 'state_dict'"):
        ReferenceVLA.load(tmp_path / "missing.pt")
    wrong = good.checkpoint()
    wrong["state_dict"] = dict(wrong["state_dict"])
    wrong["state_dict"]["action_out.weight"] = torch.zeros(3, 3)
    torch.save(wrong, tmp_path / "wrong.pt")
    with pytest.raises(ValueError, match="wrong shapes"):
        ReferenceVLA.load(tmp_path / "wrong.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("this must never run",))

    with open(tmp_path / "pickled.pt", "wb") as f:
        pickle.dump({"format": ReferenceVLA.CHECKPOINT_FORMAT, "payload": Evil()}, f)
    with pytest.raises(ValueError, match="weights-only"):
        ReferenceVLA.load(tmp_path / "pickled.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a"):
        ReferenceVLA.load(tmp_path / "other.pt")


def test_policy_parameters_unchanged_by_rts_decisions():
    policy = ReferenceVLA(ReferenceVLAConfig(image_size=(32, 32), chunk_size=4, d_model=32, num_heads=2))
    before = parameter_hash(policy)
    memory = SuccessMemory(32, 4, 14)  # 2x2 token grid -> 1x1 after pooling, C=32
    rts = RetrieveThenSteerPolicy(policy, memory)
    gen = torch.Generator().manual_seed(0)
    for i in range(30):
        td = TensorDict({("observation", "image", "top"): torch.randint(0, 255, (1, 3, 32, 32), generator=gen,
                                                                          dtype=torch.uint8),
                         ("observation", "state"): torch.randn(1, 14, generator=gen)}, batch_size=[1])
        out = rts(td)
        memory.extend(out["rts", "key"], out["vla_action", "chunk"], episode=i // 5)
    assert len(memory) == 30
    assert parameter_hash(policy) == before


def test_periodic_evaluation_runs_the_policy_in_the_env_and_keeps_training(tiny_dataset, tmp_path):
    from rts_torchrl.deploy.evaluate import evaluate_policy

    calls = []

    def evaluate(policy, *, task, action_mode, episodes, execute, shift):
        calls.append((task, action_mode, episodes, execute, shift, policy.training,
                      any(p.requires_grad for p in policy.parameters())))
        return evaluate_policy(policy, task=task, action_mode=action_mode, episodes=episodes,
                               execute=execute, shift=shift, progress=False)

    cfg = tiny_config(tiny_dataset, tmp_path / "p.pt", steps=4, eval_every=2, eval_episodes=1,
                      eval_execute=4, eval_shift="default")
    summary = train_reference_policy(cfg, evaluate=evaluate, progress=False)
    assert [e["step"] for e in summary["evaluations"]] == [2, 4]
    assert all(0.0 <= e["success_rate"] <= 1.0 for e in summary["evaluations"])
    # the task's default shift, resolved by the registry; a frozen copy is evaluated
    assert calls == [("transfer_cube", "joint", 1, 4, {"layout": 0.3}, False, False)] * 2
    # the evaluation runs a frozen copy: training goes on exactly as without evaluation
    plain = train_reference_policy(tiny_config(tiny_dataset, tmp_path / "q.pt", steps=4),
                                   progress=False)
    assert [e["loss"] for e in summary["log"]] == [e["loss"] for e in plain["log"]]
    assert parameter_hash(ReferenceVLA.load(tmp_path / "p.pt")) == parameter_hash(
        ReferenceVLA.load(tmp_path / "q.pt"))
    # an in-memory policy needs no checkpoint file; its own chunk bounds execute
    with pytest.raises(ValueError, match="execute=5 exceeds the chunk size 4 of the policy"):
        evaluate_policy(ReferenceVLA.load(tmp_path / "p.pt"), action_mode="joint", execute=5)
    with pytest.raises(ValueError, match="eval_shift"):
        train_reference_policy(tiny_config(tiny_dataset, tmp_path / "q.pt", steps=1,
                                           eval_shift="fog"), progress=False)
    with pytest.raises(ValueError, match="needs an evaluate callable"):
        train_reference_policy(tiny_config(tiny_dataset, tmp_path / "q.pt", steps=1, eval_every=1),
                               progress=False)


def test_train_config_names_the_bad_field():
    for field, value in (("steps", -1), ("batch_size", 0), ("kind", "gan"), ("lr", 0.0),
                         ("cameras", []), ("eval_every", -2), ("max_episodes", 0)):
        with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
            TrainConfig(**{field: value})


def test_token_shape_sizes_the_retrieval_key():
    from rts_torchrl.modules import RetrievalKeyEncoder

    policy = ReferenceVLA(ReferenceVLAConfig(cameras=("top", "left_wrist"), image_size=(96, 128),
                                             chunk_size=4, d_model=32, num_heads=2, channels=8))
    assert policy.token_shape == (2, 6, 8, 8)
    td = TensorDict({("observation", "image", "top"): torch.zeros(1, 3, 96, 128, dtype=torch.uint8),
                     ("observation", "image", "left_wrist"): torch.zeros(1, 3, 96, 128, dtype=torch.uint8),
                     ("observation", "state"): torch.zeros(1, 14)}, batch_size=[1])
    assert tuple(policy.encode(td)["tokens"].shape[1:]) == policy.token_shape
    assert RetrievalKeyEncoder.key_dim(policy.token_shape) == 2 * 3 * 4 * 8


def test_a_diffusion_policy_starts_from_a_flow_policys_weights(tiny_dataset, tmp_path):
    train_reference_policy(tiny_config(tiny_dataset, tmp_path / "flow.pt", steps=2), progress=False)
    flow = ReferenceVLA.load(tmp_path / "flow.pt")
    cfg = tiny_config(tiny_dataset, tmp_path / "diff.pt", steps=0, kind="diffusion",
                      beta_schedule="squaredcos_cap_v2", init_from=str(tmp_path / "flow.pt"))
    train_reference_policy(cfg, progress=False)
    diffusion = ReferenceVLA.load(tmp_path / "diff.pt")
    assert diffusion.kind == "diffusion" and diffusion.config.beta_schedule == "squaredcos_cap_v2"
    for name, value in flow.state_dict().items():
        if name != "_alphas_cumprod":  # every weight carries over, the schedule is the new one
            assert torch.equal(diffusion.state_dict()[name], value), name
    # the cosine schedule is diffusers' squaredcos_cap_v2
    from diffusers import DDPMScheduler

    reference = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    torch.testing.assert_close(diffusion.alphas_cumprod, reference.alphas_cumprod)
    # another architecture is still refused
    with pytest.raises(ValueError, match="differs from the requested"):
        train_reference_policy(TrainConfig(data=str(tiny_dataset), out=str(tmp_path / "x.pt"),
                                           chunk_size=4, d_model=64, num_layers=1, channels=8,
                                           steps=0, init_from=str(tmp_path / "flow.pt")),
                               progress=False)
    with pytest.raises(ValueError, match="beta_schedule"):
        ReferenceVLAConfig(beta_schedule="sigmoid")


def test_another_tasks_policy_starts_from_these_weights(tiny_dataset, tmp_path):
    def make_env():
        return AlohaBimanualEnv("insertion", cameras=("top",), image_size=(32, 32), max_steps=16)

    record_demos(make_env, Wiggle(), 1, tmp_path / "insertion", keep_failures=True, progress=False)
    train_reference_policy(tiny_config(tiny_dataset, tmp_path / "cube.pt", steps=2), progress=False)
    train_reference_policy(tiny_config(tmp_path / "insertion", tmp_path / "peg.pt", steps=0,
                                       init_from=str(tmp_path / "cube.pt")), progress=False)
    cube, peg = ReferenceVLA.load(tmp_path / "cube.pt"), ReferenceVLA.load(tmp_path / "peg.pt")
    assert cube.config.instructions != peg.config.instructions  # one each, another task's
    assert torch.equal(cube.instruction_emb.weight, peg.instruction_emb.weight)
    assert torch.equal(cube.expert.layers[0].linear1.weight, peg.expert.layers[0].linear1.weight)
    # the normalization is the new task's: the old one would put its actions far out
    from rts_torchrl.envs import DemoDataset

    _, own = build_training_buffer(DemoDataset(tmp_path / "insertion"),
                                   tiny_config(tmp_path / "insertion", tmp_path / "x.pt"))
    expected = ReferenceVLA(peg.config)
    expected.set_normalization(**own)
    own = {name: expected.state_dict()[name] for name in own}
    assert all(torch.equal(peg.state_dict()[name], value) for name, value in own.items())
    cube.set_normalization(**{name: value + 1.0 for name, value in own.items()})  # another task's
    cube.save(tmp_path / "far.pt")
    train_reference_policy(tiny_config(tmp_path / "insertion", tmp_path / "peg2.pt", steps=0,
                                       init_from=str(tmp_path / "far.pt")), progress=False)
    peg2 = ReferenceVLA.load(tmp_path / "peg2.pt")
    for name, value in own.items():
        assert torch.equal(peg2.state_dict()[name], value), name
    assert torch.equal(cube.expert.layers[0].linear1.weight, peg2.expert.layers[0].linear1.weight)
