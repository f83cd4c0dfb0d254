"""ApproximateKeyIndex: the approximate search against the exact one, through the memory's
life (commits, FIFO eviction, rewrites, persistence, a process that dies without closing)."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from rts_torchrl.functional import cosine_topk
from rts_torchrl.memory import ApproximateKeyIndex, SuccessMemory

REPO = Path(__file__).resolve().parents[2]
D, H, A = 16, 2, 1


def clustered(n, seed=0, centres=12):
    """Unit keys around a few centres (the structure deployment keys have)."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.randn(centres, D, generator=gen)
    keys = c[torch.randint(0, centres, (n,), generator=gen)] + 0.2 * torch.randn(n, D, generator=gen)
    return torch.nn.functional.normalize(keys, dim=-1)


def fill(memory, keys, episode=0):
    actions = torch.arange(keys.shape[0], dtype=torch.float32).view(-1, 1, 1).expand(-1, H, A)
    memory.extend(keys, actions, episode=episode)


def exact(memory, query, k, valid=None):
    query = torch.nn.functional.normalize(query, dim=-1)  # what search does, bit for bit
    return cosine_topk(query, memory.keys(), k, valid=valid, normalized=True)


def persisted(directory, n, seed, capacity=None, **index):
    """A closed memory of ``n`` clustered entries in ``directory``, its index saved."""
    index = {"min_size": 50, "nprobe": 10_000, **index}
    with SuccessMemory(D, H, A, capacity=capacity, directory=directory,
                       index=ApproximateKeyIndex(**index)) as memory:
        fill(memory, clustered(n, seed=seed))


def assert_same_as_exact(memory, query, k=10, valid=None):
    sims, rows, mask = memory.search(query, k, valid=valid)
    ref_sims, ref_rows, ref_mask = exact(memory, query, k, valid)
    assert torch.equal(mask, ref_mask)
    torch.testing.assert_close(sims, ref_sims, atol=1e-5, rtol=0)
    # ties aside, the same rows (compare sets per query: equal sims may swap places)
    for r, rr in zip(rows.tolist(), ref_rows.tolist()):
        assert set(r) == set(rr)


def test_every_cell_scanned_is_the_exact_search():
    index = ApproximateKeyIndex(min_size=100, nprobe=10_000)
    memory = SuccessMemory(D, H, A, index=index)
    fill(memory, clustered(600))
    assert index.ready(memory) and index.ntotal == 600 and index.nlist_trained == 24  # sqrt(600)
    query = clustered(7, seed=1)
    assert_same_as_exact(memory, query)
    # the same contract as cosine_topk: threshold gate, padding past N
    sims, rows, mask = memory.search(query, 4, threshold=0.9)
    ref = cosine_topk(query, memory.keys(), 4, 0.9)
    assert torch.equal(mask, ref[2])


def test_below_min_size_the_search_is_exact():
    index = ApproximateKeyIndex(min_size=1000)
    memory = SuccessMemory(D, H, A, index=index)
    fill(memory, clustered(300))
    assert not index.ready(memory) and index.ntotal == 0
    query = clustered(3, seed=2)
    for got, ref in zip(memory.search(query, 5), exact(memory, query, 5)):
        assert torch.equal(got, ref)


def test_few_cells_find_the_clustered_neighbours():
    """nprobe << nlist: recall@10 against the exact search on clustered keys."""
    index = ApproximateKeyIndex(min_size=100, nprobe=8)
    memory = SuccessMemory(D, H, A, index=index)
    fill(memory, clustered(4000))
    assert index.nlist_trained == 63
    query = clustered(50, seed=3)
    _, rows, _ = memory.search(query, 10)
    _, ref, _ = exact(memory, query, 10)
    recall = sum(len(set(a) & set(b)) for a, b in zip(rows.tolist(), ref.tolist())) / ref.numel()
    assert recall >= 0.9


def test_fifo_eviction_replaces_rows_and_retrains_on_growth():
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    memory = SuccessMemory(D, H, A, capacity=300, index=index)
    keys = clustered(1000, seed=4)
    for start in range(0, 1000, 40):  # 25 commits of 40 entries, wrapping the ring 3 times
        fill(memory, keys[start:start + 40], episode=start)
        assert index.ntotal == (len(memory) if len(memory) >= 50 else 0)
    assert len(memory) == 300 and index.events["builds"] >= 2  # trained at 80, again at 400 rows written (320 >= 4 x 80)
    assert_same_as_exact(memory, clustered(5, seed=5))
    # the index holds exactly the memory's current vectors, row for row
    for row in (0, 17, 299):
        assert torch.allclose(torch.from_numpy(index._index.reconstruct(row)), memory.keys()[row])


