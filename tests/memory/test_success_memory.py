"""SuccessMemory: FIFO storage, progress-verified commits, persistence and input checks."""

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rts_torchrl.memory import EnvStageProgress, SuccessMemory

FIELDS = ("key", "actions", "pad_mask", "episode", "step", "task", "progress", "score", "time")
REPO = Path(__file__).resolve().parents[2]


def unit(x):
    x = torch.as_tensor(x, dtype=torch.float32)
    return x / x.norm(dim=-1, keepdim=True)


def seed_rows(memory, episodes, key_dim=None, horizon=None, action_dim=None):
    """Writes one entry per episode id with extend; entry values encode the id."""
    d = key_dim or memory.key_dim
    h = horizon or memory.horizon
    a = action_dim or memory.action_dim
    for e in episodes:
        key = torch.arange(1.0, d + 1).unsqueeze(0) + float(e)
        actions = torch.full((1, h, a), float(e))
        memory.extend(key, actions, episode=e, step=e)


def naive_windows(actions, starts, horizon):
    """a[t:t+H] for each decision start t, padded with the last action; True where padded."""
    windows, pads = [], []
    total = len(actions)
    for t in starts:
        rows, pad = [], []
        for j in range(horizon):
            i = t + j
            rows.append(actions[min(i, total - 1)])
            pad.append(i >= total)
        windows.append(torch.stack(rows))
        pads.append(pad)
    return torch.stack(windows), torch.tensor(pads)


def play(memory, keys, actions_per_decision, env_index=0):
    """Records an episode: decision n with key keys[n] followed by its executed actions."""
    flat, starts = [], []
    for key, acts in zip(keys, actions_per_decision):
        memory.record_decision(key, env_index)
        starts.append(len(flat))
        for a in acts:
            memory.record_action(a, env_index)
            flat.append(torch.as_tensor(a, dtype=torch.float32))
    return flat, starts


def snapshot(memory):
    chron = memory.chronological()
    return {name: torch.as_tensor(chron.get(name)).clone() for name in FIELDS}


def assert_same_entries(a, b):
    for name in FIELDS:
        assert torch.equal(a[name], b[name]), name


class TestFifo:
    def test_order_and_eviction_one_at_a_time(self):
        memory = SuccessMemory(3, 2, 1, capacity=4)
        for i in range(10):
            seed_rows(memory, [i])
            expected = list(range(max(0, i - 3), i + 1))
            chron = memory.chronological()
            assert chron["episode"].tolist() == expected
            # the values travel with the entry: action window = its id, key = 1..D + id
            assert chron["actions"][:, :, 0].tolist() == [[float(e)] * 2 for e in expected]
            torch.testing.assert_close(
                chron["key"], unit(torch.arange(1.0, 4.0) + torch.tensor(expected)[:, None] * 1.0)
            )
            s = memory.stats()
            assert len(memory) == s["size"] == min(i + 1, 4)
            assert s["entries_written"] == i + 1
            assert s["entries_evicted"] == max(0, i + 1 - 4)

    def test_batched_extend_wraps(self):
        memory = SuccessMemory(2, 1, 1, capacity=5)
        memory.extend(unit(torch.ones(3, 2)), torch.arange(3.0).reshape(3, 1, 1), episode=torch.arange(3))
        memory.extend(unit(torch.ones(4, 2)), torch.arange(3.0, 7.0).reshape(4, 1, 1),
                      episode=torch.arange(3, 7))
        chron = memory.chronological()
        assert chron["episode"].tolist() == [2, 3, 4, 5, 6]
        assert chron["actions"].flatten().tolist() == [2.0, 3.0, 4.0, 5.0, 6.0]
        assert memory.stats()["entries_evicted"] == 2
        # storage rows are in ring order, chronological() undoes the wrap
        assert memory.get(slice(0, 5))["episode"].tolist() == [5, 6, 2, 3, 4]

    def test_counters_consistent_when_extend_exceeds_capacity(self):
        # size == entries_written - entries_evicted must hold after any sequence of writes
        memory = SuccessMemory(2, 1, 1, capacity=5)
        seed_rows(memory, range(3))
        memory.extend(unit(torch.ones(7, 2)), torch.zeros(7, 1, 1), episode=torch.arange(10, 17))
        s = memory.stats()
        assert memory.chronological()["episode"].tolist() == [12, 13, 14, 15, 16]
        assert s["size"] == 5
        assert s["entries_written"] - s["entries_evicted"] == s["size"], s

    def test_unlimited_growth_keeps_everything_in_order(self):
        memory = SuccessMemory(3, 2, 1, capacity=None, initial_size=2)
        assert memory.max_size == 2
        ids = []
        for size in (1, 3, 2, 5, 1, 4):
            start = len(ids)
            batch = list(range(start, start + size))
            memory.extend(
                torch.randn(size, 3).abs() + 0.1,
                torch.tensor(batch, dtype=torch.float32).reshape(size, 1, 1).expand(size, 2, 1),
                episode=torch.tensor(batch),
            )
            ids += batch
            chron = memory.chronological()
            assert chron["episode"].tolist() == ids
            assert chron["actions"][:, 0, 0].tolist() == [float(i) for i in ids]
            assert memory.max_size >= len(ids)
        # doubling from 2: 2 -> 4 -> 8 -> 16 for 16 entries
        assert memory.max_size == 16
        s = memory.stats()
        assert s["entries_evicted"] == 0 and s["entries_written"] == 16 == len(memory)
        torch.testing.assert_close(memory.keys(), memory.chronological()["key"])

    @settings(max_examples=40, deadline=None)
    @given(
        capacity=st.one_of(st.none(), st.integers(0, 6)),
        batches=st.lists(st.integers(1, 8), min_size=1, max_size=6),
    )
    def test_matches_a_list_model(self, capacity, batches):
        # model: append everything to a list, keep the last `capacity` (all for None)
        memory = SuccessMemory(2, 1, 1, capacity=capacity, initial_size=2)
        model = []
        for n in batches:
            ids = list(range(len(model), len(model) + n))
            memory.extend(torch.ones(n, 2), torch.tensor(ids, dtype=torch.float32).reshape(n, 1, 1),
                          episode=torch.tensor(ids))
            model += ids
            kept = model if capacity is None else model[max(0, len(model) - capacity):]
            if capacity == 0:
                kept = []
            assert len(memory) == len(kept)
            if kept:
                chron = memory.chronological()
                assert chron["episode"].tolist() == kept
                assert chron["actions"].flatten().tolist() == [float(i) for i in kept]
            if capacity != 0:  # capacity 0 neither writes nor evicts
                assert memory.stats()["entries_evicted"] == len(model) - len(kept)

    def test_capacity_zero_stores_nothing(self):
        memory = SuccessMemory(2, 2, 1, capacity=0)
        memory.extend(unit(torch.ones(3, 2)), torch.zeros(3, 2, 1))
        play(memory, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2)
        cal = memory.commit(0, torch.tensor([0, 4, 4])).calibration
        assert cal.accepted
        assert len(memory) == 0
        assert memory.keys().shape == (0, 2)
        assert memory.chronological().batch_size == torch.Size([0])
        s = memory.stats()
        assert s["size"] == 0 and s["capacity"] == 0
        assert s["episodes_committed"] == 1
        assert s["entries_written"] - s["entries_evicted"] == 0
        with pytest.raises(IndexError):
            memory.get(0)


