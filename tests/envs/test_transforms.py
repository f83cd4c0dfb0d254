"""SuccessMemoryWriter inside TransformedEnv, with TorchRL collectors and batched envs.

The environment here is a small TorchRL env whose stage follows a hand-written script per
episode, so the accepted prefix of every episode is known in advance: P = max stage / 4
(accepted iff the script reaches 4) and tau* = the first decision at the peak.
"""

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, SerialEnv, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from rts_torchrl.envs import SuccessMemoryWriter
from rts_torchrl.memory import SuccessMemory

A, H, D = 2, 6, 4


class StageScriptEnv(EnvBase):
    """Each episode follows ``scripts[k % len(scripts)]``: the stage after each step.

    A step executes ``n`` control actions (action ``[n, A]``; ``n = 1`` takes ``[A]``);
    the episode ends after the script's last stage, possibly inside a step
    (``executed_actions`` then says how many ran). The observation ``t`` counts control steps.
    """

    def __init__(self, scripts, n=3, control_steps=None):
        super().__init__(batch_size=())
        self.scripts, self.n = scripts, n
        self.control_steps = control_steps  # per episode: control steps before the end
        shape = (n, A) if n > 1 else (A,)
        self.action_spec = Bounded(-10.0, 10.0, shape=shape)
        self.observation_spec = Composite(
            t=Unbounded(shape=(1,)), stage=Unbounded(shape=(1,), dtype=torch.int64),
            executed_actions=Unbounded(shape=(1,), dtype=torch.int64))
        self.reward_spec = Unbounded(shape=(1,))
        self.episode, self.pos, self.t = -1, 0, 0

    def _obs(self, stage, executed):
        return TensorDict(t=torch.tensor([float(self.t)]), stage=torch.tensor([stage]),
                          executed_actions=torch.tensor([executed]))

    def _reset(self, td=None, **kwargs):
        self.episode += 1
        self.pos, self.t = 0, 0
        out = self._obs(0, 0)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, td):
        script = self.scripts[self.episode % len(self.scripts)]
        stage = script[self.pos]
        self.pos += 1
        last = self.pos == len(script)
        executed = self.n
        if last and self.control_steps is not None:
            executed = self.control_steps[self.episode % len(self.scripts)] - self.t
        self.t += executed
        out = self._obs(stage, executed)
        out.set("reward", torch.tensor([float(stage)]))
        out.set("done", torch.tensor([last]))
        out.set("terminated", torch.tensor([last]))
        out.set("truncated", torch.tensor([False]))
        return out

    def _set_seed(self, seed):
        pass


class CountingActor(TensorDictModuleBase):
    """Key = (t, 1, 0, 0) normalised later; chunk action j of a decision at t has value t + j."""

    in_keys = ["t"]
    out_keys = ["action", ("rts", "key"), ("vla_action", "chunk")]

    def __init__(self, n):
        super().__init__()
        self.n = n

    def forward(self, td):
        t = td["t"]  # [*B, 1]
        key = torch.cat([t, torch.ones_like(t), torch.zeros_like(t), torch.zeros_like(t)], -1)
        steps = t.unsqueeze(-1) + torch.arange(H).view(H, 1).expand(H, A)
        td.set(("rts", "key"), key)
        td.set(("vla_action", "chunk"), steps.float())
        td.set("action", steps[..., : self.n, :].float())
        return td


def key_of(t):
    return torch.nn.functional.normalize(torch.tensor([float(t), 1.0, 0.0, 0.0]), dim=-1)


def run(env, actor, frames):
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames,
                          trust_policy=True, use_buffers=False,
                          auto_register_policy_transforms=False)
    for _ in collector:
        pass
    collector.shutdown(close_env=False)


SCRIPTS = [
    [0, 1, 4, 4, 2],  # success; signal 0,0,1,4,4,2 -> tau* = decision 3
    [0, 1, 2, 1],  # failure (P = 0.5)
    [1, 2, 3, 4],  # success; signal 0,1,2,3,4: the peak is the final observation -> keep all
]


