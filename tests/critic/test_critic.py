"""Pairwise progress critic: labels of sampled pairs, training, checkpoints, estimator use."""

import pickle
from pathlib import Path

import pytest
import torch

from rts_torchrl.critic import (
    CriticProgress,
    PairwiseProgressCritic,
    PairwiseProgressCriticConfig,
)
from rts_torchrl.critic.evaluation import discriminator_metrics, precision_recall_curve
from rts_torchrl.critic.training import (
    DemoFrames,
    TrainCriticConfig,
    critic_loss,
    sample_pairs,
    train_progress_critic,
)
from rts_torchrl.memory import SuccessMemory, calibrate_episode

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "transfer_cube_critic.pt"


def tiny_config(**kw):
    kw = {"image_size": (32, 32), "channels": 8, "feature_dim": 8, "hidden_dim": 32, **kw}
    return PairwiseProgressCriticConfig(**kw)


def moving_square_demos(episodes=3, length=24, size=32):
    """Synthetic demos: a white square sliding left to right (progress = its position)."""
    frames = torch.zeros(episodes * length, 3, size, size, dtype=torch.uint8)
    for e in range(episodes):
        for t in range(length):
            x = round(t * (size - 6) / (length - 1))
            y = 4 + 6 * e
            frames[e * length + t, :, y : y + 6, x : x + 6] = 255
    return DemoFrames({"top": frames}, [length] * episodes)


# --------------------------------------------------------------------- the critic
def test_critic_is_antisymmetric_bounded_and_zero_on_static_pairs():
    torch.manual_seed(0)
    critic = PairwiseProgressCritic(tiny_config(cameras=("top", "wrist"), downsample=(1, 2)))
    a = {"top": torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8),
         "wrist": torch.rand(4, 3, 32, 32)}
    b = {"top": torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8),
         "wrist": torch.rand(4, 3, 32, 32)}
    with torch.no_grad():
        ab, ba, aa = critic(a, b), critic(b, a), critic(a, a)
    torch.testing.assert_close(ab, -ba)
    assert (aa == 0).all()
    assert ab.abs().max() <= 100.0


def test_bad_inputs_fail_clearly():
    critic = PairwiseProgressCritic(tiny_config(instructions=("do it",)))
    x = torch.zeros(2, 3, 32, 32)
    with pytest.raises(ValueError, match=r"frames must be \[N, 3, 32, 32\]"):
        critic(torch.zeros(2, 3, 16, 16), torch.zeros(2, 3, 16, 16))
    with pytest.raises(KeyError, match="cameras \\['top'\\] missing"):
        critic({"left": x}, {"left": x})
    with pytest.raises(ValueError, match="unknown instruction"):
        critic(x, x, "do something else")
    with pytest.raises(ValueError, match="downsample"):
        PairwiseProgressCriticConfig(cameras=("top", "left"), downsample=(1,))
    two = PairwiseProgressCritic(tiny_config(cameras=("top", "left")))
    with pytest.raises(TypeError, match="mapping"):
        two(x, x)


# ------------------------------------------------------------------ pair sampling
def test_sampled_labels_follow_the_equation():
    demos = moving_square_demos(episodes=3, length=24)
    cfg = TrainCriticConfig(near_gap=5, far_fraction=0.3, end_fraction=0.2, static_fraction=0.1)
    pairs = sample_pairs(demos, 2000, cfg, torch.Generator().manual_seed(0))
    episode = torch.div(pairs["first"], 24, rounding_mode="floor")
    assert torch.equal(episode, torch.div(pairs["second"], 24, rounding_mode="floor"))
    i, j = pairs["first"] - 24 * episode, pairs["second"] - 24 * episode
    T = 23  # the last frame of each episode stands for completion
    expected = torch.tensor([100.0 * (jj - ii) / (T - min(ii, jj)) if ii != jj else 0.0
                             for ii, jj in zip(i.tolist(), j.tolist())])
    torch.testing.assert_close(pairs["label"], expected)
    static = pairs["static"]
    assert (i[static] == j[static]).all() and (pairs["label"][static] == 0).all()
    assert 0.05 < static.float().mean() < 0.15
    ends = (torch.maximum(i, j) == T) & ~static
    assert (pairs["label"][ends & (j > i)] == 100.0).all()
    assert (pairs["label"][j < i] < 0).all() and 0.35 < (j < i).float().mean() < 0.5
    near = (j - i).abs()[~static & ~ends]
    assert near.min() >= 1 and (near <= 5).float().mean() > 0.6