class TestCommit:
    def test_prefix_up_to_peak_interval_one(self):
        memory = SuccessMemory(2, 2, 1)
        keys = [torch.tensor([1.0, float(t)]) for t in range(5)]
        play(memory, keys, [[torch.tensor([float(t)])] for t in range(5)])
        # stages at t = 0..5 (5 decisions + final observation): peak 4 first reached at t=3
        cal = memory.commit(0, torch.tensor([0, 1, 2, 4, 4, 3])).calibration
        assert cal.accepted and cal.score == 1.0 and cal.peak_step == 3
        chron = memory.chronological()
        assert chron["step"].tolist() == [0, 1, 2, 3]
        torch.testing.assert_close(chron["key"], unit(torch.stack(keys[:4])))
        torch.testing.assert_close(chron["progress"], torch.tensor([0.0, 0.25, 0.5, 1.0]))
        assert chron["score"].tolist() == [1.0] * 4
        assert chron["episode"].tolist() == [0] * 4
        # one action per decision: a[t:t+2], the last window of the kept prefix is not padded
        assert chron["actions"][..., 0].tolist() == [[0, 1], [1, 2], [2, 3], [3, 4]]
        assert not chron["pad_mask"].any()

    def test_interval_two_uses_only_evaluation_times(self):
        memory = SuccessMemory(2, 1, 1, interval=2)
        play(memory, [torch.tensor([1.0, float(t)]) for t in range(6)],
             [[torch.tensor([float(t)])] for t in range(6)])
        # T=6: evaluation times {0, 2, 4, 6}; the stage 4 at t=1 is never evaluated.
        # stages there 0, 2, 4, 3 -> progress 0, 50, 100, (100: completion is absorbing)
        signal = torch.tensor([0, 4, 2, 1, 4, 4, 3])
        cal = memory.commit(0, signal).calibration
        assert cal.steps.tolist() == [0, 2, 4, 6]
        torch.testing.assert_close(cal.progress, torch.tensor([0.0, 50.0, 100.0, 100.0]))
        assert cal.peak_step == 4
        chron = memory.chronological()
        assert chron["step"].tolist() == [0, 1, 2, 3, 4]
        # progress of a decision is the value at the last evaluation time <= t
        torch.testing.assert_close(chron["progress"], torch.tensor([0.0, 0.0, 0.5, 0.5, 1.0]))

    def test_interval_three_with_final_time(self):
        memory = SuccessMemory(2, 1, 1, interval=3)
        play(memory, [torch.tensor([1.0, float(t)]) for t in range(7)],
             [[torch.tensor([float(t)])] for t in range(7)])
        # T=7: evaluation times {0, 3, 6} u {7}; stages 0, 2, 3, 4 -> 0, 50, 75, 100
        signal = torch.tensor([0, 0, 0, 2, 4, 4, 3, 4])
        cal = memory.commit(0, signal).calibration
        assert cal.steps.tolist() == [0, 3, 6, 7]
        torch.testing.assert_close(cal.progress, torch.tensor([0.0, 50.0, 75.0, 100.0]))
        # the peak is the final observation (t = T): every decision is kept
        assert cal.peak_step == 7
        chron = memory.chronological()
        assert chron["step"].tolist() == list(range(7))
        torch.testing.assert_close(
            chron["progress"], torch.tensor([0.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.75])
        )

    def test_interval_three_earliest_peak(self):
        memory = SuccessMemory(2, 1, 1, interval=3)
        play(memory, [torch.tensor([1.0, float(t)]) for t in range(8)],
             [[torch.tensor([float(t)])] for t in range(8)])
        # T=8: times {0, 3, 6, 8}; stage 4 at t=3, back to 2 at t=6, 4 again at t=8:
        # the earliest argmax, t=3, is tau*
        signal = torch.tensor([0, 1, 1, 4, 1, 1, 2, 1, 4])
        cal = memory.commit(0, signal).calibration
        assert cal.peak_step == 3
        assert memory.chronological()["step"].tolist() == [0, 1, 2, 3]

    def test_chunked_execution_action_windows(self):
        horizon = 4
        memory = SuccessMemory(2, horizon, 2)
        # decisions at control steps 0, 3, 6, 9 (a chunk of 3 executed per decision) and a
        # final decision with only 2 actions left before the episode ends
        per_decision = [3, 3, 3, 3, 2]
        acts = [[torch.tensor([10.0 * n + j, -(10.0 * n + j)]) for j in range(c)]
                for n, c in enumerate(per_decision)]
        keys = [torch.tensor([1.0, float(n)]) for n in range(5)]
        flat, starts = play(memory, keys, acts)
        assert starts == [0, 3, 6, 9, 12]
        memory.commit(0, torch.tensor([0, 1, 2, 3, 4, 4]))  # peak at t=4: all 5 kept
        chron = memory.chronological()
        windows, pads = naive_windows(flat, starts, horizon)
        assert torch.equal(chron["actions"], windows)
        assert torch.equal(chron["pad_mask"], pads)
        # by hand: the last decision starts at step 12 of 14 actions: 12, 13, 13(pad), 13(pad)
        assert chron["actions"][4, :, 0].tolist() == [40.0, 41.0, 41.0, 41.0]
        assert chron["pad_mask"][4].tolist() == [False, False, True, True]
        assert chron["actions"][1, :, 0].tolist() == [10.0, 11.0, 12.0, 20.0]

    def test_irregular_replanning(self):
        memory = SuccessMemory(2, 3, 1)
        counts = [2, 1, 3, 1]
        acts = [[torch.tensor([float(10 * n + j)]) for j in range(c)] for n, c in enumerate(counts)]
        flat, starts = play(memory, [torch.tensor([1.0, float(n)]) for n in range(4)], acts)
        memory.commit(0, torch.tensor([0, 1, 4, 4, 4]))  # tau* = 2
        windows, pads = naive_windows(flat, starts[:3], 3)
        chron = memory.chronological()
        assert torch.equal(chron["actions"], windows)
        assert torch.equal(chron["pad_mask"], pads)
        assert chron["actions"][:, :, 0].tolist() == [[0, 1, 10], [10, 20, 21], [20, 21, 22]]

    def test_rejected_episode_writes_nothing(self):
        memory = SuccessMemory(2, 2, 1)
        seed_rows(memory, [7])
        before = snapshot(memory)
        play(memory, [torch.ones(2)] * 4, [[torch.ones(1)]] * 4)
        cal = memory.commit(0, torch.tensor([0, 1, 3, 3, 2])).calibration  # P = 0.75 < 0.95
        assert not cal.accepted and cal.score == 0.75
        assert len(memory) == 1
        assert_same_entries(snapshot(memory), before)
        s = memory.stats()
        assert s["episodes_rejected"] == 1 and s["episodes_committed"] == 0
        assert s["entries_written"] == 1
        assert memory.buffers[0].num_decisions == 0  # the buffer is cleared anyway

    def test_eta_boundary_is_accepted(self):
        memory = SuccessMemory(2, 2, 1, eta=0.75)
        play(memory, [torch.ones(2)] * 4, [[torch.ones(1)]] * 4)
        cal = memory.commit(0, torch.tensor([0, 1, 3, 3, 2])).calibration
        assert cal.accepted and cal.peak_step == 2
        assert len(memory) == 3

    def test_verify_false_writes_every_episode_whole(self):
        memory = SuccessMemory(2, 2, 1, verify=False)
        play(memory, [torch.tensor([1.0, float(t)]) for t in range(4)],
             [[torch.tensor([float(t)])] for t in range(4)])
        cal = memory.commit(0, torch.tensor([0, 2, 1, 0, 0])).calibration  # a failure peaking at t=1
        assert not cal.accepted
        assert memory.chronological()["step"].tolist() == [0, 1, 2, 3]
        play(memory, [torch.ones(2)] * 3, [[torch.ones(1)]] * 3)
        memory.commit(0, torch.tensor([0, 4, 4, 4]))  # success peaking at t=1: still whole
        chron = memory.chronological()
        assert chron["episode"].tolist() == [0, 0, 0, 0, 1, 1, 1]
        assert chron["step"].tolist() == [0, 1, 2, 3, 0, 1, 2]
        s = memory.stats()
        assert s["episodes_committed"] == 2 and s["episodes_rejected"] == 0

    def test_truncate_false_keeps_whole_accepted_episode(self):
        memory = SuccessMemory(2, 2, 1, truncate=False)
        play(memory, [torch.tensor([1.0, float(t)]) for t in range(5)],
             [[torch.tensor([float(t)])] for t in range(5)])
        cal = memory.commit(0, torch.tensor([0, 4, 4, 2, 1, 1])).calibration
        assert cal.accepted and cal.peak_step == 1
        chron = memory.chronological()
        assert chron["step"].tolist() == [0, 1, 2, 3, 4]
        assert chron["actions"][..., 0].tolist() == [[0, 1], [1, 2], [2, 3], [3, 4], [4, 4]]
        assert chron["pad_mask"][-1].tolist() == [False, True]
        # a rejected episode is still rejected
        play(memory, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2)
        memory.commit(0, torch.tensor([0, 1, 2]))
        assert len(memory) == 5

    def test_interleaved_envs_stay_separate(self):
        memory = SuccessMemory(2, 2, 1, num_envs=3)
        flats = {e: [] for e in range(3)}
        starts = {e: [] for e in range(3)}
        for t in range(4):
            for e in (2, 0, 1):  # any order, every step
                memory.record_decision(torch.tensor([1.0 + e, float(t)]), e)
                starts[e].append(len(flats[e]))
                for j in range(e + 1):  # env e executes e+1 actions per decision
                    a = torch.tensor([100.0 * e + 10 * t + j])
                    memory.record_action(a, e)
                    flats[e].append(a)
        assert [b.num_decisions for b in memory.buffers] == [4, 4, 4]
        memory.commit(1, torch.tensor([0, 1, 2, 4, 4]))  # episode 0: t <= 3
        memory.commit(0, torch.tensor([0, 1, 1, 1, 1]))  # episode 1: rejected
        memory.commit(2, torch.tensor([0, 4, 4, 4, 4]))  # episode 2: t <= 1
        chron = memory.chronological()
        assert chron["episode"].tolist() == [0, 0, 0, 0, 2, 2]
        for e, ep, keep in ((1, 0, 4), (2, 2, 2)):
            rows = chron[chron["episode"] == ep]
            windows, pads = naive_windows(flats[e], starts[e][:keep], 2)
            assert torch.equal(rows["actions"], windows)
            assert torch.equal(rows["pad_mask"], pads)
            expected_keys = unit(torch.tensor([[1.0 + e, float(t)] for t in range(keep)]))
            torch.testing.assert_close(rows["key"], expected_keys)
        assert memory.stats()["episodes_rejected"] == 1
        with pytest.raises(IndexError):
            memory.record_decision(torch.ones(2), 3)

    def test_discard(self):
        memory = SuccessMemory(2, 2, 1, num_envs=2)
        play(memory, [torch.ones(2)] * 3, [[torch.ones(1)]] * 3, env_index=1)
        play(memory, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2, env_index=0)
        memory.discard(1)
        assert memory.buffers[1].num_decisions == 0
        assert memory.buffers[0].num_decisions == 2  # the other env is untouched
        memory.discard(1)  # nothing running: not counted
        assert len(memory) == 0
        memory.commit(0, torch.tensor([0, 4, 4]))
        s = memory.stats()
        assert s["episodes_discarded"] == 1 and s["episodes_committed"] == 1
        # the discarded episode consumed id 0
        assert memory.chronological()["episode"].tolist() == [1, 1]
        with pytest.raises(RuntimeError):
            memory.commit(1, torch.tensor([0]))

    def test_stats(self):
        memory = SuccessMemory(2, 2, 1, capacity=3, num_envs=2)
        play(memory, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2)
        memory.commit(0, torch.tensor([0, 4, 4]), task="pick")      # 2 entries
        play(memory, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2)
        memory.commit(0, torch.tensor([0, 1, 1]))                   # rejected
        play(memory, [torch.ones(2)] * 3, [[torch.ones(1)]] * 3, env_index=1)
        memory.commit(1, torch.tensor([0, 2, 4, 4]), task="place")  # 3 entries, 2 evicted
        play(memory, [torch.ones(2)], [[torch.ones(1)]])
        memory.discard(0)
        assert memory.stats() == {
            "size": 3,
            "capacity": 3,
            "episodes_committed": 2,
            "episodes_rejected": 1,
            "episodes_discarded": 1,
            "entries_written": 5,
            "entries_evicted": 2,
            "accept_rate": 2 / 3,
            "tasks": {"pick": 0, "place": 1},
        }

    def test_task_ids_and_mask(self):
        memory = SuccessMemory(2, 1, 1)
        for task, n in (("pick", 2), ("place", 1), ("pick", 3)):
            play(memory, [torch.ones(2)] * n, [[torch.ones(1)]] * n)
            memory.commit(0, torch.tensor([0] * n + [4]), task=task)
        assert memory.task_id("pick") == 0 and memory.task_id("place") == 1
        assert memory.chronological()["task"].tolist() == [0, 0, 1, 0, 0, 0]
        assert memory.task_mask("pick").tolist() == [True, True, False, True, True, True]
        assert memory.task_mask("place").tolist() == [False, False, True, False, False, False]
        assert memory.task_mask(1).tolist() == memory.task_mask("place").tolist()
        assert not memory.task_mask("unknown").any() and len(memory.task_mask("unknown")) == 6
        assert memory.task_mask(None) is None
        assert "unknown" not in memory.stats()["tasks"]  # asking does not register a task
        memory.extend(unit(torch.ones(1, 2)), torch.zeros(1, 1, 1), task="place")
        assert memory.task_mask("place").tolist()[-1] is True


    def test_default_task_is_not_a_named_task(self):
        # an episode committed without a task must not be counted as the first named task
        memory = SuccessMemory(2, 1, 1)
        play(memory, [torch.ones(2)], [[torch.ones(1)]])
        memory.commit(0, torch.tensor([0, 4]))  # no task given
        play(memory, [torch.ones(2)], [[torch.ones(1)]])
        memory.commit(0, torch.tensor([0, 4]), task="push")
        assert memory.task_mask("push").tolist() == [False, True]