def test_writer_commits_exactly_the_accepted_prefixes():
    memory = SuccessMemory(D, H, A)
    commits = []
    env = TransformedEnv(StageScriptEnv(SCRIPTS, n=3),
                         SuccessMemoryWriter(memory, on_commit=lambda b, c: commits.append(c)))
    run(env, CountingActor(3), frames=5 + 4 + 4)
    assert [c.accepted for c in commits] == [True, False, True]
    # progress signal per decision = stage observed before it, plus the final one
    assert [c.calibration.peak_step for c in commits] == [3, 3, 4]
    assert [c.score for c in commits] == [1.0, 0.5, 1.0]
    data = memory.chronological()
    assert data["episode"].tolist() == [0, 0, 0, 0, 2, 2, 2, 2]
    assert data["step"].tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    # keys are the ones the policy used at those decisions (control steps 0, 3, 6, 9)
    expected_t = [0, 3, 6, 9] * 2
    assert torch.allclose(data["key"], torch.stack([key_of(t) for t in expected_t]))
    # windows are the executed actions from the decision on: value = control step index
    assert data["actions"][3, :, 0].tolist() == [9, 10, 11, 12, 13, 14]
    assert not data["pad_mask"][3].any()
    # the last decision of episode 2 (t = 9) runs past the episode end (12 control steps)
    assert data["actions"][7, :, 0].tolist() == [9, 10, 11, 11, 11, 11]
    assert data["pad_mask"][7].tolist() == [False] * 3 + [True] * 3
    assert memory.stats()["episodes_rejected"] == 1


def test_only_executed_actions_are_recorded_when_an_episode_ends_inside_a_step():
    memory = SuccessMemory(D, H, A)
    # [1, 4]: success at the second step, after only one of its three actions
    env = TransformedEnv(StageScriptEnv([[1, 4]], n=3, control_steps=[4]),
                         SuccessMemoryWriter(memory))
    run(env, CountingActor(3), frames=2)
    data = memory.chronological()
    assert len(data) == 2
    assert data["actions"][0, :, 0].tolist() == [0, 1, 2, 3, 3, 3]
    assert data["pad_mask"][0].tolist() == [False] * 4 + [True] * 2
    assert data["pad_mask"][1].tolist() == [False] + [True] * 5


def test_serial_env_batch_keeps_one_episode_buffer_per_env():
    memory = SuccessMemory(D, H, A, num_envs=2)
    env = TransformedEnv(SerialEnv(2, lambda: StageScriptEnv(SCRIPTS, n=3)),
                         SuccessMemoryWriter(memory))
    run(env, CountingActor(3), frames=2 * 13)
    data = memory.chronological()
    # both envs run the same scripts: two successes each, 4 + 4 entries per env
    assert len(data) == 16 and memory.stats()["episodes_committed"] == 4
    assert sorted(data["step"].tolist()) == sorted([0, 1, 2, 3] * 4)


def test_multistep_actor_wrapper_with_key_fn():
    memory = SuccessMemory(D, H, A)

    def key_fn(td):
        t = td["t"]
        return torch.cat([t, torch.ones_like(t), torch.zeros_like(t), torch.zeros_like(t)], -1)

    base = TensorDictModule(
        lambda t: (t.unsqueeze(-1) + torch.arange(H).view(H, 1).expand(H, A)).float(),
        in_keys=["t"], out_keys=[("vla_action", "chunk")])
    actor = MultiStepActorWrapper(base, n_steps=H, replan_interval=3)
    # one control action per TorchRL step; a decision every 3 steps
    script = [0, 0, 1, 1, 1, 4, 4]
    env = TransformedEnv(SerialEnv(1, lambda: StageScriptEnv([script], n=1)), InitTracker())
    env.append_transform(SuccessMemoryWriter(memory, key_fn=key_fn))
    run(env, actor, frames=len(script))
    data = memory.chronological()
    # decisions at control steps 0, 3, 6; stage before them 0, 1, 4 -> peak at decision 2
    assert data["step"].tolist() == [0, 1, 2]
    assert torch.allclose(data["key"], torch.stack([key_of(t) for t in (0, 3, 6)]))
    assert data["actions"][1, :, 0].tolist() == [3, 4, 5, 6, 6, 6]


def test_a_reset_before_done_discards_the_running_episode():
    memory = SuccessMemory(D, H, A)
    writer = SuccessMemoryWriter(memory)
    env = TransformedEnv(StageScriptEnv(SCRIPTS, n=3), writer)
    td = env.reset()
    td = env.step(CountingActor(3)(td))["next"]
    assert writer.num_decisions(0) == 1
    env.reset()
    assert writer.num_decisions(0) == 0 and memory.stats()["episodes_discarded"] == 1
    assert len(memory) == 0


def test_bad_inputs_fail_clearly():
    with pytest.raises(TypeError, match="SuccessMemory"):
        SuccessMemoryWriter(object())
    memory = SuccessMemory(D, H, A, num_envs=1)
    env = TransformedEnv(SerialEnv(2, lambda: StageScriptEnv(SCRIPTS, n=3)),
                         SuccessMemoryWriter(memory))
    td = CountingActor(3)(env.reset())
    with pytest.raises(ValueError, match="num_envs=2"):
        env.step(td)
    env.close()
    single = TransformedEnv(StageScriptEnv(SCRIPTS, n=3), SuccessMemoryWriter(SuccessMemory(D, H, A)))
    td = single.reset()
    td["action"] = torch.zeros(3, A)
    with pytest.raises(KeyError, match="retrieval key"):
        single.step(td)
    with pytest.raises(ValueError, match="valid keys"):
        SuccessMemoryWriter(SuccessMemory(D, H, A)).set_keys(bogus="x")


