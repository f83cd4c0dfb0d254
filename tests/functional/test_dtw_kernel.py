"""The compiled DTW kernel's build and cache (issue 11, item 4): real compiler, real
processes, real SIGKILL, a private cache directory per test (``RTS_DTW_CACHE_DIR``).

No lock is ever taken, so nothing a kill leaves behind can make a later process wait:
every run below must finish within its time limit with the right DTW value, on the kernel
or on the pure-torch recursion with a warning.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest
import torch

from rts_torchrl.functional._dtw_kernel import _key_material, cache_key

REPO = Path(__file__).resolve().parents[2]
CHILD = """
import json, sys, time, warnings
start = time.perf_counter()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import torch
    from rts_torchrl.functional import dtw
    from rts_torchrl.functional._dtw_kernel import kernel_info
    value = dtw(torch.tensor([[0.0], [1.0], [2.0]]), torch.tensor([[0.0], [2.0]])).item()
    info = kernel_info()
print(json.dumps({
    "dtw": value, "info": info, "seconds": time.perf_counter() - start,
    "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)],
}))
"""
# A run may take a few seconds to import torch and ~1 s to build; a hang would run forever.
RUN_LIMIT_S = 90


def child_env(cache: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RTS_")}
    env.update(RTS_DTW_CACHE_DIR=str(cache), OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.update(extra)
    return env


def run_child(cache: Path, **extra: str) -> dict:
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD], env=child_env(cache, **extra), cwd=REPO,
            capture_output=True, text=True, timeout=RUN_LIMIT_S,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"a DTW run hung for {RUN_LIMIT_S} s (cache {cache})")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["dtw"] == 1.0  # the docstring value, kernel or fallback
    return out


def libraries(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.glob("rts_dtw_*.so"))


def assert_kernel(out: dict, *, built: bool) -> None:
    info = out["info"]
    assert info["available"], info
    assert info["reason"] is None and out["warnings"] == []
    assert (info["build_seconds"] is not None) == built, info
    assert Path(info["path"]).is_file()


def test_kill_during_build_then_runs_finish(tmp_path):
    cache = tmp_path / "cache"
    for _attempt in range(5):  # retried only if the build won the race against the kill
        shutil.rmtree(cache, ignore_errors=True)
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD], env=child_env(cache), cwd=REPO,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        deadline = time.monotonic() + RUN_LIMIT_S
        while not list(cache.glob(".build-*")) and proc.poll() is None:
            assert time.monotonic() < deadline, "the first run never started its build"
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)  # the process under test, mid-build
        proc.wait()
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # and the compiler it left running
        except ProcessLookupError:
            pass
        if proc.returncode == -signal.SIGKILL and not libraries(cache):
            break
    else:
        pytest.fail("could not kill a run during its kernel build in 5 attempts")
    leftovers = list(cache.glob(".build-*"))
    assert len(leftovers) == 1  # the killed build's private directory, nothing published
    # age it past the stale limit: the next build removes it
    old = time.time() - 2 * 3600
    os.utime(leftovers[0], (old, old))

    second = run_child(cache)
    assert_kernel(second, built=True)
    assert second["seconds"] < 30
    assert not leftovers[0].exists()
    assert libraries(cache) == [Path(second["info"]["path"]).name]

    third = run_child(cache)
    assert_kernel(third, built=False)  # loads what the second run published
    assert third["info"]["path"] == second["info"]["path"]


def test_stale_lock_files_and_a_truncated_library_do_not_hang(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    key = cache_key()
    # what a killed torch.utils.cpp_extension build leaves (its `lock`), lock files under
    # every name a loader might use, a dead private build and a truncated library
    (cache / "lock").write_text("")
    (cache / f"rts_dtw_{key}.lock").write_text("12345")
    torch_dir = tmp_path / "torch_extensions" / "py311_cpu" / "rts_torchrl_dtw_65fc4f7bf6"
    torch_dir.mkdir(parents=True)
    (torch_dir / "lock").write_text("")
    dead = cache / f".build-rts_dtw_{key}-dead"
    dead.mkdir()
    (dead / "lock").write_text("")
    (dead / f"rts_dtw_{key}.so").write_bytes(b"\x7fELF partial")
    (cache / f"rts_dtw_{key}.so").write_bytes(b"\x7fELF truncated")

    out = run_child(cache, TORCH_EXTENSIONS_DIR=str(tmp_path / "torch_extensions"))
    assert_kernel(out, built=True)
    assert "OSError" in out["info"]["rebuilt_because"]
    assert out["info"]["path"] == str(cache / f"rts_dtw_{key}.so")
    assert_kernel(run_child(cache), built=False)


def test_two_cache_keys_do_not_collide(tmp_path):
    """Two environments (here: two compilers) share one cache and never rebuild each
    other's kernel; the key also covers the torch build and the Python ABI."""
    material = _key_material()
    assert torch.__version__ in material["torch"]
    assert str(torch.version.git_version) in material["torch"]
    assert sys.implementation.cache_tag in material["python"]
    assert str(sysconfig.get_config_var("SOABI")) in material["python"]
    assert len(material["source_sha256"]) == 64

    cache = tmp_path / "cache"
    gxx, cxx = run_child(cache, CXX="g++"), run_child(cache, CXX="c++")
    assert_kernel(gxx, built=True)
    assert_kernel(cxx, built=True)
    assert gxx["info"]["key"] != cxx["info"]["key"]
    assert len(libraries(cache)) == 2
    # the first environment loads its own library again: nothing was overwritten
    assert_kernel(run_child(cache, CXX="g++"), built=False)
    assert len(libraries(cache)) == 2