class TestStateDict:
    def test_round_trip_values(self):
        memory = SuccessMemory(3, 2, 2, capacity=5)
        gen = torch.Generator().manual_seed(0)
        for ep in range(3):
            n = 3
            keys = [torch.randn(3, generator=gen) for _ in range(n)]
            acts = [[torch.randn(2, generator=gen)] for _ in range(n)]
            play(memory, keys, acts)
            memory.commit(0, torch.tensor([0, 1, 4, 4]), task=f"t{ep % 2}")  # 3 entries each
        before = snapshot(memory)
        state = memory.state_dict()
        other = SuccessMemory(3, 2, 2, capacity=5)
        other.load_state_dict(state)
        assert_same_entries(snapshot(other), before)
        assert other.stats() == memory.stats()
        # both continue identically (FIFO position restored)
        for m in (memory, other):
            m.extend(unit(torch.ones(2, 3)), torch.zeros(2, 2, 2), episode=torch.tensor([50, 51]))
        a, b = snapshot(memory), snapshot(other)
        for name in FIELDS:
            if name != "time":
                assert torch.equal(a[name], b[name]), name
        assert a["episode"].tolist() == [2, 2, 2, 50, 51]

    def test_load_respects_capacity(self):
        big = SuccessMemory(2, 1, 1, capacity=10)
        seed_rows(big, range(8))
        small = SuccessMemory(2, 1, 1, capacity=5)
        try:
            small.load_state_dict(big.state_dict())
        except ValueError:
            return  # refusing the state is acceptable
        # otherwise FIFO at the new capacity: the 5 newest entries
        assert len(small) <= 5, f"{len(small)} entries in a memory of capacity 5"
        assert small.chronological()["episode"].tolist() == [3, 4, 5, 6, 7]

    def test_load_into_directory_memory_persists(self, tmp_path):
        source = SuccessMemory(2, 1, 1, capacity=10)
        seed_rows(source, range(4))
        target = SuccessMemory(2, 1, 1, capacity=10, directory=tmp_path)
        seed_rows(target, [90, 91])
        target.load_state_dict(source.state_dict())
        target.close()  # one writer at a time
        reopened = SuccessMemory(2, 1, 1, capacity=10, directory=tmp_path)
        assert_same_entries(snapshot(reopened), snapshot(source))

    def test_dimension_mismatch(self):
        state = SuccessMemory(3, 2, 2).state_dict()
        with pytest.raises(ValueError, match="key_dim"):
            SuccessMemory(4, 2, 2).load_state_dict(state)
        with pytest.raises(ValueError, match="horizon"):
            SuccessMemory(3, 3, 2).load_state_dict(state)