def test_task_mask_and_too_few_valid_fall_back_to_exact():
    index = ApproximateKeyIndex(min_size=50, nprobe=2)
    memory = SuccessMemory(D, H, A, index=index)
    keys = clustered(400, seed=6)
    memory.extend(keys[:390], torch.zeros(390, H, A), task="a")
    memory.extend(keys[390:], torch.zeros(10, H, A), task="b")  # 10 rows of task b
    valid = memory.task_mask("b")
    query = clustered(4, seed=7)
    sims, rows, mask = memory.search(query, 10, valid=valid)
    ref = exact(memory, query, 10, valid)
    assert bool(valid[rows].all())
    for r, rr in zip(rows.tolist(), ref[1].tolist()):
        assert set(r) == set(rr)  # every one of the 10 task-b rows, found exactly


def test_load_state_dict_rebuilds_the_index():
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    memory = SuccessMemory(D, H, A, index=index)
    fill(memory, clustered(200, seed=8))
    other = SuccessMemory(D, H, A)
    fill(other, clustered(150, seed=9))
    memory.load_state_dict(other.state_dict())
    assert index.ntotal == 150
    assert_same_as_exact(memory, clustered(4, seed=10))


def test_persisted_index_is_saved_loaded_and_caught_up(tmp_path):
    d = tmp_path / "mem"
    persisted(d, 450, seed=11, capacity=500)
    meta = json.loads((d / "index.json").read_text())
    assert meta["rows"] == 450 and (d / meta["file"]).exists()
    assert SuccessMemory.check(d)["ok"]  # the index files are the memory's own
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    with SuccessMemory.open(d, index=index) as memory:
        assert index.events == {"builds": 0, "loads": 1, "saves": 0, "rebuilt_because": None,
                                "mapped": False}  # a writer reads the lists into RAM
        assert_same_as_exact(memory, clustered(4, seed=12))
        fill(memory, clustered(200, seed=13))  # wraps the ring: rows 450..649
        assert index.ntotal == 500
        assert_same_as_exact(memory, clustered(4, seed=14))


def lists(index):
    """Every cell's (ids, codes) of an IVF index."""
    import faiss

    invlists = faiss.extract_index_ivf(index).invlists
    out = []
    for cell in range(invlists.nlist):
        n = invlists.list_size(cell)
        ids = faiss.rev_swig_ptr(invlists.get_ids(cell), n).copy() if n else []
        codes = faiss.rev_swig_ptr(invlists.get_codes(cell), n * invlists.code_size).copy() \
            if n else []
        out.append((list(ids), bytes(codes)))
    return out


@pytest.mark.parametrize("nlist", [None, 64])  # 64 cells and more: two threads grow them
def test_a_loaded_writer_index_keeps_its_lists_and_takes_adds(tmp_path, nlist):
    # the writer's lists get spare capacity on load (no reallocation on the next commits'
    # adds); their contents are those of the saved file, read without it
    import faiss

    d = tmp_path / "mem"
    persisted(d, 450, seed=31, capacity=500, nlist=nlist)
    saved = faiss.read_index(str(d / json.loads((d / "index.json").read_text())["file"]))
    assert saved.nlist == (21 if nlist is None else 64)
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000, nlist=nlist)
    with SuccessMemory.open(d, index=index) as memory:
        assert lists(index._index) == lists(saved)
        assert_same_as_exact(memory, clustered(4, seed=32))
        fill(memory, clustered(120, seed=33), episode=1)  # FIFO: 70 evicted, 120 added
        assert index.ntotal == 500
        assert_same_as_exact(memory, clustered(4, seed=34))


def test_a_reader_maps_a_current_index_and_reads_a_stale_one(tmp_path):
    d = tmp_path / "mem"
    persisted(d, 450, seed=22, capacity=500)
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    with SuccessMemory.open(d, read_only=True, index=index) as reader:
        assert index.events["loads"] == 1 and index.events["mapped"]
        assert_same_as_exact(reader, clustered(4, seed=23))
    # the writer commits after its last save, then dies without saving (no close)
    writer = SuccessMemory.open(d, index=ApproximateKeyIndex(min_size=50, save_every=10_000))
    fill(writer, clustered(100, seed=24))
    writer._lock.release()
    writer._lock = None
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    with SuccessMemory.open(d, read_only=True, index=index) as reader:
        assert index.events["loads"] == 1 and not index.events["mapped"]  # caught up in RAM
        assert index.ntotal == 500
        assert_same_as_exact(reader, clustered(4, seed=25))


