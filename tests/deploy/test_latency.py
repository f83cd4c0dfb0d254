"""The comparable latency of `rts deploy`: base and RtS timed on the same replayed decisions.

Real components only: the shipped checkpoint, the ALOHA env, a memory filled by a real RtS
arm; the recording wrapper below only notes what each path was called on and forwards to
the real policy.
"""

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rts_torchrl.cli import main
from rts_torchrl.deploy.build import key_dim_of, make_env, make_memory, make_policy
from rts_torchrl.deploy.config import DeployConfig, LatencyConfig
from rts_torchrl.deploy.deployment import run_arm
from rts_torchrl.deploy.latency import DecisionSample, compare_latency, time_decisions
from rts_torchrl.envs import DecisionNoise
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules.actor import ChunkExecutionActor
from rts_torchrl.policies import ReferenceVLA

ROOT = Path(__file__).resolve().parents[2]
#: 3 decisions per episode; an unverified memory and an open gate, so RtS steers from the
#: second episode on
TINY = {"episodes": 2, "env": {"max_steps": 30}, "progress": False, "logger": "",
        "memory": {"verify": False, "truncate": False}, "guard": {"enabled": False},
        "rts": {"confidence": "paper", "gamma_sim": -1.0, "s_scale": 0.01,
                "policy_agreement": False}}


def _fingerprint(td: TensorDictBase) -> tuple:
    return (td.get(("observation", "state")).numpy().tobytes(),
            td.get(("rts", "noise")).numpy().tobytes())


class Recording(TensorDictModuleBase):
    """Forwards to ``policy`` and notes ``(name, fingerprint of the input)`` in ``log``."""

    def __init__(self, name, policy, log):
        super().__init__()
        self.name, self.policy, self.log = name, policy, log
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, td):
        self.log.append((self.name, _fingerprint(td)))
        return self.policy(td)


@pytest.fixture(scope="module")
def steered(tmp_path_factory):
    """A memory filled by a real RtS arm, its policy, the base policy and 5 decisions of a
    fresh RtS episode (observation and noise), kept by a DecisionSample on the actor."""
    cfg = DeployConfig.from_dict({**TINY, "out_dir": str(tmp_path_factory.mktemp("lat"))})
    frozen = ReferenceVLA.load(ROOT / cfg.checkpoint)
    memory = make_memory(cfg, frozen, 1)
    run_arm(cfg, frozen, "rts", memory=memory)
    rts = make_policy(cfg, frozen, memory, "rts")
    empty = SuccessMemory(key_dim_of(frozen), frozen.chunk_size, frozen.action_dim)
    base = make_policy(cfg, frozen, empty, "base")
    actor = ChunkExecutionActor(rts, cfg.execute)
    sample = DecisionSample(5, keys=[*rts.in_keys, rts.tensor_keys.noise], seed=0)
    handle = sample.attach(actor)
    env = make_env(cfg, frozen, transforms=[DecisionNoise((frozen.chunk_size, frozen.action_dim),
                                                          seed=99)])
    env.set_seed(123)
    td = env.reset()
    for _ in range(5):
        td = env.step(actor(td))["next"]
        if bool(td["done"]):
            td = env.reset()
    env.close()
    handle.remove()
    yield base, rts, sample
    memory.close()
    empty.close()


def test_decision_sample_keeps_the_inputs_before_the_actor_writes(steered):
    _, rts, sample = steered
    assert sample.seen == 5 and len(sample.inputs) == 5  # fewer calls than its size: all kept
    for td in sample.inputs:
        # only what the policy reads: the observation and the noise, not its outputs
        assert set(td.keys(True, True)) == {*rts.in_keys, ("rts", "noise")}
    assert len({_fingerprint(td) for td in sample.inputs}) == 5
    small = DecisionSample(2, keys=["x"], seed=1)
    for td in sample.inputs:
        small.add(td)
    assert small.seen == 5 and len(small.inputs) == 2
    with pytest.raises(ValueError, match="size must be an integer >= 0"):
        DecisionSample(-1, keys=["x"])


