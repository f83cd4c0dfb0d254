"""SuccessRetriever against a naive cosine / sort / threshold loop over the memory."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import SuccessRetriever

D, H, A = 6, 3, 2


def filled_memory(n=12, seed=0, capacity=None, tasks=None):
    gen = torch.Generator().manual_seed(seed)
    memory = SuccessMemory(D, H, A, capacity=capacity)
    for i in range(n):
        task = 0 if tasks is None else tasks[i]
        memory.extend(torch.randn(1, D, generator=gen), torch.randn(1, H, A, generator=gen),
                      episode=i, task=task)
    return memory


def naive(query, memory, k, gamma, valid=None):
    """Cosine with every stored key (float64), sorted by decreasing similarity, gated."""
    keys = memory.keys().double().numpy()
    rows = []
    for q in query.double().numpy():
        sims = keys @ q / (np.linalg.norm(keys, axis=1) * np.linalg.norm(q))
        candidates = [i for i in range(len(keys)) if valid is None or valid[i]]
        order = sorted(candidates, key=lambda i: -sims[i])[:k]
        rows.append([(i, sims[i], sims[i] >= gamma) for i in order])
    return rows


def retrieve(retriever, query):
    td = TensorDict({("rts", "key"): query}, batch_size=[query.shape[0]])
    return retriever(td)


def unit(x):
    return x / x.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("k, gamma", [(1, -1.0), (4, 0.0), (5, 0.3), (12, -1.0)])
def test_matches_naive_loop(k, gamma):
    memory = filled_memory()
    query = unit(torch.randn(3, D, generator=torch.Generator().manual_seed(5)))
    td = retrieve(SuccessRetriever(memory, k=k, gamma_sim=gamma), query)
    actions = memory.get(slice(0, len(memory)))["actions"]
    for b, row in enumerate(naive(query, memory, k, gamma)):
        assert td["rts", "cand_index"][b].tolist() == [i for i, _, _ in row]
        np.testing.assert_allclose(td["rts", "sims"][b].numpy(), [s for _, s, _ in row], atol=1e-6)
        assert td["rts", "cand_mask"][b].tolist() == [bool(m) for _, _, m in row]
        # the candidates' stored action windows, row by row
        for j, (i, _, _) in enumerate(row):
            assert torch.equal(td["rts", "cand_actions"][b, j], actions[i])
    assert td["rts", "cand_actions"].shape == (3, k, H, A)


def test_threshold_gate():
    memory = SuccessMemory(2, 1, 1)
    angles = torch.tensor([0.0, 0.3, 0.8, 1.4])
    memory.extend(torch.stack([angles.cos(), angles.sin()], -1), angles.reshape(4, 1, 1))
    td = retrieve(SuccessRetriever(memory, k=4, gamma_sim=float(np.cos(0.5))),
                  torch.tensor([[1.0, 0.0]]))
    # cos(0) and cos(0.3) pass cos(0.5); cos(0.8), cos(1.4) do not
    assert td["rts", "cand_index"].tolist() == [[0, 1, 2, 3]]
    assert td["rts", "cand_mask"].tolist() == [[True, True, False, False]]
    torch.testing.assert_close(td["rts", "sims"][0], angles.cos())
    assert td["rts", "cand_actions"][0, :, 0, 0].tolist() == angles.tolist()


def test_fewer_entries_than_k():
    memory = filled_memory(n=3)
    td = retrieve(SuccessRetriever(memory, k=5), unit(torch.randn(2, D)))
    assert td["rts", "cand_mask"][:, :3].all() and not td["rts", "cand_mask"][:, 3:].any()
    assert torch.isinf(td["rts", "sims"][:, 3:]).all()


def test_empty_memory_all_masked():
    memory = SuccessMemory(D, H, A)
    td = retrieve(SuccessRetriever(memory, k=4, gamma_sim=0.5), unit(torch.randn(2, D)))
    assert not td["rts", "cand_mask"].any()
    assert td["rts", "cand_mask"].shape == (2, 4)
    assert torch.equal(td["rts", "cand_actions"], torch.zeros(2, 4, H, A))
    assert (td["rts", "sims"] == float("-inf")).all()
    assert td["rts", "cand_index"].dtype == torch.long


def test_capacity_zero_memory_all_masked():
    memory = SuccessMemory(D, H, A, capacity=0)
    memory.extend(torch.randn(2, D), torch.randn(2, H, A))
    td = retrieve(SuccessRetriever(memory, k=2), unit(torch.randn(1, D)))
    assert not td["rts", "cand_mask"].any()


def test_task_restriction():
    tasks = ["pick" if i % 3 else "place" for i in range(12)]
    memory = filled_memory(tasks=tasks)
    query = unit(torch.randn(2, D, generator=torch.Generator().manual_seed(2)))
    valid = [t == "place" for t in tasks]
    td = retrieve(SuccessRetriever(memory, k=6, task="place"), query)
    for b, row in enumerate(naive(query, memory, 6, -1.0, valid)):
        # 4 "place" entries: 4 candidates, then masked padding
        assert td["rts", "cand_index"][b, :4].tolist() == [i for i, _, _ in row]
        assert td["rts", "cand_mask"][b].tolist() == [True] * 4 + [False] * 2
    picked = td["rts", "cand_index"][td["rts", "cand_mask"]]
    assert all(tasks[i] == "place" for i in picked.tolist())
    td = retrieve(SuccessRetriever(memory, k=3, task="unknown"), query)
    assert not td["rts", "cand_mask"].any()


def test_indices_refer_to_storage_rows_after_wraparound():
    memory = filled_memory(n=9, capacity=5)  # 4 evicted, the ring has wrapped
    query = memory.chronological()["key"][[1, 3]]  # exact stored keys
    td = retrieve(SuccessRetriever(memory, k=2), query)
    episodes = memory.get(td["rts", "cand_index"][:, 0])["episode"]
    assert episodes.tolist() == memory.chronological()["episode"][[1, 3]].tolist()
    assert torch.equal(td["rts", "cand_actions"][:, 0], memory.chronological()["actions"][[1, 3]])
    torch.testing.assert_close(td["rts", "sims"][:, 0], torch.ones(2))


def test_memmap_memory_on_disk(tmp_path):
    ram = filled_memory(n=8, seed=3)
    disk = SuccessMemory(D, H, A, directory=tmp_path / "memory")
    data = ram.chronological()
    disk.extend(data["key"], data["actions"], episode=data["episode"])
    disk.close()  # one writer per directory: release it before reopening
    reopened = SuccessMemory(D, H, A, directory=tmp_path / "memory")
    query = unit(torch.randn(2, D, generator=torch.Generator().manual_seed(9)))
    a = retrieve(SuccessRetriever(ram, k=3), query.clone())
    b = retrieve(SuccessRetriever(reopened, k=3), query.clone())
    # (keys are re-normalised on the way in, so similarities agree to rounding)
    torch.testing.assert_close(b["rts", "sims"], a["rts", "sims"])
    for key in ("cand_index", "cand_actions", "cand_mask"):
        assert torch.equal(torch.as_tensor(a["rts", key]), torch.as_tensor(b["rts", key])), key


def test_non_unit_query_uses_cosine():
    # the module documents cosine similarity; a query that is not unit-norm (a user key
    # wired through set_keys) must still be compared by cosine, and gated on that scale
    memory = filled_memory()
    query = 3.0 * unit(torch.randn(2, D, generator=torch.Generator().manual_seed(4)))
    td = retrieve(SuccessRetriever(memory, k=3, gamma_sim=0.2), query)
    for b, row in enumerate(naive(query, memory, 3, 0.2)):
        np.testing.assert_allclose(td["rts", "sims"][b].numpy(), [s for _, s, _ in row], atol=1e-6)
        assert td["rts", "cand_mask"][b].tolist() == [bool(m) for _, _, m in row]


def test_memory_growth_is_seen():
    memory = SuccessMemory(2, 1, 1)
    retriever = SuccessRetriever(memory, k=1)
    query = torch.tensor([[1.0, 0.0]])
    assert not retrieve(retriever, query)["rts", "cand_mask"].any()
    memory.extend(torch.tensor([[0.0, 1.0]]), torch.full((1, 1, 1), 3.0))
    td = retrieve(retriever, query)
    assert td["rts", "cand_mask"].all() and td["rts", "cand_actions"].item() == 3.0


def test_set_keys():
    memory = filled_memory(n=4)
    retriever = SuccessRetriever(memory, k=2).set_keys(key="q", cand_mask=("out", "mask"))
    assert retriever.in_keys == ["q"]
    assert ("out", "mask") in retriever.out_keys
    td = retriever(TensorDict(q=unit(torch.randn(1, D)), batch_size=[1]))
    assert td["out", "mask"].shape == (1, 2)


def test_invalid_k():
    with pytest.raises(ValueError, match="k"):
        SuccessRetriever(SuccessMemory(2, 1, 1), k=0)


def test_one_query_search_is_the_memorys_general_search_bit_for_bit(monkeypatch):
    """The lean one-query path (SuccessMemory._exact_one) returns what the general search
    returns, bit for bit, and steps aside for a task, too few entries or a NaN key."""
    from rts_torchrl.functional import cosine_topk

    gen = torch.Generator().manual_seed(7)
    memory = filled_memory(n=40, seed=3)
    # exact ties: a key stored twice, and the gate at a stored similarity
    memory.extend(memory.keys()[:1].clone(), torch.zeros(1, H, A), episode=99)
    query = torch.randn(1, D, generator=gen)
    unit_query = torch.nn.functional.normalize(query, dim=-1)
    gammas = [-1.0, 0.0, float((unit_query @ memory.keys().T)[0, 5]), 2.0, float("-inf")]
    calls = []
    exact_one = SuccessMemory._exact_one

    def counted(self, *args, **kwargs):
        out = exact_one(self, *args, **kwargs)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(SuccessMemory, "_exact_one", counted)
    for k in (1, 5, 41):
        for gamma in gammas:
            retriever = SuccessRetriever(memory, k=k, gamma_sim=gamma)
            calls.clear()
            got = retriever.search(query)
            assert calls == [True]
            want = cosine_topk(unit_query, memory.keys(), k, gamma, normalized=True)
            for x, y in zip(got, want):
                assert x.dtype == y.dtype and torch.equal(x, y)
            td = retrieve(retriever, query)
            assert torch.equal(td["rts", "cand_actions"][0],
                               memory.column("actions", want[1][0]))
    # more candidates than entries: the general path pads
    calls.clear()
    sims, rows, mask = SuccessRetriever(memory, k=50).search(query)
    assert calls and not any(calls)
    assert torch.isinf(sims[0, 41:]).all() and not mask[0, 41:].any()
    # a task restriction: the general path with the task mask
    tasks = filled_memory(n=8, tasks=[0, 1] * 4)
    calls.clear()
    assert (tasks.column("task")[SuccessRetriever(tasks, k=2, task=1).search(query)[1][0]]
            == 1).all()
    assert calls == []
    # a NaN stored key: the general path's error, naming the row
    memory._rb.storage._storage.get("key")[3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"rows \[3\] hold NaN"):
        SuccessRetriever(memory, k=3).search(query)


def test_a_search_of_your_own_on_the_memory_is_called(monkeypatch):
    """The lean one-query path steps aside for SuccessMemory.search replaced on the class,
    overridden in a subclass or set on the instance (e.g. the last-bit placebo of
    benchmarks/eval_karcher_kernel.py)."""
    query = unit(torch.randn(1, D, generator=torch.Generator().manual_seed(5)))
    calls = []

    class Logged(SuccessMemory):
        def search(self, *args, **kwargs):
            calls.append("subclass")
            return super().search(*args, **kwargs)

    logged = Logged(D, H, A)
    logged.extend(filled_memory(n=12).keys().clone(), torch.zeros(12, H, A))
    want = SuccessRetriever(filled_memory(n=12), k=3).search(query)
    got = SuccessRetriever(logged, k=3).search(query)
    assert calls == ["subclass"] and all(torch.equal(x, y) for x, y in zip(got, want))
    memory = filled_memory(n=12)
    shipped = SuccessMemory.search

    def moved(self, *args, **kwargs):  # every similarity moved up, as a placebo would
        calls.append("class")
        sims, rows, mask = shipped(self, *args, **kwargs)
        return sims + 1.0, rows, mask

    monkeypatch.setattr(SuccessMemory, "search", moved)
    got = SuccessRetriever(memory, k=3).search(query)
    assert calls[-1] == "class" and torch.equal(got[0], want[0] + 1.0)
    monkeypatch.undo()
    memory.search = lambda *args, **kwargs: calls.append("instance") or shipped(
        memory, *args, **kwargs)
    SuccessRetriever(memory, k=3).search(query)
    assert calls[-1] == "instance"