CHILD = textwrap.dedent(
    """
    import json, sys, torch
    from rts_torchrl.memory import SuccessMemory
    spec = json.loads(sys.argv[1])
    out = {}
    for name, kw in spec.items():
        memory = SuccessMemory(3, 2, 2, directory=kw.pop("directory"), **kw)
        chron = memory.chronological()
        entry = {f: torch.as_tensor(chron.get(f)).clone() for f in chron.keys()}
        stats, size = memory.stats(), len(memory)
        memory.extend(torch.ones(1, 3), torch.zeros(1, 2, 2), episode=99)
        after = memory.chronological()["episode"].tolist()
        out[name] = {"entries": entry, "stats": stats, "len": size, "after": after}
    torch.save(out, sys.argv[2])
    """
)


class TestPersistence:
    @staticmethod
    def fill(memory, gen, episodes, n=3, peak=None):
        for _ in range(episodes):
            keys = [torch.randn(3, generator=gen) for _ in range(n)]
            acts = [[torch.randn(2, generator=gen) for _ in range(2)] for _ in range(n)]
            play(memory, keys, acts)
            stages = [0] * n + [4] if peak is None else peak
            memory.commit(0, torch.tensor(stages), task="task")

    def test_reopen_in_new_process(self, tmp_path):
        gen = torch.Generator().manual_seed(1)
        specs = {
            "plain": {"capacity": 100},
            "grown": {"capacity": None, "initial_size": 2},
            "wrapped": {"capacity": 5},
        }
        expected = {}
        for name, kw in specs.items():
            memory = SuccessMemory(3, 2, 2, directory=tmp_path / name, **kw)
            self.fill(memory, gen, episodes=3)  # 9 entries
            if name == "wrapped":
                assert memory.chronological()["episode"].tolist() == [1, 1, 2, 2, 2]
            if name == "grown":
                assert memory.max_size == 16 and len(memory) == 9
            expected[name] = (snapshot(memory), memory.stats())
            del memory
        child_spec = {
            "plain": {"directory": str(tmp_path / "plain"), "capacity": 100},
            "grown": {"directory": str(tmp_path / "grown"), "capacity": None},
            "wrapped": {"directory": str(tmp_path / "wrapped"), "capacity": 5},
        }
        out_file = tmp_path / "child.pt"
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, json.dumps(child_spec), str(out_file)],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        got = torch.load(out_file)
        for name, (entries, stats) in expected.items():
            child = got[name]
            assert child["len"] == len(entries["episode"]) == stats["size"]
            assert set(child["entries"]) == set(FIELDS)
            assert_same_entries(child["entries"], entries)
            assert child["stats"] == stats
        # writing after the reopen continues the FIFO order
        assert got["plain"]["after"] == [0, 0, 0, 1, 1, 1, 2, 2, 2, 99]
        assert got["grown"]["after"] == [0, 0, 0, 1, 1, 1, 2, 2, 2, 99]
        assert got["wrapped"]["after"] == [1, 2, 2, 2, 99]

    def test_reopen_same_process_after_growth_and_wrap(self, tmp_path):
        gen = torch.Generator().manual_seed(2)
        memory = SuccessMemory(3, 2, 2, directory=tmp_path / "m", capacity=None, initial_size=2)
        self.fill(memory, gen, episodes=2)
        before = snapshot(memory)
        memory.close()  # one writer at a time
        reopened = SuccessMemory(3, 2, 2, directory=tmp_path / "m")
        assert_same_entries(snapshot(reopened), before)
        # 6 entries from 2 rows: 2 -> 4 -> 8, and only the current generation stays on disk
        assert reopened.max_size == 8
        assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.is_dir()) == ["storage_2"]
        # episode ids continue after a reopen
        play(reopened, [torch.ones(3)], [[torch.ones(2)]])
        reopened.commit(0, torch.tensor([0, 4]))
        assert reopened.chronological()["episode"].tolist() == [0, 0, 0, 1, 1, 1, 2]
        seed_rows(reopened, [10, 11])  # 9 rows: grows again, 8 -> 16, on disk
        assert reopened.max_size == 16
        reopened.close()
        again = SuccessMemory(3, 2, 2, directory=tmp_path / "m")
        assert again.chronological()["episode"].tolist() == [0, 0, 0, 1, 1, 1, 2, 10, 11]
        assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.is_dir()) == ["storage_3"]
        wrapped = SuccessMemory(3, 2, 2, directory=tmp_path / "w", capacity=4)
        self.fill(wrapped, gen, episodes=3)  # 9 entries through 4 slots
        before = snapshot(wrapped)
        assert before["episode"].tolist() == [1, 2, 2, 2]
        wrapped.close()
        assert_same_entries(snapshot(SuccessMemory(3, 2, 2, directory=tmp_path / "w", capacity=4)),
                            before)

    @pytest.mark.parametrize(
        "kw, field",
        [
            ({"key_dim": 4}, "key_dim"),
            ({"horizon": 3}, "horizon"),
            ({"action_dim": 1}, "action_dim"),
            ({"capacity": 7}, "capacity"),
            ({"capacity": None}, "capacity"),
        ],
    )
    def test_reopen_mismatch(self, tmp_path, kw, field):
        memory = SuccessMemory(3, 2, 2, directory=tmp_path, capacity=5)
        seed_rows(memory, [0, 1])
        memory.close()  # one writer at a time
        args = {"key_dim": 3, "horizon": 2, "action_dim": 2, "capacity": 5}
        args.update(kw)
        with pytest.raises(ValueError, match=field):
            SuccessMemory(args.pop("key_dim"), args.pop("horizon"), args.pop("action_dim"),
                          directory=tmp_path, **args)
        # the stored memory is intact
        assert len(SuccessMemory(3, 2, 2, directory=tmp_path, capacity=5)) == 2