def test_parallel_env_batch_commits_in_the_main_process():
    from torchrl.envs import ParallelEnv

    memory = SuccessMemory(D, H, A, num_envs=2)
    env = TransformedEnv(
        ParallelEnv(2, functools.partial(StageScriptEnv, SCRIPTS, n=3), mp_start_method="fork"),
        SuccessMemoryWriter(memory))
    try:
        run(env, CountingActor(3), frames=2 * 13)
    finally:
        if not env.is_closed:
            env.close()
    data = memory.chronological()
    assert len(data) == 16 and memory.stats()["episodes_committed"] == 4
    assert data["actions"][3, :, 0].tolist() == [9, 10, 11, 12, 13, 14]


def test_writer_with_the_shipped_critic_accepts_a_scripted_success_from_frames():
    """Real env frames -> the learned critic at interval 10 -> the success is committed."""
    from pathlib import Path

    from rts_torchrl.critic import CriticProgress, PairwiseProgressCritic
    from rts_torchrl.envs import AlohaBimanualEnv
    from rts_torchrl.envs.demos import make_demonstrator

    root = Path(__file__).resolve().parents[2]
    critic = PairwiseProgressCritic.load(root / "checkpoints" / "transfer_cube_critic.pt")
    memory = SuccessMemory(D, 8, 14, estimator=CriticProgress(critic), interval=10)
    writer = SuccessMemoryWriter(memory, signal_key=("observation", "image"))
    env = TransformedEnv(AlohaBimanualEnv("transfer_cube", action_mode="ee",
                                          cameras=critic.config.cameras, seed=3), writer)
    demo = make_demonstrator("transfer_cube", "ee")
    td = env.reset()
    demo.reset(td)
    commits, decisions = [], 0
    writer.on_commit = lambda b, cal: commits.append(cal)
    while True:
        decisions += 1
        td["rts", "key"] = torch.randn(D)
        td["action"] = demo(td)
        td = env.step(td)["next"]
        if bool(td["done"]):
            break
    assert bool(td["success"])
    # frames were kept only at the evaluation times (every 10th decision), not every step
    (result,) = commits
    cal = result.calibration
    assert cal.steps[:3].tolist() == [0, 10, 20] and cal.accepted and cal.score >= 0.95
    # the peak is the final observation: every decision of the episode is kept
    assert cal.peak_step == decisions and len(memory) == decisions


class NestedDoneScriptEnv(StageScriptEnv):
    """StageScriptEnv whose done entries live under ``"robot"``: the done key is
    ``("robot", "done")`` and the partial-reset key ``("robot", "_reset")``."""

    def __init__(self, scripts, n=3):
        super().__init__(scripts, n=n)
        flags = {k: Categorical(2, shape=(1,), dtype=torch.bool)
                 for k in ("done", "terminated", "truncated")}
        self.full_done_spec = Composite(robot=Composite(**flags))

    def _step(self, td):
        out = super()._step(td)
        for k in ("done", "terminated", "truncated"):
            out.rename_key_(k, ("robot", k))
        return out


def test_writer_takes_done_and_reset_keys_from_the_parent_env():
    memory = SuccessMemory(D, H, A, num_envs=2)
    results = {0: [], 1: []}
    writer = SuccessMemoryWriter(memory, on_commit=lambda b, r: results[b].append(r))
    assert (writer.tensor_keys.done, writer.tensor_keys.reset) == ("done", "_reset")  # no parent
    # the two envs run the scripts in different orders, so their episodes end (and are
    # partially reset) at different steps
    rotated = [SCRIPTS[2], SCRIPTS[0], SCRIPTS[1]]
    env = TransformedEnv(
        SerialEnv(2, [functools.partial(NestedDoneScriptEnv, SCRIPTS),
                      functools.partial(NestedDoneScriptEnv, rotated)]),
        writer)
    assert writer.tensor_keys.done == ("robot", "done")
    assert writer.tensor_keys.reset == ("robot", "_reset")
    run(env, CountingActor(3), frames=2 * 13)
    # a reset of one env must not discard the other's running episode
    assert [r.accepted for r in results[0]] == [True, False, True]
    assert [r.accepted for r in results[1]] == [True, True, False]
    assert [r.written for r in results[0]] == [4, 0, 4]
    assert [r.written for r in results[1]] == [4, 4, 0]
    s = memory.stats()
    assert s["episodes_committed"] == 4 and s["episodes_rejected"] == 2
    assert s["episodes_discarded"] == 0 and len(memory) == 16