def test_failure_episodes_are_labelled_from_their_progress():
    from rts_torchrl.critic.data import failure_progress, progress_pair_labels

    ok = moving_square_demos(episodes=2, length=24)
    stalled = failure_progress({"mode": "miss"}, 30, t_ref=23, t_close=10)  # stops rising at 10
    bad = DemoFrames({"top": torch.zeros(30, 3, 32, 32, dtype=torch.uint8)}, [30], [False], stalled)
    demos = DemoFrames.concat([ok, bad])
    cfg = TrainCriticConfig(near_gap=6, failure_fraction=0.4, static_fraction=0.0)
    pairs = sample_pairs(demos, 2000, cfg, torch.Generator().manual_seed(0))
    fail = pairs["failure"]
    assert 0.3 < fail.float().mean() < 0.5 and (pairs["first"][fail] >= 48).all()
    p = demos.progress
    expected = progress_pair_labels(p[pairs["first"][fail]], p[pairs["second"][fail]])
    torch.testing.assert_close(pairs["label"][fail], expected)
    both_after = (pairs["first"] >= 48 + 10) & (pairs["second"] >= 48 + 10)
    assert (pairs["label"][both_after] == 0).all()  # no progress once off the successful path
    # a failed episode never supplies a "completion" pair
    assert (pairs["label"][fail] < 100).all()