class TestBadInput:
    @staticmethod
    def memory_with_state():
        memory = SuccessMemory(3, 2, 2, capacity=10)
        seed_rows(memory, [0, 1])
        memory.record_decision(torch.ones(3))
        memory.record_action(torch.ones(2))
        return memory

    @pytest.mark.parametrize(
        "call, field",
        [
            pytest.param(lambda m: m.record_decision(torch.tensor([1.0, float("nan"), 0.0])),
                         "key", id="nan-key"),
            pytest.param(lambda m: m.record_decision(torch.tensor([1.0, float("inf"), 0.0])),
                         "key", id="inf-key"),
            pytest.param(lambda m: m.record_decision(torch.ones(4)), "key", id="key-size"),
            pytest.param(lambda m: m.record_decision(torch.ones(2, 3)), "key", id="key-batch"),
            pytest.param(lambda m: m.record_action(torch.tensor([float("nan"), 0.0])), "action",
                         id="nan-action"),
            pytest.param(lambda m: m.record_action(torch.tensor([0.0, -float("inf")])), "action",
                         id="inf-action"),
            pytest.param(lambda m: m.record_action(torch.ones(3)), "action", id="action-size"),
            pytest.param(lambda m: m.extend(torch.tensor([[float("nan"), 1.0, 1.0]]),
                                            torch.zeros(1, 2, 2)), "key", id="extend-nan-key"),
            pytest.param(lambda m: m.extend(torch.ones(1, 3), torch.full((1, 2, 2), float("inf"))),
                         "actions", id="extend-inf-actions"),
            pytest.param(lambda m: m.extend(torch.ones(1, 5), torch.zeros(1, 2, 2)), "key",
                         id="extend-key-size"),
            pytest.param(lambda m: m.extend(torch.ones(1, 3), torch.zeros(1, 3, 2)), "horizon",
                         id="extend-horizon"),
            pytest.param(lambda m: m.extend(torch.ones(2, 3), torch.zeros(1, 2, 2)), "actions",
                         id="extend-count"),
            pytest.param(lambda m: m.extend(torch.ones(1, 3), torch.zeros(1, 2, 2),
                                            pad_mask=torch.zeros(1, 3, dtype=torch.bool)),
                         "pad_mask", id="extend-pad-mask"),
            pytest.param(lambda m: m.commit(0, torch.tensor([0, 4, 4])), "signal",
                         id="commit-signal-length"),
        ],
    )
    def test_rejected_without_side_effects(self, call, field):
        memory = self.memory_with_state()
        before, stats = snapshot(memory), memory.stats()
        with pytest.raises(ValueError, match=field):
            call(memory)
        assert len(memory) == 2
        assert memory.stats() == stats
        assert_same_entries(snapshot(memory), before)
        buf = memory.buffers[0]
        assert buf.num_decisions == 1 and len(buf.actions) == 1

    @pytest.mark.parametrize("eta", [0.0, -0.5, 1.0001, 2.0, math.nan])
    def test_eta_outside_unit_interval(self, eta):
        with pytest.raises(ValueError, match="eta"):
            SuccessMemory(3, 2, 2, eta=eta)

    @pytest.mark.parametrize("name", ["key_dim", "horizon", "action_dim", "num_envs", "interval"])
    def test_nonpositive_sizes(self, name):
        args = {"key_dim": 3, "horizon": 2, "action_dim": 2}
        kw = {name: 0}
        if name in args:
            args.update(kw)
            kw = {}
        with pytest.raises(ValueError, match=name):
            SuccessMemory(args["key_dim"], args["horizon"], args["action_dim"], **kw)

    def test_negative_capacity(self):
        with pytest.raises(ValueError, match="capacity"):
            SuccessMemory(3, 2, 2, capacity=-1)

    def test_action_before_decision(self):
        memory = SuccessMemory(3, 2, 2)
        with pytest.raises(RuntimeError, match="record_decision"):
            memory.record_action(torch.ones(2))

    def test_integer_key(self):
        memory = SuccessMemory(3, 2, 2)
        with pytest.raises(TypeError, match="key"):
            memory.record_decision(torch.ones(3, dtype=torch.int64))


