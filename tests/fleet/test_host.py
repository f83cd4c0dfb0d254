"""SuccessMemoryHost and FleetMemoryReplica in one process: exactly-once commits, persistence,
replicas that hold the host's rows in the host's order."""

import json
import multiprocessing as mp
import os

import pytest
import torch

from rts_torchrl.fleet import FleetMemoryReplica, SuccessMemoryHost, episode_payload
from rts_torchrl.fleet.config import FleetConfig
from rts_torchrl.memory import SuccessMemory

D, H, A = 6, 3, 2


def episode(n, seed, task="transfer_cube"):
    g = torch.Generator().manual_seed(seed)
    entries = {"key": torch.nn.functional.normalize(torch.randn(n, D, generator=g), dim=-1),
               "actions": torch.randn(n, H, A, generator=g),
               "pad_mask": torch.zeros(n, H, dtype=torch.bool),
               "step": torch.arange(n), "progress": torch.linspace(0.1, 1.0, n),
               "score": torch.ones(n)}
    return {"columns": {k: v.numpy() for k, v in entries.items()}, "task": task}


def record(replica, n, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        replica.record_decision(torch.randn(D, generator=g))
        replica.record_action(torch.randn(A, generator=g))


class TestAppendEpisode:
    def test_exactly_once_per_source_and_sequence(self):
        memory = SuccessMemory(D, H, A)
        keys, acts = torch.randn(4, D), torch.zeros(4, H, A)
        first = memory.append_episode(keys, acts, source="a", sequence=0)
        again = memory.append_episode(keys.clone(), acts.clone(), source="a", sequence=0)
        assert (first.episode, first.written, first.duplicate) == (0, 4, False)
        assert (again.episode, again.written, again.duplicate) == (0, 4, True)
        assert len(memory) == 4 and memory.stats()["episodes_committed"] == 1
        other = memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="b",
                                      sequence=0)
        assert other.episode == 1 and len(memory) == 6
        assert memory.column("episode").tolist() == [0] * 4 + [1] * 2
        assert memory.column("step").tolist() == [0, 1, 2, 3, 0, 1]

    def test_out_of_order_sequences_are_refused_and_write_nothing(self):
        memory = SuccessMemory(D, H, A)
        for s in range(3):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="a", sequence=s)
        with pytest.raises(ValueError, match="sequence 4 but 3 is the next one"):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="a", sequence=4)
        with pytest.raises(ValueError, match="two producers share that name"):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="a", sequence=2)
        # a producer the memory has no record of starts where it says (a lost record)
        assert memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="b",
                                     sequence=7).episode == 3
        memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="b", sequence=8)
        with pytest.raises(ValueError, match="older than its last written one"):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="a", sequence=0)
        with pytest.raises(ValueError, match="source and sequence together"):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A), source="a")
        with pytest.raises(ValueError, match="no entries"):
            memory.append_episode(torch.randn(0, D), torch.zeros(0, H, A))
        with pytest.raises(ValueError, match="actions must be"):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A + 1), source="a",
                                  sequence=3)
        assert len(memory) == 10 and memory.sources()["a"]["sequence"] == 2

    def test_sources_are_persisted_with_the_entries(self, tmp_path):
        keys = torch.randn(3, D)
        with SuccessMemory(D, H, A, directory=tmp_path) as memory:
            memory.append_episode(keys, torch.zeros(3, H, A), source="a", sequence=0)
        meta = json.loads((tmp_path / "memory.json").read_text())
        record = dict(meta["sources"]["a"])
        assert len(record.pop("digest")) == 16
        assert record == {"sequence": 0, "episode": 0, "written": 3, "evicted": 0}
        with SuccessMemory(D, H, A, directory=tmp_path) as memory:
            retry = memory.append_episode(keys, torch.zeros(3, H, A), source="a", sequence=0)
            assert retry.duplicate and len(memory) == 3
            assert memory.append_episode(torch.randn(3, D), torch.zeros(3, H, A), source="a",
                                         sequence=1).episode == 1

    def test_episodes_after_is_oldest_first_past_a_fifo_wrap(self):
        memory = SuccessMemory(D, H, A, capacity=5)
        for _ in range(4):
            memory.append_episode(torch.randn(2, D), torch.zeros(2, H, A))
        # rows hold episodes 1 (one row left), 2, 2, 3, 3 after wrapping
        assert memory.chronological()["episode"].tolist() == [1, 2, 2, 3, 3]
        assert memory.episodes_after(1)["episode"].tolist() == [2, 2, 3, 3]
        assert memory.episodes_after(-1)["episode"].tolist() == [1, 2, 2, 3, 3]
        assert memory.episodes_after(3).shape[0] == 0