CHILD = """
import os, sys, torch
sys.path.insert(0, {repo!r})
from tests.memory.test_index import clustered, fill
from rts_torchrl.memory import ApproximateKeyIndex, SuccessMemory
memory = SuccessMemory.open({d!r}, index=ApproximateKeyIndex(min_size=50, nprobe=10_000,
                                                              save_every=10_000))
fill(memory, clustered(120, seed=15))   # committed, index not saved (save_every)
os._exit(0)                             # dies without close(): like a kill after the commit
"""


def test_a_process_dying_after_commits_leaves_an_index_that_catches_up(tmp_path):
    d = tmp_path / "mem"
    persisted(d, 250, seed=16, capacity=300)
    code = textwrap.dedent(CHILD.format(repo=str(REPO), d=str(d)))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((d / "index.json").read_text())["rows"] == 250  # the stale save
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    with SuccessMemory.open(d, index=index) as memory:
        assert memory._rows == 370 and len(memory) == 300
        assert index.events["loads"] == 1 and index.events["builds"] == 0
        assert index.ntotal == 300
        assert_same_as_exact(memory, clustered(6, seed=17))


def test_a_damaged_or_foreign_index_is_rebuilt_with_a_warning(tmp_path):
    d = tmp_path / "mem"
    persisted(d, 200, seed=18)
    meta = json.loads((d / "index.json").read_text())
    (d / meta["file"]).write_bytes(b"not an index")
    index = ApproximateKeyIndex(min_size=50, nprobe=10_000)
    with pytest.warns(RuntimeWarning, match="rebuilding the index of"):
        memory = SuccessMemory.open(d, index=index)
    assert index.events["builds"] == 1 and index.ntotal == 200
    assert_same_as_exact(memory, clustered(3, seed=19))
    memory.close()
    # an index whose vectors are not the memory's (the entries were rewritten by repair)
    with SuccessMemory.open(d) as plain:  # no index: the files stay as they are
        state = plain.state_dict()
    persisted(tmp_path / "other", 200, seed=20, nprobe=32)
    other_meta = json.loads((tmp_path / "other" / "index.json").read_text())
    (d / meta["file"]).unlink(missing_ok=True)
    for name in (other_meta["file"], "index.json"):
        (d / name).write_bytes((tmp_path / "other" / name).read_bytes())
    with pytest.warns(RuntimeWarning, match="differ from the memory's keys"):
        SuccessMemory.open(d, index=ApproximateKeyIndex(min_size=50)).close()
    assert len(state["entries"]) == 200


def test_bad_settings_fail_clearly():
    for kwargs, match in (({"nprobe": 0}, "nprobe must be >= 1"),
                          ({"nlist": 0}, "nlist must be >= 1"),
                          ({"rebuild_growth": 1.0}, "rebuild_growth must be > 1"),
                          ({"min_size": -1}, "min_size must be >= 0")):
        with pytest.raises(ValueError, match=match):
            ApproximateKeyIndex(**kwargs)
    with pytest.raises(TypeError, match="index must be an ApproximateKeyIndex"):
        SuccessMemory(D, H, A, index="ivf")
    memory = SuccessMemory(D, H, A, index=ApproximateKeyIndex(min_size=1))
    with pytest.raises(ValueError, match=r"query must be \[B, 16\]"):
        memory.search(torch.zeros(1, 3), 2)


def test_a_non_finite_query_names_where_it_is_bad():
    """The exact and the approximate search both refuse NaN/Inf queries, naming the value."""
    for index in (None, ApproximateKeyIndex(min_size=50)):
        memory = SuccessMemory(D, H, A, index=index)
        fill(memory, clustered(100))
        query = clustered(2, seed=3)
        query[1, 5] = float("nan")
        with pytest.raises(ValueError, match=r"SuccessMemory.search: the query must be finite, "
                                             r"got 1 NaN and 0 Inf .*first at index \(1, 5\)"):
            memory.search(query, 3)