def test_renamed_done_key_wins_over_the_parent_env():
    writer = SuccessMemoryWriter(SuccessMemory(D, H, A)).set_keys(done=("robot", "terminated"))
    env = TransformedEnv(NestedDoneScriptEnv(SCRIPTS), writer)
    assert writer.tensor_keys.done == ("robot", "terminated")
    assert writer.tensor_keys.reset == ("robot", "_reset")  # not renamed: the parent's
    # a clone has its own keys and takes them from its own parent
    clone = writer.clone()
    clone.set_keys(reset="my_reset")
    other = TransformedEnv(StageScriptEnv(SCRIPTS), clone)
    assert (clone.tensor_keys.done, clone.tensor_keys.reset) == (("robot", "terminated"), "my_reset")
    assert writer.tensor_keys.reset == ("robot", "_reset")
    env.close()
    other.close()


def test_signal_key_defaults_to_the_estimators():
    from rts_torchrl.memory import EnvStageProgress

    assert SuccessMemoryWriter(SuccessMemory(D, H, A)).signal_key == "stage"
    success = SuccessMemory(D, H, A, estimator=EnvStageProgress(1, signal_key="success"))
    assert SuccessMemoryWriter(success).signal_key == "success"
    assert SuccessMemoryWriter(success, signal_key=("my", "flag")).signal_key == ("my", "flag")

    class Halves:
        def deltas(self, signal):
            return torch.full((len(signal) - 1,), 50.0)

    with pytest.raises(TypeError, match="signal_key"):
        SuccessMemoryWriter(SuccessMemory(D, H, A, estimator=Halves()))
    assert SuccessMemoryWriter(SuccessMemory(D, H, A, estimator=Halves()),
                               signal_key="stage").signal_key == "stage"


def test_the_memory_buffer_is_the_one_recorder_of_an_episode():
    memory = SuccessMemory(D, H, A)
    writer = SuccessMemoryWriter(memory)
    env = TransformedEnv(StageScriptEnv([[1, 2, 3, 4]], n=3), writer)
    td = env.reset()
    for _ in range(2):
        td = env.step(CountingActor(3)(td))["next"]
    buf = memory.buffers[0]
    # keys, executed actions and the stage observed at each decision, side by side
    assert buf.num_decisions == 2 and len(buf.actions) == 6
    assert [s.tolist() for s in buf.signals] == [[0], [1]]
    assert not hasattr(writer, "_signals")
    td = env.step(CountingActor(3)(td))["next"]
    td = env.step(CountingActor(3)(td))["next"]
    assert buf.num_decisions == 0 and memory.stats()["episodes_committed"] == 1
    assert len(memory) == 4


@pytest.mark.parametrize("bad", ["nan-key", "inf-action", "stage-out-of-range"])
@pytest.mark.parametrize("persisted", [False, True], ids=["ram", "memmap"])
def test_a_bad_value_of_one_env_records_nothing_of_the_step_for_any_env(tmp_path, bad, persisted):
    memory = SuccessMemory(D, H, A, num_envs=2, directory=tmp_path / "m" if persisted else None)
    env = TransformedEnv(SerialEnv(2, lambda: StageScriptEnv([[0, 1, 2, 4, 4]], n=3)),
                         SuccessMemoryWriter(memory))
    actor = CountingActor(3)
    td = env.step(actor(env.reset()))["next"]  # one clean step: both envs have a decision
    before = [(len(b.keys), len(b.actions), len(b.signals)) for b in memory.buffers]
    td = actor(td)
    if bad == "nan-key":
        td["rts", "key"][1, 2] = float("nan")
    elif bad == "inf-action":
        td["action"][1, 0, 1] = float("inf")
    else:
        td["stage"][1] = 7  # the estimator has 4 stages
    field = {"nan-key": "key", "inf-action": "action", "stage-out-of-range": "signal"}[bad]
    with pytest.raises(ValueError, match=f"{field}.*env 1 of the batched step"):
        env.step(td)
    # env 0's part of the step was not buffered either: the next commit stays aligned
    assert [(len(b.keys), len(b.actions), len(b.signals)) for b in memory.buffers] == before
    assert len(memory) == 0
    env.close()


def test_keys_are_normalised_without_overflow():
    memory = SuccessMemory(3, 1, 1)
    memory.extend(torch.tensor([[1e38, -1e38, 3e37]]), torch.zeros(1, 1, 1))
    memory.extend(torch.tensor([[1e300, 0.0, 0.0]], dtype=torch.float64), torch.zeros(1, 1, 1))
    keys = memory.keys()
    assert torch.allclose(keys.norm(dim=-1), torch.ones(2))
    assert torch.allclose(keys[0], torch.nn.functional.normalize(torch.tensor([1.0, -1.0, 0.3]), dim=0))