def _commit_then_die(directory, sequences):
    host = SuccessMemoryHost(directory, D, H, A)
    for s in sequences:
        host.commit("fleet", "robot-0", s, episode(3, s))
    os._exit(0)  # no close: the process dies with the directory lock held


class TestSuccessMemoryHost:
    def test_partitions_are_separate_memories(self, tmp_path):
        host = SuccessMemoryHost(tmp_path, D, H, A)
        host.commit("robot-0", "robot-0", 0, episode(2, 0))
        host.commit("robot-1", "robot-1", 0, episode(3, 1))
        stats = host.stats()
        assert {k: v["size"] for k, v in stats.items()} == {"robot-0": 2, "robot-1": 3}
        assert sorted(p.name for p in tmp_path.iterdir()) == ["robot-0", "robot-1"]
        with pytest.raises(ValueError, match="a partition is a name"):
            host.commit("../x", "robot-0", 0, episode(2, 0))
        host.close()

    def test_a_killed_host_reopens_with_every_acknowledged_commit(self, tmp_path):
        ctx = mp.get_context("fork")
        child = ctx.Process(target=_commit_then_die, args=(str(tmp_path), [0, 1, 2]))
        child.start()
        child.join(60)
        assert child.exitcode == 0
        host = SuccessMemoryHost(tmp_path, D, H, A)  # reopens the partition on disk
        assert host.stats()["fleet"]["size"] == 9
        assert host.producer("fleet", "robot-0")["sequence"] == 2
        # the retry of the last commit (its ack lost with the process) is not written again
        assert host.commit("fleet", "robot-0", 2, episode(3, 2))["duplicate"]
        changes = host.changes("fleet", after=-1)
        assert changes["columns"]["episode"].tolist() == [0] * 3 + [1] * 3 + [2] * 3
        assert torch.allclose(torch.as_tensor(changes["columns"]["key"][3:6]),
                              torch.as_tensor(episode(3, 1)["columns"]["key"]))
        host.close()

    def test_changes_waits_for_a_commit(self, tmp_path):
        import threading
        import time

        host = SuccessMemoryHost(tmp_path, D, H, A)
        got = {}

        def poll():
            start = time.monotonic()
            got["payload"] = host.changes("fleet", after=-1, wait_s=20.0)
            got["waited"] = time.monotonic() - start

        thread = threading.Thread(target=poll)
        thread.start()
        time.sleep(0.3)
        host.commit("fleet", "robot-0", 0, episode(2, 0))
        thread.join(10)
        assert got["payload"]["last"] == 0 and got["payload"]["columns"]["episode"].tolist() == [0, 0]
        assert 0.25 < got["waited"] < 10  # woken by the commit, not by the 20 s timeout
        empty = host.changes("fleet", after=0, wait_s=0.05)
        assert empty["columns"] == {} and empty["last"] == 0
        host.close()


