"""A persisted SuccessMemory under faults: SIGKILLs mid-commit, two writers, planted pickles,
damaged directories. Real files and processes; the full count runs in benchmarks/fault_memory.py."""

import json
import os
import pickle
import random
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
import torch

from rts_torchrl.memory import SuccessMemory
from tests.memory import faults


# ----------------------------------------------------------------------------- kills
@pytest.mark.parametrize("name", ["fifo", "unlimited"])
def test_sigkill_at_random_moments_keeps_exactly_the_acknowledged_episodes(tmp_path, name):
    rng = random.Random(hash(name) % 1000)
    directory = tmp_path / name
    total = 0
    for _ in range(6):  # each kill continues the memory the previous one left
        kill = faults.kill_round(directory, name, seed=3, delay=rng.uniform(0.05, 0.7))
        got = faults.verify(directory, name, seed=3, last_ack=kill["last_ack"])
        assert got["ok"] and got["lost"] == 0, (kill, got)
        assert SuccessMemory.check(directory)["ok"]
        total = got["committed"]
    if name == "fifo":
        assert total * 3 > faults.CONFIGS["fifo"]["capacity"]  # the ring did wrap
    # a rerun continues and finishes
    proc = faults.spawn(directory, name, seed=3, limit=total + 3)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert faults.verify(directory, name, seed=3, last_ack=total + 2)["ok"]


# --------------------------------------------------------------------------- writers
HOLDER = textwrap.dedent(
    """
    import sys, time, torch
    from rts_torchrl.memory import SuccessMemory
    memory = SuccessMemory(3, 2, 1, capacity=10, directory=sys.argv[1])
    memory.extend(torch.ones(2, 3), torch.zeros(2, 2, 1))
    print("ready", flush=True)
    time.sleep(60)
    """
)


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], cwd=faults.REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()[-2000:]
        with pytest.raises(RuntimeError, match=f"in use by process {proc.pid}"):
            SuccessMemory(3, 2, 1, capacity=10, directory=tmp_path)
        with pytest.raises(RuntimeError, match=str(proc.pid)):
            SuccessMemory.repair(tmp_path)
        # readers need no lock
        reader = SuccessMemory.open(tmp_path, read_only=True)
        assert len(reader) == 2
        with pytest.raises(RuntimeError, match="read-only"):
            reader.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    finally:
        proc.kill()
        proc.wait()
    # the lock dies with its process
    with SuccessMemory.open(tmp_path) as memory:
        memory.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    assert len(SuccessMemory.open(tmp_path, read_only=True)) == 3


def test_a_second_writer_in_the_same_process_is_refused(tmp_path):
    first = SuccessMemory(3, 2, 1, directory=tmp_path)
    with pytest.raises(RuntimeError, match=f"in use by process {os.getpid()}"):
        SuccessMemory.open(tmp_path)
    first.close()
    with pytest.raises(RuntimeError, match="closed"):
        first.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    with SuccessMemory.open(tmp_path) as second:
        second.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    del second
    SuccessMemory.open(tmp_path)  # released on exit of the with block
    # an abandoned memory's lock goes with it
    SuccessMemory.open(tmp_path)


LEFT_OPEN = textwrap.dedent("""
    import sys, torch
    from rts_torchrl.memory import SuccessMemory
    memory = SuccessMemory(3, 2, 1, directory=sys.argv[1])
    memory.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    holder = [memory]  # still referenced when the interpreter shuts down
""")


