"""Float16KeyCodes: the float16 pre-scan of the memory's exact search gives the float32
search's result (the bound of every score holds, so no row of the top k is missed), through
the memory's life (commits, FIFO overwrites, a replaced content)."""

import multiprocessing
import pickle

import pytest
import torch

from rts_torchrl.functional import _dtw_kernel
from rts_torchrl.functional.retrieval import _cosine_topk, float16_codes, float16_score_bound
from rts_torchrl.memory import Float16KeyCodes, SuccessMemory

needs_kernel = pytest.mark.skipif(not _dtw_kernel.kernel_available(),
                                  reason="the compiled library is unavailable (no C++ compiler)")


def unit(x):
    return torch.nn.functional.normalize(x, dim=-1)


def clustered(n, d, gen, spread=0.6):
    """Keys around one direction (relative noise up to ``spread``: many near-ties at the top)
    and a query on that direction."""
    centre = torch.randn(d, generator=gen)
    noise = torch.rand(n, 1, generator=gen) * spread
    keys = centre + noise * torch.randn(n, d, generator=gen) * centre.abs().mean()
    return keys, unit(centre)[None]


def exact(memory, query, k, valid=None):
    return _cosine_topk(query, memory.keys(), k, float("-inf"), valid, normalized=True)


def assert_same_top(found, want, memory, query, valid=None):
    """The float32 scan's top k up to float rounding: the same similarities (to 1e-6), every
    row found among the float32 top k but for rows within 1e-6 of the k-th similarity, and
    each row's similarity its float32 similarity."""
    sims, rows = found
    want_sims = want[0]
    torch.testing.assert_close(sims, want_sims, rtol=0, atol=1e-6)
    every = (query @ memory.keys().T)[0]  # the float32 scan's similarity of each row
    if valid is not None:
        every = every.masked_fill(~valid, float("-inf"))
    torch.testing.assert_close(sims[0], every[rows[0]], rtol=0, atol=1e-6)
    last = float(want_sims[0, -1])
    clear = set((every > last + 1e-6).nonzero().squeeze(-1).tolist())
    assert clear <= set(rows[0].tolist())
    assert len(set(rows[0].tolist())) == rows.shape[1]
    assert all(float(every[r]) >= last - 1e-6 for r in rows[0].tolist())


class TestFloat16Codes:
    def test_errors_are_the_residual_norms(self):
        x = torch.randn(50, 77, generator=torch.Generator().manual_seed(0))
        codes, errors = float16_codes(x)
        assert codes.dtype == torch.float16
        residual = (x.double() - codes.double()).norm(dim=-1)
        assert torch.all(errors.double() >= residual)
        torch.testing.assert_close(errors.double(), residual, rtol=2e-5, atol=0)
        # float16 keeps 11 significant bits: each value within 2^-11 of itself
        assert torch.all(residual <= 2.0**-11 * x.double().norm(dim=-1))

    def test_out_of_range_row_has_infinite_error(self):
        _, errors = float16_codes(torch.tensor([[1e6, 0.0], [1.0, 0.0]]))
        assert errors[0] == float("inf") and errors[1] == 0

    @needs_kernel
    @pytest.mark.parametrize("d", [7, 16, 37, 256, 1152])
    def test_kernel_scores_match_their_definition(self, d):
        gen = torch.Generator().manual_seed(d)
        codes = torch.randn(40, d, generator=gen).half()
        query = torch.randn(d, generator=gen)
        got = _dtw_kernel.float16_scores(codes, query)
        want = codes.double() @ query.double()
        # each score within D u sum|h q| of the exact sum
        tol = d * 2.0**-24 * (codes.double().abs() @ query.double().abs())
        assert torch.all((got.double() - want).abs() <= tol + 1e-12)

    def test_kernel_declines_other_inputs(self):
        codes, query = torch.zeros(3, 4, dtype=torch.float16), torch.zeros(4)
        assert _dtw_kernel.float16_scores(codes.float(), query) is None
        assert _dtw_kernel.float16_scores(codes, query.double()) is None
        assert _dtw_kernel.float16_scores(codes, torch.zeros(5)) is None
        assert _dtw_kernel.float16_scores(codes.t(), torch.zeros(3)) is None

    @needs_kernel
    @pytest.mark.parametrize("spread", [0.05, 0.6, None])
    def test_bound_holds_against_float32_similarities(self, spread):
        gen = torch.Generator().manual_seed(1)
        d = 1152
        if spread is None:
            keys, query = unit(torch.randn(3000, d, generator=gen)), unit(torch.randn(1, d, generator=gen))
        else:
            keys, query = clustered(3000, d, gen, spread)
        keys = unit(keys)
        codes, errors = float16_codes(keys)
        scores = _dtw_kernel.float16_scores(codes, query[0])
        bound = float16_score_bound(errors, d, query_norm=float(query.norm()) * (1 + 1e-5),
                                    key_norm=keys.norm(dim=-1) * (1 + 1e-5))
        sims = (query @ keys.T)[0]  # what the float32 scan computes
        assert torch.all((sims - scores).abs() <= bound)
        # and the bound is no more than ~2x the float16 rounding alone (plus the sums')
        assert float(bound.median()) < 1e-3