class TestFleetMemoryReplica:
    def test_replicas_hold_the_hosts_rows_in_its_order(self, tmp_path):
        host = SuccessMemoryHost(tmp_path, D, H, A, capacity=7)
        replicas = [FleetMemoryReplica(host, D, H, A, source=f"robot-{i}", capacity=7,
                                       verify=False) for i in range(2)]
        for e in range(6):  # alternate robots; the FIFO wraps (capacity 7, 3 rows an episode)
            robot = replicas[e % 2]
            record(robot, 3, seed=e)
            result = robot.commit(0, torch.zeros(4), task="transfer_cube")
            assert result.episode == e and result.written == 3
        for r in replicas:
            r.catch_up()
        served = host.changes("fleet", after=-1)["columns"]
        for r in replicas:
            mine = r.chronological()
            assert mine["episode"].tolist() == served["episode"].tolist()
            assert torch.equal(mine["key"], torch.as_tensor(served["key"]))
            assert torch.equal(mine["actions"], torch.as_tensor(served["actions"]))
            assert r.stats()["tasks"] == {"transfer_cube": 0}
            assert set(r.task_mask("transfer_cube").tolist()) == {True}
            assert len(r) == 7
        stats = replicas[0].fleet_stats()
        assert stats["acknowledged"] == 3 and stats["unacknowledged"] == 0
        assert stats["visible_delay_s"]["n"] >= 1
        for r in replicas:
            r.close()
        host.close()

    def test_commits_are_logged_and_a_restarted_robot_continues_its_sequence(self, tmp_path):
        host = SuccessMemoryHost(tmp_path / "memory", D, H, A)
        acks = tmp_path / "acks.jsonl"
        robot = FleetMemoryReplica(host, D, H, A, source="robot-0", acks=acks, verify=False)
        for e in range(2):
            record(robot, 2, seed=e)
            robot.commit(0, torch.zeros(3))
        robot.close()
        # a commit the host wrote whose acknowledgement the robot never logged (killed between)
        host.commit("fleet", "robot-0", 2, episode(2, 9))
        again = FleetMemoryReplica(host, D, H, A, source="robot-0", acks=acks, verify=False)
        assert len(again) == 6  # the whole partition, at start
        record(again, 2, seed=5)
        assert again.commit(0, torch.zeros(3)).episode == 3
        again.close()
        lines = [json.loads(line) for line in acks.read_text().splitlines()]
        assert [(x["sequence"], x["episode"], x["recovered"]) for x in lines] == [
            (0, 0, False), (1, 1, False), (2, 2, True), (3, 3, False)]
        host.close()

    def test_an_episode_the_host_refuses_is_dropped_and_the_robot_goes_on(self, tmp_path, caplog):
        host = SuccessMemoryHost(tmp_path, D, H, A)
        robot = FleetMemoryReplica(host, D, H, A, source="robot-0", verify=False)
        # another process with the same robot name committed meanwhile (a misconfiguration)
        host.commit("fleet", "robot-0", 0, episode(2, 0))
        host.commit("fleet", "robot-0", 1, episode(2, 1))
        record(robot, 2, seed=3)
        with caplog.at_level("ERROR", logger="rts_torchrl.fleet"):
            refused = robot.commit(0, torch.zeros(3))
        assert (refused.episode, refused.written) == (-1, 0)
        assert "refused episode 0" in caplog.text and "older than its last" in caplog.text
        record(robot, 2, seed=4)
        assert robot.commit(0, torch.zeros(3)).episode == 2  # renumbered after the host's record
        assert robot.fleet_stats()["refused"] == 1 and len(robot) == 6
        robot.close()
        host.close()

    def test_rejected_episodes_are_not_sent(self, tmp_path):
        host = SuccessMemoryHost(tmp_path, D, H, A)
        robot = FleetMemoryReplica(host, D, H, A, source="robot-0")  # verified: stage 4 needed
        record(robot, 3, seed=0)
        result = robot.commit(0, torch.tensor([0, 1, 1, 2]))
        assert not result.accepted and len(robot) == 0
        assert host.producer("fleet", "robot-0")["sequence"] == -1
        robot.close()
        host.close()

    def test_payload_and_errors(self, tmp_path):
        host = SuccessMemoryHost(tmp_path, D, H, A)
        with pytest.raises(ValueError, match="a replica lives in RAM"):
            FleetMemoryReplica(host, D, H, A, directory=tmp_path / "x")
        with pytest.raises(ValueError, match="poll_s must be > 0"):
            FleetMemoryReplica(host, D, H, A, poll_s=0)
        with pytest.raises(ValueError, match="the host's dimensions and capacity"):
            FleetMemoryReplica(host, D, H, A, capacity=100)  # the host's is unlimited
        with pytest.raises(ValueError, match="'key_dim': 6"):
            FleetMemoryReplica(host, D + 1, H, A)
        memory = SuccessMemory(D, H, A)
        memory.extend(torch.randn(2, D), torch.zeros(2, H, A))
        payload = episode_payload(memory.get(slice(0, 2)), "t")
        assert sorted(payload["columns"]) == sorted(
            ["key", "actions", "pad_mask", "step", "progress", "score"])
        with pytest.raises(ValueError, match="no \\['key'\\] column"):
            host.commit("fleet", "robot-0", 0, {"columns": {"actions": payload["columns"]["actions"]}})
        host.close()


class TestFleetConfig:
    @pytest.mark.parametrize("raw, message", [
        ({"robots": 0}, "robots must be an integer >= 1"),
        ({"arms": ["base", "rts"]}, "a fleet deploys the RtS arm"),
        ({"scope": "all"}, "scope must be one of"),
        ({"restarts": -1}, "restarts must be an integer in"),
        ({"address": "auto", "cpus": 2}, "drop one of them"),
        ({"commit_timeout_s": 0}, "commit_timeout_s must be > 0"),
    ])
    def test_bad_settings_say_what_to_do(self, raw, message):
        with pytest.raises(ValueError, match=message):
            FleetConfig.from_dict(raw)

    def test_task_scope_retrieves_only_the_robots_task(self):
        from rts_torchrl.deploy.build import key_dim_of, make_policy
        from rts_torchrl.deploy.config import resolve_checkpoint
        from rts_torchrl.policies import ReferenceVLA

        cfg = FleetConfig.from_dict({"scope": "task"})
        assert cfg.rts.same_task and not FleetConfig().rts.same_task
        frozen = ReferenceVLA.load(str(resolve_checkpoint(cfg.checkpoint)))
        memory = SuccessMemory(key_dim_of(frozen), frozen.chunk_size, frozen.action_dim)
        assert make_policy(cfg, frozen, memory, "rts").retriever.task == "transfer_cube"
        assert make_policy(FleetConfig(), frozen, memory, "rts").retriever.task is None