def test_keys_are_stored_unit_norm():
    memory = SuccessMemory(4, 1, 1)
    raw = torch.tensor([[3.0, 0.0, 4.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    memory.extend(raw, torch.zeros(2, 1, 1))
    np.testing.assert_allclose(
        memory.keys().numpy(), [[0.6, 0.0, 0.8, 0.0], [0.5, 0.5, 0.5, 0.5]], rtol=1e-6
    )


def test_custom_estimator_is_used():
    class Halves:
        """A critic that reports +50 per interval, whatever it sees."""

        def deltas(self, signal):
            return torch.full((len(signal) - 1,), 50.0)

    memory = SuccessMemory(2, 1, 1, estimator=Halves(), eta=0.85)
    play(memory, [torch.ones(2)] * 3, [[torch.ones(1)]] * 3)
    # v = 0, 50, 75, 87.5 -> P = 0.875 >= 0.85, peak at t = 3 = T
    cal = memory.commit(0, [None] * 4).calibration
    assert cal.accepted and cal.peak_step == 3
    torch.testing.assert_close(memory.chronological()["progress"], torch.tensor([0.0, 0.5, 0.75]))


def test_default_estimator_has_four_stages():
    assert isinstance(SuccessMemory(2, 1, 1).estimator, EnvStageProgress)
    assert SuccessMemory(2, 1, 1).estimator.num_stages == 4


class TestCommitResult:
    def test_written_and_evicted_at_fifo_capacity(self):
        memory = SuccessMemory(2, 1, 1, capacity=5)
        results = []
        for n, stages in ((3, [0, 0, 4, 4]), (3, [0, 0, 4, 4]), (2, [0, 1, 1]), (7, [0] * 7 + [4])):
            play(memory, [torch.ones(2)] * n, [[torch.ones(1)]] * n)
            before = memory.stats()
            results.append(memory.commit(0, torch.tensor(stages)))
            after = memory.stats()
            # the result says what stats() would have shown as a difference
            assert results[-1].written == after["entries_written"] - before["entries_written"]
            assert results[-1].evicted == after["entries_evicted"] - before["entries_evicted"]
        # 3 entries (peak at t=2) into an empty memory; 3 more: 6 > 5 evicts the oldest one;
        # a rejected episode writes nothing; 7 entries (peak = T) through 5 slots evict the
        # 5 stored ones and this episode's own 2 oldest
        assert [(r.episode, r.accepted, r.written, r.evicted) for r in results] == [
            (0, True, 3, 0), (1, True, 3, 1), (2, False, 0, 0), (3, True, 7, 7)]
        assert [r.score for r in results] == [1.0, 1.0, 0.25, 1.0]
        assert [r.calibration.peak_step for r in results] == [2, 2, 1, 7]
        assert memory.chronological()["episode"].tolist() == [3] * 5
        assert memory.chronological()["step"].tolist() == [2, 3, 4, 5, 6]

    def test_unverified_and_zero_capacity(self):
        memory = SuccessMemory(2, 1, 1, verify=False)
        play(memory, [torch.ones(2)] * 3, [[torch.ones(1)]] * 3)
        result = memory.commit(0, torch.tensor([0, 1, 0, 0]))
        # written whole although its calibration is a failure
        assert result.accepted and not result.calibration.accepted
        assert (result.written, result.evicted, result.score) == (3, 0, 0.25)
        empty = SuccessMemory(2, 1, 1, capacity=0)
        play(empty, [torch.ones(2)] * 2, [[torch.ones(1)]] * 2)
        result = empty.commit(0, torch.tensor([0, 4, 4]))
        assert (result.accepted, result.written, result.evicted, len(empty)) == (True, 2, 2, 0)

    def test_result_is_frozen(self):
        memory = SuccessMemory(2, 1, 1)
        play(memory, [torch.ones(2)], [[torch.ones(1)]])
        result = memory.commit(0, torch.tensor([0, 4]))
        with pytest.raises(AttributeError):
            result.written = 0


class TestRecordedSignal:
    @staticmethod
    def record(memory, stages, env_index=0):
        for t, stage in enumerate(stages):
            memory.record_decision(torch.tensor([1.0, float(t)]), env_index,
                                   signal=torch.tensor([stage]))
            memory.record_action(torch.tensor([float(t)]), env_index)

    def test_same_result_as_the_whole_signal(self):
        stages, final = [0, 1, 2, 4, 4], 3
        recorded, whole = SuccessMemory(2, 2, 1), SuccessMemory(2, 2, 1)
        self.record(recorded, stages)
        play(whole, [torch.tensor([1.0, float(t)]) for t in range(5)],
             [[torch.tensor([float(t)])] for t in range(5)])
        a = recorded.commit(0, final_signal=torch.tensor([final]))
        b = whole.commit(0, torch.tensor(stages + [final]))
        assert (a.accepted, a.written, a.calibration.peak_step) == (True, 4, 3)
        assert (b.accepted, b.written, b.calibration.peak_step) == (True, 4, 3)
        for name in FIELDS:
            if name != "time":
                assert torch.equal(snapshot(recorded)[name], snapshot(whole)[name]), name

    def test_frames_are_kept_only_at_evaluation_times(self):
        seen = []

        class Brightness:
            """A stand-in critic: progress = 25 x mean pixel value (frames 0..4)."""

            signal_key = "image"

            def deltas(self, frames):
                seen.append(list(frames))
                v = torch.stack([25.0 * f.float().mean() for f in frames])
                room = (100.0 - v[:-1]).clamp_min(1e-9)
                return (100.0 * (v[1:] - v[:-1]) / room).clamp(-100.0, 100.0)

        memory = SuccessMemory(2, 1, 1, estimator=Brightness(), interval=3)
        frames = [torch.full((2, 2), float(v)) for v in (0, 1, 1, 2, 3, 3, 4)]
        for frame in frames[:-1]:
            memory.record_decision(torch.ones(2), signal=frame)
            memory.record_action(torch.zeros(1))
        # decisions 0..5 at interval 3: only frames 0 and 3 are kept; the final frame is T=6
        kept = [s is not None for s in memory.buffers[0].signals]
        assert kept == [True, False, False, True, False, False]
        frames[3].fill_(99.0)  # the env may reuse its buffers: the memory kept a copy
        result = memory.commit(0, final_signal=frames[-1])
        assert result.calibration.steps.tolist() == [0, 3, 6]
        assert [float(f.mean()) for f in seen[0]] == [0.0, 2.0, 4.0]
        assert result.accepted and result.written == 6

    def test_bad_signal_use_fails_without_side_effects(self):
        memory = SuccessMemory(2, 1, 1)
        self.record(memory, [0, 1])
        with pytest.raises(ValueError, match="signal= at every decision"):
            memory.record_decision(torch.ones(2))
        with pytest.raises(ValueError, match="final_signal"):
            memory.commit(0)
        with pytest.raises(ValueError, match="not both"):
            memory.commit(0, torch.tensor([0, 1, 4]))
        assert memory.buffers[0].num_decisions == 2 and len(memory.buffers[0].signals) == 2
        plain = SuccessMemory(2, 1, 1)
        play(plain, [torch.ones(2)], [[torch.ones(1)]])
        with pytest.raises(ValueError, match="signal= at every decision"):
            plain.record_decision(torch.ones(2), signal=torch.tensor([0]))
        with pytest.raises(ValueError, match="recorded no progress signal"):
            plain.commit(0)
        with pytest.raises(ValueError, match="not both"):
            plain.commit(0, torch.tensor([0, 4]), final_signal=torch.tensor([4]))
        assert plain.buffers[0].num_decisions == 1 and memory.stats()["episodes_committed"] == 0
        assert memory.commit(0, final_signal=torch.tensor([4])).written == 2
        assert memory.buffers[0].signals == []  # cleared with the episode

    def test_discard_clears_the_signals(self):
        memory = SuccessMemory(2, 1, 1)
        self.record(memory, [0, 1, 2])
        memory.discard(0)
        assert memory.buffers[0].signals == []
        memory.record_decision(torch.ones(2))  # the next episode may record without signals
        assert memory.buffers[0].num_decisions == 1


class TestOpen:
    def test_reopens_from_the_directory_alone(self, tmp_path):
        memory = SuccessMemory(3, 2, 2, capacity=5, directory=tmp_path)
        seed_rows(memory, range(7))  # wraps: episodes 2..6 stay
        before, stats = snapshot(memory), memory.stats()
        del memory
        opened = SuccessMemory.open(tmp_path)
        assert (opened.key_dim, opened.horizon, opened.action_dim, opened.capacity) == (3, 2, 2, 5)
        assert opened.chronological()["episode"].tolist() == [2, 3, 4, 5, 6]
        assert_same_entries(snapshot(opened), before)
        assert opened.stats() == stats
        # the other arguments are overrides
        opened.close()  # one writer at a time
        again = SuccessMemory.open(str(tmp_path), num_envs=3, eta=0.5)
        assert len(again.buffers) == 3 and again.eta == 0.5 and len(again) == 5

    def test_errors(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not a directory"):
            SuccessMemory.open(tmp_path / "missing")
        with pytest.raises(FileNotFoundError, match="no memory.json"):
            SuccessMemory.open(tmp_path)
        (tmp_path / "memory.json").write_text("{not json")
        with pytest.raises(ValueError, match="not valid JSON"):
            SuccessMemory.open(tmp_path)
        (tmp_path / "memory.json").write_text(json.dumps({"key_dim": 3}))
        with pytest.raises(ValueError, match="missing"):
            SuccessMemory.open(tmp_path)
        good = tmp_path / "good"
        seed_rows(SuccessMemory(3, 2, 2, directory=good), [0])
        with pytest.raises(ValueError, match="key_dim"):
            SuccessMemory.open(good, key_dim=4)
        with pytest.raises(TypeError, match="directory"):
            SuccessMemory.open(good, directory=good)
        meta = json.loads((good / "memory.json").read_text())
        (good / "memory.json").write_text(json.dumps({**meta, "format_version": 99}))
        with pytest.raises(ValueError, match="format_version"):
            SuccessMemory.open(good)


class TestMetadata:
    def test_memory_json_holds_the_fifo_position(self, tmp_path):
        memory = SuccessMemory(2, 1, 1, capacity=4, directory=tmp_path)
        seed_rows(memory, range(6))
        meta = json.loads((tmp_path / "memory.json").read_text())
        # 6 rows through 4 slots: the oldest entry sits at row 6 % 4 = 2
        assert (meta["format_version"], meta["rows"], meta["length"]) == (2, 6, 4)
        assert "cursor" not in meta
        assert memory.get(slice(0, 4))["episode"].tolist() == [4, 5, 2, 3]
        assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []

    def test_inconsistent_metadata_is_refused(self, tmp_path):
        seed_rows(SuccessMemory(2, 1, 1, capacity=4, directory=tmp_path), range(3))
        meta = json.loads((tmp_path / "memory.json").read_text())
        (tmp_path / "memory.json").write_text(json.dumps({**meta, "length": 2}))
        with pytest.raises(ValueError, match="inconsistent"):
            SuccessMemory.open(tmp_path)
        (tmp_path / "memory.json").write_text(json.dumps({**meta, "length": 4, "rows": 4}))
        with pytest.raises(ValueError, match="damaged"):
            SuccessMemory.open(tmp_path)

    def test_format_1_is_migrated(self, tmp_path):
        # a format-1 directory: a TorchRL memmap storage that wrapped (7 rows through 4 slots,
        # cursor 3) and a memory.json that recorded the cursor
        from tensordict import TensorDict
        from torchrl.data import LazyMemmapStorage, ReplayBuffer, RoundRobinWriter

        storage_dir = tmp_path / "storage_0"
        storage_dir.mkdir()
        rb = ReplayBuffer(storage=LazyMemmapStorage(4, scratch_dir=storage_dir, existsok=True,
                                                    auto_cleanup=False),
                          writer=RoundRobinWriter(), batch_size=1)
        for e in range(7):
            rb.extend(TensorDict({
                "key": unit(torch.tensor([[1.0, float(e)]])),
                "actions": torch.full((1, 1, 1), float(e)),
                "pad_mask": torch.zeros(1, 1, dtype=torch.bool),
                "episode": torch.tensor([e]), "step": torch.tensor([0]),
                "task": torch.tensor([-1]), "progress": torch.tensor([1.0]),
                "score": torch.tensor([1.0]), "time": torch.tensor([0.0], dtype=torch.float64),
            }, batch_size=[1]))
        rb.storage.dumps(storage_dir)
        counters = {"next_episode": 7, "committed": 7, "discarded": 0, "rejected": 0,
                    "written": 7, "evicted": 3}
        (tmp_path / "memory.json").write_text(json.dumps({
            "format_version": 1, "key_dim": 2, "horizon": 1, "action_dim": 1, "capacity": 4,
            "generation": 0, "max_size": 4, "length": 4, "cursor": 3, "counters": counters,
            "tasks": {}}))
        del rb
        memory = SuccessMemory.open(tmp_path)
        assert memory.chronological()["episode"].tolist() == [3, 4, 5, 6]
        assert memory.stats()["entries_evicted"] == 3
        # rewritten oldest first into a new generation, in format 2
        assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["storage_1"]
        assert json.loads((tmp_path / "memory.json").read_text())["format_version"] == 2
        seed_rows(memory, [7])
        memory.close()
        assert SuccessMemory.open(tmp_path).chronological()["episode"].tolist() == [4, 5, 6, 7]


class TestSignalsAtTheDoor:
    @pytest.mark.parametrize(
        "call",
        [
            pytest.param(lambda m: m.record_decision(torch.ones(3), signal=torch.tensor(7)), id="record-7"),
            pytest.param(lambda m: m.record_decision(torch.ones(3), signal=torch.tensor(-1)), id="record-neg"),
            pytest.param(lambda m: m.record_decision(torch.ones(3), signal=torch.tensor(float("nan"))),
                         id="record-nan"),
            pytest.param(lambda m: m.commit(0, torch.tensor([0, 7])), id="commit-whole-7"),
            pytest.param(lambda m: m.commit(0, torch.tensor([0.0, float("inf")])), id="commit-whole-inf"),
            pytest.param(lambda m: m.extend(torch.ones(1, 3), torch.zeros(1, 2, 2),
                                            progress=float("nan")), id="extend-progress-nan"),
            pytest.param(lambda m: m.extend(torch.ones(1, 3), torch.zeros(1, 2, 2),
                                            score=float("inf")), id="extend-score-inf"),
        ],
    )
    def test_out_of_range_or_nan_signals_are_refused_without_side_effects(self, call):
        memory = SuccessMemory(3, 2, 2, capacity=10, estimator=EnvStageProgress(4))
        seed_rows(memory, [0, 1])
        memory.record_decision(torch.ones(3))
        memory.record_action(torch.ones(2))
        before, stats = snapshot(memory), memory.stats()
        with pytest.raises(ValueError, match="signal|progress|score"):
            call(memory)
        assert memory.stats() == stats
        assert_same_entries(snapshot(memory), before)
        assert memory.buffers[0].num_decisions == 1

    def test_final_signal_out_of_range(self):
        memory = SuccessMemory(3, 2, 2)
        memory.record_decision(torch.ones(3), signal=torch.tensor(1))
        memory.record_action(torch.ones(2))
        with pytest.raises(ValueError, match="final_signal.*outside \\[0, 4\\]"):
            memory.commit(0, final_signal=torch.tensor(5))
        assert memory.commit(0, final_signal=torch.tensor(4)).written == 1


class TestExactOneQuery:
    """``SuccessMemory._exact_one``: the exact search of one unit query in the fewest ops,
    bit for bit the general path's, or ``None`` where that path must run."""

    def memory(self, n=30, d=8, seed=0):
        gen = torch.Generator().manual_seed(seed)
        memory = SuccessMemory(d, 2, 1)
        memory.extend(torch.randn(n, d, generator=gen), torch.zeros(n, 2, 1))
        query = torch.nn.functional.normalize(torch.randn(1, d, generator=gen), dim=-1)
        return memory, query

    @pytest.mark.parametrize("k", [1, 4, 30])
    @pytest.mark.parametrize("threshold", [float("-inf"), -0.2, 0.3, 1.5])
    def test_is_the_general_path_bit_for_bit(self, k, threshold):
        from rts_torchrl.functional.retrieval import _cosine_topk

        memory, query = self.memory()
        got = memory._exact_one(query, k, threshold)
        want = _cosine_topk(query, memory.keys(), k, threshold, None, normalized=True)
        for x, y in zip(got, want):
            assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y)
        # and what search() returns for one query
        for x, y in zip(memory.search(query, k, threshold, normalized=True), want):
            assert torch.equal(x, y)

    def test_steps_aside_where_the_general_path_runs(self, monkeypatch):
        from rts_torchrl.memory import ApproximateKeyIndex, Float16KeyCodes

        memory, query = self.memory()
        assert memory._exact_one(query, 31, 0.0) is None  # fewer entries than k
        assert memory._exact_one(query.repeat(2, 1), 3, 0.0) is None  # two queries
        assert memory._exact_one(query.double(), 3, 0.0) is None  # another dtype
        assert memory._exact_one(query, 3, float("nan")) is None  # search raises for it
        monkeypatch.setattr(Float16KeyCodes, "MIN_VALUES", 30 * 8)
        assert memory._exact_one(query, 3, 0.0) is None  # the float16 pre-scan's size
        memory.float16_search = False
        assert memory._exact_one(query, 3, 0.0) is not None
        indexed = SuccessMemory(8, 2, 1, index=ApproximateKeyIndex(min_size=10, nprobe=2))
        indexed.extend(memory.keys().clone(), torch.zeros(30, 2, 1))
        assert indexed.index.ready(indexed) and indexed._exact_one(query, 3, 0.0) is None
        memory._rb.storage._storage.get("key")[7] = float("inf")
        assert memory._exact_one(query, 3, 0.0) is None  # a non-finite similarity
        with pytest.raises(ValueError, match=r"rows \[7\]"):
            memory.search(query, 3, 0.0, normalized=True)