def test_both_paths_are_timed_on_the_same_decisions_interleaved(steered):
    base, rts, sample = steered
    log = []
    inputs = sample.inputs
    before = [_fingerprint(td) for td in inputs]
    timings = time_decisions({"base": Recording("base", base, log),
                              "rts": Recording("rts", rts, log)}, inputs, repeats=2, warmup=1)
    assert timings.calls == {"base": 10, "rts": 10}
    warm, timed = log[:2], log[2:]
    assert [n for n, _ in warm] == ["base", "rts"] and len(timed) == 20
    # repeat r, decision i: both paths on decision i's observation and noise, the order
    # alternating call by call
    for k, ((first, a), (second, b)) in enumerate(zip(timed[::2], timed[1::2])):
        r, i = divmod(k, len(inputs))
        assert a == b == before[i]
        assert (first, second) == (("base", "rts") if (i + r) % 2 == 0 else ("rts", "base"))
    # the replayed inputs are copies: unchanged, and no output was written into them
    assert [_fingerprint(td) for td in inputs] == before
    assert ("vla_action", "chunk") not in inputs[0].keys(True)
    assert all(len(t) == 2 and min(t) > 0 for t in timings.seconds["rts"])
    # with the same noise and no prior the base path is the base sampler, and RtS steered
    assert not timings.outputs["base"][0]["rts", "has_prior"].any()
    assert any(bool(out["rts", "has_prior"].all()) for out in timings.outputs["rts"])
    with pytest.raises(ValueError, match="repeats must be an integer >= 1"):
        time_decisions({"base": base}, inputs, repeats=0)
    with pytest.raises(ValueError, match="no inputs"):
        time_decisions({"base": base}, [])


def test_compare_latency_says_how_it_measured(steered):
    base, rts, sample = steered
    block = compare_latency(base, rts, sample.inputs, repeats=1, source="5 test decisions")
    assert block["method"].startswith("replayed 5 of 5 test decisions; both paths interleaved")
    assert f"torch threads {torch.get_num_threads()}" in block["method"]
    assert (block["decisions"], block["repeats"], block["calls"]) == (5, 1, {"base": 5, "rts": 5})
    ratios = [r / b for r, b in zip(block["per_decision_ms"]["rts"], block["per_decision_ms"]["base"])]
    assert block["paired_ratio"] == pytest.approx(sorted(ratios)[2])  # the median of 5 pairs
    assert block["paired_ratio_quartiles"][0] <= block["paired_ratio"] <= block["paired_ratio_quartiles"][1]
    assert 0 < block["replayed_with_prior"] <= 1 and block["replayed_mean_t0"] < 1


def test_deploy_reports_the_replayed_latency_of_a_uniform_sample(tmp_path, capsys):
    out = tmp_path / "out"
    main(["deploy", "episodes=2", "env.max_steps=30", "logger=", "progress=false",
          "latency.decisions=4", "latency.repeats=2", "arms=[rts]", f"out_dir={out}"])
    printed = capsys.readouterr().out
    saved = json.loads((out / "results.json").read_text())
    latency = saved["latency"]
    # 4 of the arm's 6 decisions, replayed through both paths twice; no base arm was needed
    assert (latency["decisions"], latency["sampled_from"], latency["repeats"]) == (4, 6, 2)
    assert latency["calls"] == {"base": 8, "rts": 8}
    assert latency["method"].startswith("replayed 4 of the RtS arm's 6 decisions (a uniform "
                                        "sample") and "final memory" in latency["method"]
    assert saved["summary"]["latency_ratio"] == latency["paired_ratio"]
    assert "median of 4 replayed decisions x 2, interleaved" in printed
    page = (out / "report.html").read_text()
    assert 'data-json="latency.paired_ratio"' in page and "Method: replayed 4 of" in page


def test_latency_decisions_zero_turns_the_replay_off(tmp_path, capsys):
    out = tmp_path / "out"
    main(["deploy", "episodes=1", "env.max_steps=10", "logger=", "progress=false",
          "latency.decisions=0", f"out_dir={out}"])
    printed = capsys.readouterr().out
    saved = json.loads((out / "results.json").read_text())
    assert "latency" not in saved and "latency_ratio" not in saved["summary"]
    assert "latency" not in saved["arms"]["rts"]
    # the in-episode ratio stays, labelled as what it is
    assert "in_episode_latency_ratio" in saved["summary"]
    assert "in-episode latency RtS / base" in printed and "not comparable" in printed
    assert "decision latency RtS / base: not measured (latency.decisions=0)" in printed
    assert "Not measured in this run (latency.decisions=0)" in (out / "report.html").read_text()


@pytest.mark.parametrize("argv, message", [
    (["latency.decisions=-1"], "latency: decisions must be an integer >= 0"),
    (["latency.repeats=0"], "latency: repeats must be an integer >= 1"),
    (["latency=5"], "latency holds settings"),
])
def test_bad_latency_settings_fail_with_one_line(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message) as err:
        main(["deploy", *argv, f"out_dir={tmp_path / 'out'}"])
    assert "\n" not in str(err.value) and not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="decisions must be an integer"):
        LatencyConfig(decisions=1.5)
    with pytest.raises(ValueError, match="decisions must be an integer"):
        DeployConfig.from_dict({"latency": {"decisions": True}})