def test_concurrent_first_runs_share_one_library(tmp_path):
    cache = tmp_path / "cache"
    procs = [
        subprocess.Popen([sys.executable, "-c", CHILD], env=child_env(cache), cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=RUN_LIMIT_S)
        assert proc.returncode == 0, stderr
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    assert all(o["info"]["available"] and o["dtw"] == 1.0 for o in outs)
    assert len(libraries(cache)) == 1 and not list(cache.glob(".build-*"))


@pytest.mark.parametrize(
    ("extra", "reason"),
    [
        ({"RTS_DTW_BUILD_TIMEOUT": "0.001"}, "ran past RTS_DTW_BUILD_TIMEOUT=0.001 s"),
        ({"CXX": "/nonexistent/c++"}, "no C++ compiler found"),
    ],
    ids=["build-timeout", "no-compiler"],
)
def test_fallback_warns_then_a_later_run_builds(tmp_path, extra, reason):
    cache = tmp_path / "cache"
    out = run_child(cache, **extra)
    info = out["info"]
    assert not info["available"] and reason in info["reason"]
    assert len(out["warnings"]) == 1
    assert out["warnings"][0].startswith(
        "rts_torchrl: the compiled DTW / Karcher-mean / aggregation kernels are unavailable")
    assert "pure-torch recursion" in out["warnings"][0]
    assert libraries(cache) == [] and not list(cache.glob(".build-*"))
    assert_kernel(run_child(cache), built=True)


def test_unwritable_cache_builds_for_the_process(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = run_child(blocker / "cache")  # a directory cannot be made under a file
    info = out["info"]
    assert info["available"] and info["path"] is None
    assert "is not writable" in info["not_cached_because"]


def test_pure_torch_switch(tmp_path):
    out = run_child(tmp_path / "cache", RTS_TORCHRL_PURE_TORCH_DTW="1")
    assert not out["info"]["available"] and out["warnings"] == []
    assert not (tmp_path / "cache").exists()


def test_bad_build_timeout_is_an_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", CHILD], env=child_env(tmp_path, RTS_DTW_BUILD_TIMEOUT="soon"),
        cwd=REPO, capture_output=True, text=True, timeout=RUN_LIMIT_S,
    )
    assert proc.returncode != 0
    assert (
        "ValueError: rts_torchrl DTW kernel: RTS_DTW_BUILD_TIMEOUT must be a positive number "
        "of seconds, got 'soon'." in proc.stderr
    )



def test_kernel_threads_by_problem_size():
    """One decision's DTW (K <= 20 candidates of H = 50) runs on the calling thread
    whatever the thread cap; large batches use up to the cap, never more groups of 8 pairs
    than exist."""
    from rts_torchrl.functional._dtw_kernel import kernel_available, kernel_threads

    if not kernel_available():
        pytest.skip("no C++ compiler here: the pure-torch recursion is in use")
    for k in (10, 20):
        pairs = k * (k - 1) // 2
        assert kernel_threads(pairs, 50, 50, threads=2) == 1
        assert kernel_threads(pairs, 50, 50, threads=16) == 1
    # 2016 pairs x 2500 cells = 5.04M cells: 3 threads' worth of work
    assert kernel_threads(2016, 50, 50, threads=2) == 2
    assert kernel_threads(2016, 50, 50, threads=16) == 3
    assert kernel_threads(9, 10_000, 10_000, threads=16) == 2  # 2 groups of 8 pairs
    assert kernel_threads(2016, 50, 50, threads=1) == 1
    # the values stay exact across thread counts
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(2016, 50, 3, generator=gen), torch.randn(2016, 50, 3, generator=gen)
    from rts_torchrl.functional._dtw_kernel import dtw_pairs

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = dtw_pairs(a, b)
        torch.set_num_threads(2)
        two = dtw_pairs(a, b)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)


def test_small_dtw_runs_its_torch_ops_on_one_thread_and_restores_the_setting():
    from rts_torchrl.functional import pairwise_dtw
    from rts_torchrl.functional._dtw_kernel import small_problem_threads

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        chunks = torch.randn(20, 50, 14, generator=torch.Generator().manual_seed(1))
        with small_problem_threads(190, 50, 50):
            assert torch.get_num_threads() == 1
        with small_problem_threads(2016, 50, 50):  # 5M cells: a batch worth splitting
            assert torch.get_num_threads() == 2
        two = pairwise_dtw(chunks)
        assert torch.get_num_threads() == 2
        torch.set_num_threads(1)
        assert torch.equal(two, pairwise_dtw(chunks))
    finally:
        torch.set_num_threads(threads)