def test_training_reduces_the_loss_in_a_few_steps():
    torch.manual_seed(0)
    demos = moving_square_demos()
    critic = PairwiseProgressCritic(tiny_config())
    cfg = TrainCriticConfig(near_gap=8)
    pairs = sample_pairs(demos, 64, cfg, torch.Generator().manual_seed(1))
    opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
    with torch.no_grad():
        before = critic_loss(critic, demos, pairs, 0, None).item()
    gen = torch.Generator().manual_seed(2)
    for _ in range(40):
        loss = critic_loss(critic, demos, sample_pairs(demos, 32, cfg, gen), 1, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = critic_loss(critic, demos, pairs, 0, None).item()
    assert after < 0.5 * before


# ------------------------------------------------------------------- checkpoints
def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    critic = PairwiseProgressCritic(tiny_config(cameras=("top", "wrist"), downsample=(1, 2),
                                                instructions=("a", "b")))
    path = tmp_path / "critic.pt"
    critic.save(path, extra={"note": "x"})
    loaded = PairwiseProgressCritic.load(path)
    assert loaded.config == critic.config and loaded.extra == {"note": "x"}
    a = {c: torch.rand(3, 3, 32, 32) for c in ("top", "wrist")}
    b = {c: torch.rand(3, 3, 32, 32) for c in ("top", "wrist")}
    with torch.no_grad():
        assert torch.equal(critic(a, b, "b"), loaded(a, b, "b"))


@pytest.fixture()
def saved(tmp_path):
    path = tmp_path / "critic.pt"
    PairwiseProgressCritic(tiny_config()).save(path)
    return path, torch.load(path, weights_only=True)


def test_missing_entries_fail_clearly(saved, tmp_path):
    _, ckpt = saved
    for key in ("config", "state_dict"):
        bad = {k: v for k, v in ckpt.items() if k != key}
        torch.save(bad, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match=f"lacks the '{key}' entry"):
            PairwiseProgressCritic.load(tmp_path / "bad.pt")
    state = dict(ckpt["state_dict"])
    state.pop("head.0.weight")
    torch.save({**ckpt, "state_dict": state}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"missing=\['head.0.weight'\]"):
        PairwiseProgressCritic.load(tmp_path / "bad.pt")


def test_wrong_shapes_fail_clearly(saved, tmp_path):
    _, ckpt = saved
    state = dict(ckpt["state_dict"])
    state["head.0.weight"] = torch.zeros(3, 3)
    torch.save({**ckpt, "state_dict": state}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"wrong shapes=\['head.0.weight'\]"):
        PairwiseProgressCritic.load(tmp_path / "bad.pt")
    # a configuration that does not fit the weights
    torch.save({**ckpt, "config": {**ckpt["config"], "feature_dim": 9}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not match its configuration"):
        PairwiseProgressCritic.load(tmp_path / "bad.pt")
    torch.save({**ckpt, "config": {**ckpt["config"], "warp": 1}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad configuration"):
        PairwiseProgressCritic.load(tmp_path / "bad.pt")


class Payload:
    def __reduce__(self):
        return (print, ("this must never run",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_pickled_objects_and_other_files_are_refused(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"format": PairwiseProgressCritic.CHECKPOINT_FORMAT, "config": Payload()}, path)
    with pytest.raises(ValueError, match="not a loadable weights-only checkpoint"):
        PairwiseProgressCritic.load(path)
    assert "never run" not in capsys.readouterr().out
    (tmp_path / "p.pkl").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match="weights-only"):
        PairwiseProgressCritic.load(tmp_path / "p.pkl")
    torch.save({"format": "rts_torchrl.ReferenceVLA/1", "config": {}, "state_dict": {}}, path)
    with pytest.raises(ValueError, match="is not a rts_torchrl.PairwiseProgressCritic/1 checkpoint"):
        PairwiseProgressCritic.load(path)


# ------------------------------------------------------------- as an estimator
class Fixed(PairwiseProgressCritic):
    """A critic that reads progress p as the frame's mean brightness and returns the VLAC
    change 100 (p_b - p_a) / (1 - min(p_a, p_b)) (so accumulation recovers 100 p)."""

    def score(self, first, second, instruction_ids):
        a, b = first.squeeze(-1), second.squeeze(-1)
        return (100.0 * (b - a) / (1 - torch.minimum(a, b)).clamp_min(1e-6)).clamp(-100, 100)

    def encode(self, frames):
        views = self.views(frames)
        return views["top"].mean((1, 2, 3)).unsqueeze(-1)


def test_critic_progress_accepts_every_frame_format():
    est = CriticProgress(Fixed(tiny_config()))
    levels = [0, 102, 51, 255]
    frames = [torch.full((3, 32, 32), v, dtype=torch.uint8) for v in levels]
    expected = torch.tensor([40.0, -100 * 0.2 / 0.8, 100.0])
    for signal in (frames, torch.stack(frames), [{"top": f, "other": f} for f in frames],
                   {"top": torch.stack(frames)}):
        torch.testing.assert_close(est.deltas(signal), expected.float())
    with pytest.raises(KeyError, match="camera 'top'"):
        est.deltas([{"left": f} for f in frames])


def test_plugs_into_calibrate_episode_and_success_memory():
    est = CriticProgress(Fixed(tiny_config()))
    rising = [torch.full((3, 32, 32), v, dtype=torch.uint8) for v in (0, 100, 200, 255, 255)]
    cal = calibrate_episode(rising, 4, estimator=est, interval=2)
    assert cal.steps.tolist() == [0, 2, 4] and cal.accepted and cal.peak_step == 4
    memory = SuccessMemory(key_dim=3, horizon=2, action_dim=1, estimator=est, interval=1)
    for frames, accepted in ((rising, True), (rising[::-1], False), ([rising[0]] * 5, False)):
        for _ in range(4):
            memory.record_decision(torch.randn(3))
            memory.record_action(torch.zeros(1))
        cal = memory.commit(0, frames)
        assert cal.accepted is accepted
    assert len(memory) == 4  # the rising episode, decisions 0..3 (peak at the last frame)
    assert memory.stats()["episodes_rejected"] == 2


def test_train_progress_critic_end_to_end(tmp_path):
    import json

    from rts_torchrl.envs import AlohaBimanualEnv, record_demos

    class Wiggle:
        def reset(self, td, *, seed=None):
            self.pose, self.t = td["observation", "state"].clone(), 0

        def __call__(self, td):
            a = self.pose.clone()
            a[0] += 0.3 * self.t / 12
            self.t += 1
            return a

    def make_env():
        return AlohaBimanualEnv("transfer_cube", cameras=("top",), image_size=(32, 32), max_steps=12)

    data, failures = tmp_path / "demos", tmp_path / "failures"
    record_demos(make_env, Wiggle(), 3, data, keep_failures=True, progress=False)
    # stand-ins for successful demos: mark them successful in the manifest
    manifest = json.loads((data / "manifest.json").read_text())
    for e in manifest["episodes"]:
        e["success"] = True
    (data / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "critic.pt"
    kw = dict(cameras=["top"], downsample=[], steps=6, batch_size=8, channels=8, feature_dim=8,
              hidden_dim=16, val_episodes=1,
              log_every=2, eval_every=4, progress=False)
    # a failed episode without a scripted fault cannot be labelled
    record_demos(make_env, Wiggle(), 2, failures, seed=7, keep_failures=True, progress=False)
    with pytest.raises(ValueError, match="has no failure plan"):
        train_progress_critic(data=str(data), failures=str(failures), out=str(out), **kw)
    manifest = json.loads((failures / "manifest.json").read_text())
    manifest["failure_plans"] = {"7": {"mode": "miss"}, "8": {"mode": "drop", "t_drop": 5}}
    (failures / "manifest.json").write_text(json.dumps(manifest))

    summary = train_progress_critic(data=str(data), failures=str(failures), out=str(out),
                                    val_failures=1, **kw)
    assert summary["steps"] == 6 and out.exists() and out.with_suffix(".json").exists()
    assert summary["train_failure_episodes"] == 1
    critic = PairwiseProgressCritic.load(out)
    assert critic.extra["val_seeds"] == [2] and critic.extra["step"] == 6
    assert critic.extra["failure_train_seeds"] == [7] and critic.extra["failure_val_seeds"] == [8]
    cal = summary["val_demo_calibration"]
    assert (cal["episodes"], cal["failures"]) == (1, 1)
    with pytest.raises(ValueError, match="cameras \\['left_wrist'\\] are not in"):
        train_progress_critic(data=str(data), out=str(out), cameras=["left_wrist"], progress=False)


@pytest.mark.skipif(not SHIPPED.exists(), reason="the shipped critic checkpoint is absent")
def test_shipped_critic_on_real_scripted_episodes():
    """Real frames (seed 60, not a training seed): the scripted handover is accepted, the same
    frames played backwards and a missed grasp followed by an empty handover are rejected.

    The scripted episodes run physics only (one servoed control step at a time, as the demos
    were recorded); their actions are then replayed ten at a time with the cameras on, so
    frames come at decision steps like a deployment's."""
    from rts_torchrl.critic.data import ScriptedFailureTransferCube
    from rts_torchrl.envs import AlohaBimanualEnv
    from rts_torchrl.envs.scripted import ScriptedTransferCube, run_episode

    est = CriticProgress.from_checkpoint(SHIPPED)
    physics = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=())
    env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=est.critic.config.cameras,
                           actions_per_step=10)

    def frames_of(policy, seed):
        actions = run_episode(physics, policy, seed=seed).actions
        pad = -len(actions) % 10
        actions = torch.cat([actions, actions[-1:].expand(pad, -1)])
        env.set_seed(seed)
        td = env.reset()
        frames = [td["observation", "image"].clone()]
        for k in range(0, len(actions), 10):
            td.set("action", actions[k : k + 10])
            td = env.step(td)["next"]
            frames.append(td["observation", "image"].clone())
            if bool(td["done"]):
                break
        return frames, bool(td["success"])

    class OnSeed:
        """run_episode resets without the seed: pass the episode's seed to the demonstrator."""

        def __init__(self, demo, seed):
            self.demo, self.seed = demo, seed

        def reset(self, td, *, seed=None):
            self.demo.reset(td, seed=self.seed)

        def __call__(self, td):
            return self.demo(td)

    success, ok = frames_of(ScriptedTransferCube(), 60)
    missing = ScriptedFailureTransferCube()
    missed, failed_ok = frames_of(OnSeed(missing, 60), 60)
    assert missing.fault["mode"] == "miss"
    assert ok and not failed_ok
    memory = SuccessMemory(key_dim=2, horizon=1, action_dim=1, estimator=est)
    for frames, accepted in ((success, True), (success[::-1], False), (missed, False)):
        for _ in range(len(frames) - 1):
            memory.record_decision(torch.randn(2))
            memory.record_action(torch.zeros(1))
        assert memory.commit(0, frames).accepted is accepted
    assert memory.stats()["episodes_committed"] == 1


# --------------------------------------------------------------- discriminator
def test_metrics_by_hand():
    m = discriminator_metrics(torch.tensor([True, True, True, False, False]),
                              torch.tensor([True, True, False, True, False]))
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 1, 1, 1)
    assert m["accuracy"] == pytest.approx(3 / 5) and m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 3) and m["f1"] == pytest.approx(2 / 3)
    curve = precision_recall_curve(torch.tensor([0.99, 0.5, 0.97, 0.1]),
                                   torch.tensor([True, False, True, True]))
    assert curve["eta"].tolist() == pytest.approx([0.99, 0.97, 0.5, 0.1])
    assert curve["precision"].tolist() == pytest.approx([1.0, 1.0, 2 / 3, 3 / 4])
    assert curve["recall"].tolist() == pytest.approx([1 / 3, 2 / 3, 2 / 3, 1.0])


def test_discriminator_on_a_recording_and_the_cli(tmp_path, monkeypatch):
    import json

    from rts_torchrl.critic import EvalCriticConfig, run_eval_critic
    from rts_torchrl.critic.evaluation import (
        ROLLOUTS_FORMAT,
        discriminator_scores,
        load_rollouts,
    )

    levels = [[0, 128, 255], [0, 64, 64, 0], [0, 255]]  # rises to the end / stalls / one jump
    frames = torch.cat([torch.tensor(v, dtype=torch.uint8) for v in levels])
    frames = frames.view(-1, 1, 1, 1).expand(-1, 3, 32, 32).contiguous()
    record = {"format": ROLLOUTS_FORMAT, "cameras": ["top"], "frames": {"top": frames},
              "offsets": torch.tensor([0, 3, 7, 9]), "stages": torch.zeros(9, dtype=torch.int64),
              "episodes": torch.tensor([0, 1, 2]), "success": torch.tensor([True, False, False]),
              "max_stage": torch.tensor([4, 0, 0]), "steps": torch.tensor([20, 30, 10]),
              "meta": {"shift": None}}
    torch.save(record, tmp_path / "rollouts.pt")
    loaded = load_rollouts(tmp_path)
    res = discriminator_scores(loaded, CriticProgress(Fixed(tiny_config())), interval=1)
    assert res["accepted"].tolist() == [True, False, True]
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=f"is not a {ROLLOUTS_FORMAT} recording"):
        load_rollouts(tmp_path / "bad.pt")

    ckpt = tmp_path / "critic.pt"
    PairwiseProgressCritic(tiny_config()).save(ckpt)
    monkeypatch.setattr(CriticProgress, "from_checkpoint",
                        classmethod(lambda cls, path, **kw: cls(Fixed(tiny_config()))))
    out = tmp_path / "eval.json"
    result = run_eval_critic(EvalCriticConfig(critic=str(ckpt), rollouts=str(tmp_path), out=str(out)))
    assert result["metrics"]["precision"] == pytest.approx(0.5)
    assert result["metrics"]["recall"] == pytest.approx(1.0)
    assert json.loads(out.read_text())["metrics"]["fp"] == 1
    with pytest.raises(ValueError, match="holds no recording; pass policy=CHECKPOINT"):
        run_eval_critic(EvalCriticConfig(critic=str(ckpt), rollouts=str(tmp_path / "none")))


def test_command_configs_name_the_bad_field():
    from rts_torchrl.critic import CriticFailuresConfig, EvalCriticConfig, TrainCriticConfig

    for make, match in ((lambda: TrainCriticConfig(batch_size=0), "TrainCriticConfig.batch_size"),
                        (lambda: TrainCriticConfig(far_fraction=2.0), "TrainCriticConfig.far_fraction"),
                        (lambda: TrainCriticConfig(downsample="1,x"), "TrainCriticConfig.downsample"),
                        (lambda: TrainCriticConfig(lr=0.0), "TrainCriticConfig.lr"),
                        (lambda: EvalCriticConfig(), "EvalCriticConfig.rollouts"),
                        (lambda: EvalCriticConfig(rollouts="r", interval=0), "EvalCriticConfig.interval"),
                        (lambda: EvalCriticConfig(rollouts="r", shift="fog"), "EvalCriticConfig.shift"),
                        (lambda: CriticFailuresConfig(), "CriticFailuresConfig.out"),
                        (lambda: CriticFailuresConfig(out="d", episodes=0), "CriticFailuresConfig.episodes")):
        with pytest.raises(ValueError, match=match):
            make()
    assert TrainCriticConfig(downsample="1,2,2").downsample == [1, 2, 2]


def test_critic_progress_declares_its_signal_and_cameras():
    est = CriticProgress(PairwiseProgressCritic(tiny_config(cameras=("top", "left_wrist"))))
    assert est.signal_key == ("observation", "image")
    assert est.cameras == ("top", "left_wrist")
    renamed = CriticProgress(est.critic, signal_key=("obs", "pixels"))
    assert renamed.signal_key == ("obs", "pixels") and CriticProgress.signal_key == ("observation", "image")


def test_failure_demonstrator_picks_its_fault_from_the_reset_seed():
    from rts_torchrl.critic.data import ScriptedFailureTransferCube, failure_plan
    from rts_torchrl.envs import AlohaBimanualEnv, Demonstrator
    from rts_torchrl.envs.scripted import ScriptedTransferCube

    env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=())
    env.set_seed(1)
    td = env.reset()
    demo = ScriptedFailureTransferCube()
    assert isinstance(demo, Demonstrator)
    with pytest.raises(ValueError, match="seed"):
        demo.reset(td)
    demo.reset(td, seed=1)
    assert demo.fault == failure_plan(1) and demo.fault["mode"] == "drop"
    plain = ScriptedTransferCube(gain=0.0, rot_gain=0.0)
    plain.reset(td)
    faulty = ScriptedFailureTransferCube(gain=0.0, rot_gain=0.0)
    faulty.reset(td, seed=1)
    t = demo.fault["t_drop"]
    planned = ScriptedTransferCube.actions(td["observation", "env_state"])
    # same plan up to the drop, then the right gripper opens
    for k in range(t):
        assert torch.equal(faulty(None), planned[k])
    rest = torch.stack([faulty(None) for _ in range(t, 400)])
    assert bool((rest[8:, 13] == 1.0).all()) and not torch.equal(rest[:, 13], planned[t:, 13])