def test_a_writer_left_open_at_exit_releases_its_lock_quietly(tmp_path):
    done = subprocess.run([sys.executable, "-c", LEFT_OPEN, str(tmp_path)], cwd=faults.REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    # its __del__ ran at shutdown (after the os module's globals were cleared) without noise
    assert "Exception ignored" not in done.stderr and "Traceback" not in done.stderr, done.stderr
    with SuccessMemory.open(tmp_path) as memory:  # the lock went with the process
        assert len(memory) == 1


def test_temporary_files_are_unique_per_writer_and_cleaned(tmp_path):
    with SuccessMemory(3, 2, 1, capacity=4, directory=tmp_path) as memory:
        for _ in range(6):
            memory.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["memory.json", "memory.lock", "storage_0"]


# --------------------------------------------------------------------------- pickles
class _Boom:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant_pickles(directory, marker):
    payload = pickle.dumps(_Boom(marker))
    storage = directory / "storage_0"
    for place in (directory / "memory.pkl", directory / "state_dict.pt", storage / "key.pickle",
                  storage / "other.pkl", storage / "evil.npy"):
        place.write_bytes(payload)
    np.save(storage / "objects.npy", np.array([_Boom(marker)], dtype=object), allow_pickle=True)
    # TensorDict's own metadata, which TorchRL's loader would follow into a pickled entry
    (storage / "meta.json").write_text(json.dumps({"_type": "<class 'tensordict.TensorDict'>",
                                                   "evil": {"type": "pickle"}}))
    (storage / "evil.pickle").write_bytes(payload)
    (storage / "storage_metadata.json").write_text(json.dumps({"is_pytree": False, "len": 2}))


def test_planted_pickles_never_run(tmp_path):
    directory = tmp_path / "m"
    marker = tmp_path / "MARKER"
    with SuccessMemory(3, 2, 1, capacity=4, directory=directory) as memory:
        memory.extend(torch.ones(2, 3), torch.zeros(2, 2, 1))
    _plant_pickles(directory, marker)
    with pytest.warns(UserWarning, match="ignoring .*memory.pkl.*never read"):
        reader = SuccessMemory.open(directory, read_only=True)
    assert len(reader) == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = SuccessMemory.check(directory)
        assert report["ok"] and any("memory.pkl" in n for n in report["notes"])
        with SuccessMemory.open(directory) as memory:
            for _ in range(5):  # wraps, grows nothing, rewrites the commit record
                memory.extend(torch.ones(1, 3), torch.zeros(1, 2, 1))
        SuccessMemory.repair(directory)
    # a storage file replaced by a pickle: refused as damaged, never loaded
    (directory / "storage_0" / "key.memmap").write_bytes(pickle.dumps(_Boom(marker)))
    with pytest.raises(ValueError, match="damaged.*rts memory repair"):
        SuccessMemory.open(directory, read_only=True)
    assert not marker.exists()


# ----------------------------------------------------------------- damaged directories
def _memory_with_entries(directory, n=7, capacity=16):
    with SuccessMemory(3, 2, 1, capacity=capacity, directory=directory) as memory:
        for e in range(n):
            memory.extend(torch.tensor([[1.0, float(e), 2.0]]), torch.full((1, 2, 1), float(e)),
                          episode=e)
        return memory.chronological()["episode"].tolist()


def _delete_memory_json(d):
    (d / "memory.json").unlink()


def _truncate_storage(d):
    path = d / "storage_0" / "actions.memmap"
    path.write_bytes(path.read_bytes()[: 5 * 2 * 4])  # 5 of 16 rows left


def _delete_storage(d):
    (d / "storage_0" / "key.memmap").unlink()


def _edit_length(d):
    meta = json.loads((d / "memory.json").read_text())
    (d / "memory.json").write_text(json.dumps({**meta, "length": 10, "rows": 10}))


def _zero_memory_json(d):
    (d / "memory.json").write_bytes(b"")


def _zero_storage_file(d):
    (d / "storage_0" / "episode.memmap").write_bytes(b"")


def _flip_a_row(d):
    path = d / "storage_0" / "key.memmap"
    raw = bytearray(path.read_bytes())
    raw[4] ^= 0xFF
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize(
    "damage, kept",
    [
        pytest.param(_delete_memory_json, 7, id="memory.json-deleted"),
        pytest.param(_zero_memory_json, 7, id="memory.json-zero-bytes"),
        pytest.param(_truncate_storage, 5, id="storage-file-truncated"),
        pytest.param(_delete_storage, 0, id="storage-file-deleted"),
        pytest.param(_zero_storage_file, 0, id="storage-file-zero-bytes"),
        pytest.param(_edit_length, 7, id="length-edited"),
        pytest.param(_flip_a_row, 0, id="bytes-flipped"),
    ],
)
def test_damaged_directory_is_refused_checked_and_repaired(tmp_path, damage, kept):
    directory = tmp_path / "m"
    episodes = _memory_with_entries(directory)
    damage(directory)
    before = sorted((p.relative_to(directory), p.stat().st_size) for p in directory.rglob("*"))
    for opener in (lambda: SuccessMemory.open(directory, read_only=True),
                   lambda: SuccessMemory.open(directory),
                   lambda: SuccessMemory(3, 2, 1, capacity=16, directory=directory)):
        with pytest.raises(ValueError) as err:
            opener()
        message = str(err.value)
        assert "\n" not in message and f"rts memory repair dir={directory}" in message, message
    # refusing changed nothing (no fresh memory on top of the old entries)
    assert sorted((p.relative_to(directory), p.stat().st_size)
                  for p in directory.rglob("*") if p.name != "memory.lock") == [
        x for x in before if x[0].name != "memory.lock"]
    report = SuccessMemory.check(directory)
    assert not report["ok"] and report["problems"] and report["entries"] == kept
    repaired = SuccessMemory.repair(directory)
    assert repaired["repaired"] and repaired["kept"] == kept
    memory = SuccessMemory.open(directory, read_only=True)
    assert len(memory) == kept
    if kept:
        assert memory.chronological()["episode"].tolist() == episodes[:kept]
        assert torch.isfinite(memory.keys()).all()
    assert SuccessMemory.check(directory)["ok"]


def test_zero_byte_torchrl_metadata_is_never_read(tmp_path):
    directory = tmp_path / "m"
    episodes = _memory_with_entries(directory)
    for name in ("storage_metadata.json", "meta.json"):  # what a kill left under TorchRL's dumps
        (directory / "storage_0" / name).write_bytes(b"")
    assert SuccessMemory.open(directory, read_only=True).chronological()["episode"].tolist() == episodes


def test_interrupted_fifo_commit_is_rolled_back(tmp_path):
    """The journal of an overwrite that never got its commit record restores the old rows."""
    from rts_torchrl.memory import persistence

    directory = tmp_path / "m"
    episodes = _memory_with_entries(directory, n=6, capacity=4)  # wrapped: 2..5
    meta = json.loads((directory / "memory.json").read_text())
    fields = persistence.schema(3, 2, 1)
    arrays = persistence.map_generation(directory / "storage_0", fields, 4, writable=True)
    positions = np.array([2, 3])
    persistence.write_journal(directory, meta["commit"], 0, positions, arrays)
    arrays["episode"][positions] = 99  # the kill came after the rows, before memory.json
    arrays["key"][positions] = 0.0
    persistence.flush(arrays)
    assert SuccessMemory.check(directory)["ok"]  # a reopen would roll it back
    assert SuccessMemory.open(directory, read_only=True).chronological()["episode"].tolist() == episodes
    assert (directory / "memory.journal").exists()  # readers change nothing
    with SuccessMemory.open(directory) as memory:
        assert memory.chronological()["episode"].tolist() == episodes
    assert not (directory / "memory.journal").exists()


def test_growth_extends_the_files_in_place(tmp_path):
    directory = tmp_path / "m"
    with SuccessMemory(3, 2, 1, directory=directory, initial_size=2) as memory:
        memory.extend(torch.ones(2, 3), torch.zeros(2, 2, 1))
        inode = (directory / "storage_0" / "key.memmap").stat().st_ino
        memory.extend(torch.ones(3, 3), torch.zeros(3, 2, 1))  # 2 -> 8 rows
        assert memory.max_size == 8
        assert (directory / "storage_1" / "key.memmap").stat().st_ino == inode  # not copied
        assert not (directory / "storage_0").exists()
        state = memory.state_dict()  # shares the storage: no copy
        assert state["entries"]["key"].data_ptr() == memory.keys().data_ptr()
    assert len(SuccessMemory.open(directory, read_only=True)) == 5


def test_memory_json_deleted_is_not_overwritten_by_a_new_memory(tmp_path):
    directory = tmp_path / "m"
    _memory_with_entries(directory)
    (directory / "memory.json").unlink()
    with pytest.raises(ValueError, match="memory.json is missing.*refusing to start over"):
        SuccessMemory(3, 2, 1, capacity=16, directory=directory)
    assert not (directory / "memory.json").exists()


def test_readers_and_check_during_live_commits_see_a_committed_state(tmp_path):
    directory = tmp_path / "m"
    proc = faults.spawn(directory, "fifo", seed=5)
    try:
        assert proc.stdout.readline().startswith("ready")
        seen = []
        for _ in range(15):  # the child overwrites rows of the wrapped ring meanwhile
            memory = SuccessMemory.open(directory, read_only=True)
            seen.append(len(memory))
            assert torch.isfinite(memory.keys()).all()
            assert SuccessMemory.check(directory)["ok"]
    finally:
        proc.kill()
        proc.wait()
    assert seen[-1] > 0


def test_commit_syncs_only_its_blocks_and_open_unmaps_the_checksum_pass(tmp_path):
    """flush(blocks) writes those rows' bytes to the file (read back with a plain file
    read); unmapping the pages leaves the values readable (they fault back in from the cache)."""
    from rts_torchrl.memory import persistence

    fields = persistence.schema(3, 2, 1)
    path = tmp_path / "storage_0"
    persistence.create_generation(path, fields, 3000, {"max_size": 3000})
    arrays = persistence.map_generation(path, fields, 3000, writable=True)
    arrays["episode"][2050:2060] = 7  # rows of block 2
    persistence.flush(arrays, {2})
    on_disk = np.fromfile(path / "episode.memmap", dtype=arrays["episode"].dtype)
    assert (on_disk[2050:2060] == 7).all() and (on_disk[:2050] == 0).all()
    persistence._release_rows(arrays, 0, 3000)
    assert (arrays["episode"][2050:2060] == 7).all()
    with SuccessMemory(3, 2, 1, directory=tmp_path / "m") as memory:
        memory.extend(torch.ones(2100, 3), torch.zeros(2100, 2, 1), episode=5)
    with SuccessMemory.open(tmp_path / "m", read_only=True) as again:
        assert len(again) == 2100 and bool((again.get(slice(0, 2100))["episode"] == 5).all())