@needs_kernel
class TestFloat16TopkKernel:
    def setup_method(self):
        gen = torch.Generator().manual_seed(7)
        self.keys = unit(torch.randn(300, 40, generator=gen))
        self.keys[200] = self.keys[7]
        self.keys[250] = self.keys[7]
        self.codes, self.errors = float16_codes(self.keys)
        self.norms = self.keys.norm(dim=-1) * (1 + 1e-5)

    def topk(self, k=3, max_rerank=300, valid=None, codes=None):
        return _dtw_kernel.float16_topk(self.codes if codes is None else codes, self.errors,
                                        self.norms, self.keys, self.keys[7], k, max_rerank,
                                        valid=valid)

    def test_ties_rank_the_lower_row_first(self):
        sims, rows, reranked = self.topk()
        assert rows.tolist() == [7, 200, 250]
        assert sims[0] == sims[1] == sims[2] and abs(float(sims[0]) - 1.0) < 1e-6
        assert 3 <= reranked < 300
        # against a float64 ranking of every row
        ref = (self.keys.double() @ self.keys[7].double()).topk(6).indices
        sims, rows, _ = self.topk(k=6)
        assert set(rows.tolist()) == set(ref.tolist())

    def test_valid_rows_and_declines(self):
        valid = torch.ones(300, dtype=torch.bool)
        valid[[7, 250]] = False
        _, rows, _ = self.topk(valid=valid)
        assert rows[0] == 200 and bool(valid[rows].all())
        few = torch.zeros(300, dtype=torch.bool)
        few[:2] = True
        assert self.topk(valid=few) is None  # fewer valid rows than k
        assert self.topk(max_rerank=2) is None  # the bounds leave more rows than allowed
        nan = self.codes.clone()
        nan[5, 0] = float("nan")
        assert self.topk(codes=nan) is None  # a non-finite score: the float32 scan raises
        assert self.topk(valid=valid.to(torch.uint8)) is None
        assert _dtw_kernel.float16_topk(self.codes, self.errors, self.norms, self.keys,
                                        self.keys[7], 0, 300) is None


    def test_aligned_rounding_needs_the_whole_bound(self):
        # every component's float16 rounding residual lies along the query (Cauchy-Schwarz
        # tight): row 0 rounds down, the rows 1-3 round up, so the float16 scores rank them
        # the other way round from the float32 similarities; half the bound would miss row 0
        d, ulp = 256, 2.0**-14
        sign = torch.where(torch.arange(d) % 2 == 0, 1.0, -1.0).double()
        base = torch.full((d,), 0.0625).double()  # exactly representable in float16
        query = (base * sign).float()
        up = torch.where(torch.arange(d) < d // 2, 0.51, 0.35).double()
        keys = torch.stack([(base + 0.45 * ulp) * sign] + [(base + up * ulp) * sign] * 3).float()
        codes, errors = float16_codes(keys)
        norms = keys.norm(dim=-1) * (1 + 1e-5)
        sims, scores = keys @ query, codes.float() @ query
        assert sims[0] > sims[1] and scores[1] > scores[0]
        bound = float16_score_bound(errors, d, float(query.norm()) * (1 + 1e-5), norms)
        assert float(scores[1] - scores[0]) > 0.5 * float(bound[0] + bound[1])
        found = _dtw_kernel.float16_topk(codes, errors, norms, keys, query, 1, 4)
        assert found is not None and found[1].tolist() == [0]
        torch.testing.assert_close(found[0], sims[:1], rtol=0, atol=1e-6)

    @pytest.mark.parametrize("k", [1, 3, 10])
    def test_kernel_reranks_the_rows_its_bound_leaves(self, k):
        # the kernel's bound is float16_score_bound: it reranks exactly the rows whose upper
        # bound reaches the k-th best lower bound
        gen = torch.Generator().manual_seed(k)
        keys, query = clustered(2000, 96, gen, spread=0.01)
        codes, errors = float16_codes(keys)
        norms = keys.norm(dim=-1) * (1 + 1e-5)
        q = query[0]
        qn = float(q.norm()) * (1 + 1e-5)
        scores = _dtw_kernel.float16_scores(codes, q).double()
        bound = float16_score_bound(errors.double(), 96, qn, norms.double())
        floor = (scores - bound).topk(k).values[-1]
        want = int(((scores + bound) >= floor).sum())
        found = _dtw_kernel.float16_topk(codes, errors, norms, keys, q, k, 2000)
        assert found is not None and found[2] == want and k < want < 2000


@needs_kernel
class TestFloat16Search:
    @pytest.mark.parametrize("kind", ["random", "clustered", "situations"])
    def test_same_top_k_as_the_float32_scan(self, kind):
        gen = torch.Generator().manual_seed(2)
        d, n = 256, 4000
        memory = SuccessMemory(d, 2, 1)
        if kind == "random":
            keys, query = torch.randn(n, d, generator=gen), unit(torch.randn(1, d, generator=gen))
        elif kind == "clustered":
            keys, query = clustered(n, d, gen)
        else:  # 400 near the query, the rest around 50 other directions
            near, query = clustered(400, d, gen)
            centres = torch.randn(50, d, generator=gen)
            keys = torch.cat([near, centres[torch.randint(0, 50, (n - 400,), generator=gen)]
                              + 0.3 * torch.randn(n - 400, d, generator=gen)])
        memory.extend(keys, torch.zeros(n, 2, 1))
        codes = Float16KeyCodes()
        for q in (query, memory.keys()[5:6], unit(memory.keys()[9:10] + 0.1 * query)):
            found = codes.search(memory, q, 10)
            assert found is not None
            assert_same_top(found, exact(memory, q, 10), memory, q)

    def test_task_mask(self):
        gen = torch.Generator().manual_seed(3)
        memory = SuccessMemory(64, 2, 1)
        keys, query = clustered(1000, 64, gen)
        memory.extend(keys, torch.zeros(1000, 2, 1))
        valid = torch.rand(1000, generator=gen) < 0.3
        found = Float16KeyCodes().search(memory, query, 10, valid)
        assert found is not None and bool(valid[found[1]].all())
        assert_same_top(found, exact(memory, query, 10, valid), memory, query, valid)
        # fewer usable rows than k: the float32 scan pads, this path declines
        few = torch.zeros(1000, dtype=torch.bool)
        few[:3] = True
        assert Float16KeyCodes().search(memory, query, 10, few) is None

    def test_declines_where_bounds_leave_too_many_rows(self):
        memory = SuccessMemory(32, 2, 1)
        memory.extend(torch.ones(200, 32), torch.zeros(200, 2, 1))  # 200 identical keys
        q = unit(torch.ones(1, 32))
        assert Float16KeyCodes().search(memory, q, 10) is None
        assert Float16KeyCodes().search(memory, q.double(), 10) is None
        assert Float16KeyCodes().search(memory, torch.cat([q, q]), 10) is None

    def test_follows_commits_overwrites_and_replaced_content(self):
        gen = torch.Generator().manual_seed(4)
        d = 48
        memory = SuccessMemory(d, 2, 1, capacity=600)
        codes = Float16KeyCodes()
        query = unit(torch.randn(1, d, generator=gen))

        def check():
            found = codes.search(memory, query, 8)
            assert found is not None
            assert_same_top(found, exact(memory, query, 8), memory, query)

        memory.extend(torch.randn(500, d, generator=gen), torch.zeros(500, 2, 1))
        check()
        # a commit: only its rows are encoded (the copy of older rows is not rewritten)
        before = codes._codes[:500].clone()
        memory.extend(unit(query + 0.01 * torch.randn(20, d, generator=gen)), torch.zeros(20, 2, 1))
        check()
        assert torch.equal(codes._codes[:500], before)
        assert set(codes.search(memory, query, 8)[1][0].tolist()) <= set(range(500, 520))
        # FIFO: 300 more rows overwrite the oldest (among them the near ones)
        memory.extend(torch.randn(300, d, generator=gen), torch.zeros(300, 2, 1))
        check()
        # the content replaced (same length and rows counter): encoded again
        other = SuccessMemory(d, 2, 1, capacity=600)
        other.extend(unit(-query + 0.01 * torch.randn(600, d, generator=gen)), torch.zeros(600, 2, 1))
        memory.load_state_dict({k: (v.clone() if k == "entries" else v)
                                for k, v in other.state_dict().items()})
        check()

    def test_a_write_during_an_encode_is_encoded_by_the_next_search(self, monkeypatch):
        gen = torch.Generator().manual_seed(8)
        d = 48
        memory = SuccessMemory(d, 2, 1)
        memory.extend(torch.randn(500, d, generator=gen), torch.zeros(500, 2, 1))
        query = unit(torch.randn(1, d, generator=gen))
        codes = Float16KeyCodes()
        encode, writes = Float16KeyCodes._encode, []

        def encode_then_write(self, keys, positions):
            encode(self, keys, positions)
            if not writes:  # another thread commits an episode while the copy is encoded
                writes.append(memory.extend(unit(query + 0.01 * torch.randn(5, d, generator=gen)),
                                            torch.zeros(5, 2, 1)))

        monkeypatch.setattr(Float16KeyCodes, "_encode", encode_then_write)
        first = codes.search(memory, query, 8)
        assert writes and first is not None and not set(first[1][0].tolist()) & set(range(500, 505))
        found = codes.search(memory, query, 8)
        assert found is not None and set(range(500, 505)) <= set(found[1][0].tolist())
        assert_same_top(found, exact(memory, query, 8), memory, query)

    def test_copy_holds_the_entries_not_the_storage(self, tmp_path, monkeypatch):
        gen = torch.Generator().manual_seed(9)
        d = 64
        memory = SuccessMemory(d, 2, 1, directory=tmp_path / "mem", capacity=50_000)
        query = unit(torch.randn(1, d, generator=gen))
        codes = Float16KeyCodes()
        memory.extend(torch.randn(300, d, generator=gen), torch.zeros(300, 2, 1))
        assert_same_top(codes.search(memory, query, 8), exact(memory, query, 8), memory, query)
        assert codes._codes.shape[0] <= max(1024, memory.max_size)
        assert codes._codes.shape[0] < 50_000
        memory.extend(torch.randn(2000, d, generator=gen), torch.zeros(2000, 2, 1))
        assert_same_top(codes.search(memory, query, 8), exact(memory, query, 8), memory, query)
        assert 2300 <= codes._codes.shape[0] < 50_000
        memory.close()
        reopened = SuccessMemory.open(tmp_path / "mem")
        assert reopened._float16._rows == 0  # 2,300 x 64 values: below MIN_VALUES
        reopened.close()
        monkeypatch.setattr(Float16KeyCodes, "MIN_VALUES", 1000 * d)
        reopened = SuccessMemory.open(tmp_path / "mem")
        assert reopened._float16._rows == 2300  # encoded at the reopen, before any search
        assert_same_top(Float16KeyCodes().search(reopened, query, 8), exact(reopened, query, 8),
                        reopened, query)

    def test_memory_encodes_at_the_commit(self, monkeypatch):
        monkeypatch.setattr(Float16KeyCodes, "MIN_VALUES", 600 * 32)
        gen = torch.Generator().manual_seed(10)
        memory = SuccessMemory(32, 2, 1)
        memory.extend(torch.randn(500, 32, generator=gen), torch.zeros(500, 2, 1))
        assert memory._float16._rows == 0  # below the threshold: no copy
        memory.extend(torch.randn(200, 32, generator=gen), torch.zeros(200, 2, 1))
        assert memory._float16._rows == 700  # the commit that crossed it encoded every row
        encoded = memory._float16._codes[:700].clone()
        torch.testing.assert_close(encoded.float(), memory.keys().half().float(), rtol=0, atol=0)
        memory.extend(torch.randn(20, 32, generator=gen), torch.zeros(20, 2, 1))
        assert memory._float16._rows == 720 and torch.equal(memory._float16._codes[:700], encoded)
        memory.float16_search = False
        memory.extend(torch.randn(20, 32, generator=gen), torch.zeros(20, 2, 1))
        assert memory._float16._rows == 720  # switched off: not kept up

    def test_memory_search_uses_it_above_min_values(self, monkeypatch):
        gen = torch.Generator().manual_seed(5)
        d, n = 128, 3000
        keys, query = clustered(n, d, gen)
        memory = SuccessMemory(d, 2, 1)
        memory.extend(keys, torch.zeros(n, 2, 1))
        calls = []
        search = Float16KeyCodes.search

        def counted(self, *args, **kwargs):
            out = search(self, *args, **kwargs)
            calls.append(out is not None)
            return out

        monkeypatch.setattr(Float16KeyCodes, "search", counted)
        memory.search(query, 10, 0.5, normalized=True)
        assert calls == []  # 3000 x 128 values: below MIN_VALUES, the float32 scan
        monkeypatch.setattr(Float16KeyCodes, "MIN_VALUES", n * d)
        sims, rows, mask = memory.search(query, 10, 0.5, normalized=True)
        assert calls == [True]
        want = exact(memory, query, 10)
        assert_same_top((sims, rows), want, memory, query)
        assert torch.equal(mask, sims >= 0.5)
        memory.float16_search = False
        assert torch.equal(memory.search(query, 10, 0.5, normalized=True)[1], want[1])
        assert calls == [True]

    def test_pickled_memory_and_forked_child(self, monkeypatch):
        monkeypatch.setattr(Float16KeyCodes, "MIN_VALUES", 0)
        gen = torch.Generator().manual_seed(6)
        memory = SuccessMemory(32, 2, 1)
        keys, query = clustered(400, 32, gen)
        memory.extend(keys, torch.zeros(400, 2, 1))
        want = memory.search(query, 5)
        # a pickled memory carries no copy and no lock: it encodes its own
        clone = pickle.loads(pickle.dumps(memory))
        assert clone._float16.nbytes == 0
        assert torch.equal(clone.search(query, 5)[1], want[1])
        # a child forked while another thread holds the lock searches anyway
        ctx = multiprocessing.get_context("fork")
        parent, child = ctx.Pipe()
        with memory._float16._lock:
            proc = ctx.Process(target=_search_in_child, args=(memory, query, child))
            proc.start()
            proc.join(30)
        if proc.is_alive():  # deadlocked on the inherited lock
            proc.kill()
            proc.join()
        assert proc.exitcode == 0
        assert parent.recv() == want[1].tolist()


def _search_in_child(memory, query, conn):
    conn.send(memory.search(query, 5)[1].tolist())
