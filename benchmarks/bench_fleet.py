"""A fleet robot's decision with the shared memory vs a local one, and the commit-to-visible delay.

On a real local Ray instance (``ray.init(num_cpus=2)``) a
:class:`rts_torchrl.fleet.SuccessMemoryHost` actor holds ``--entries`` entries (the synthetic
episodes of ``bench_decision.py``: keys near the query's, smooth chunks). This process is one
robot: the reference policy (random weights, 3 cameras 96x128, chunk 50 x 14, 10 Euler steps),
batch 1, timed interleaved in one run:

- ``base``: the frozen policy's own sampler;
- ``RtS, local memory``: :class:`RetrieveThenSteerPolicy` on a
  :class:`~rts_torchrl.memory.SuccessMemory` in this process holding the same entries;
- ``RtS, fleet replica``: the same policy on a :class:`~rts_torchrl.fleet.FleetMemoryReplica`
  of the host's memory (the design ``rts fleet`` uses), ``apply_pending`` included;
- retrieval alone, local (``SuccessMemory.search`` + the candidates' actions) vs remote (the
  same on the host, one Ray call per decision: the alternative design).

Then a second robot (a thread here) commits a 20-entry episode to the host every
``--commit-every`` seconds while this robot keeps deciding: every commit's delay from the
host's write to the replica applying it before a decision (median, p99), and the replica's
decision latency meanwhile.

Run: ``python benchmarks/bench_fleet.py`` (target: replica <= 1.1x the local memory at 5k).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, timeit_interleaved, write_section  # noqa: E402
from bench_decision import CAMERAS, fill_memory, observation  # noqa: E402

from rts_torchrl.fleet import FleetMemoryReplica  # noqa: E402
from rts_torchrl.fleet.run import import_ray, start_host  # noqa: E402
from rts_torchrl.memory import SuccessMemory, calibrate_similarity  # noqa: E402
from rts_torchrl.modules import (  # noqa: E402
    ActionLayout,
    AdaptiveGuidance,
    RetrievalKeyEncoder,
    RetrieveThenSteerPolicy,
)
from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig  # noqa: E402


def push_episodes(ray, host, memory: SuccessMemory) -> None:
    """Commits ``memory``'s entries to the host, episode by episode, as robot ``seed``."""
    data = memory.chronological()
    episodes = data["episode"]
    for seq, e in enumerate(torch.unique_consecutive(episodes).tolist()):
        rows = data[episodes == e]
        cols = {n: rows.get(n).numpy() for n in ("key", "actions", "pad_mask", "step",
                                                  "progress", "score")}
        ray.get(host.commit.remote("fleet", "seed", seq, {"columns": cols, "task": -1}))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--entries", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--commits", type=int, default=40, help="commits of the second robot")
    parser.add_argument("--commit-every", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only, do not touch docs/")
    args = parser.parse_args()

    ray = import_ray()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cfg = ReferenceVLAConfig(cameras=CAMERAS)
    policy = ReferenceVLA(cfg)
    obs = observation(gen, cfg)
    key_dim = RetrievalKeyEncoder.key_dim(policy.token_shape)
    seeded = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim)
    probe = RetrieveThenSteerPolicy(policy, seeded, sampler="flow_euler")
    query_key = probe(obs.clone())["rts", "key"][0]
    fill_memory(seeded, query_key, args.episodes, args.entries, gen)

    directory = tempfile.mkdtemp(prefix="bench_fleet_")
    host = start_host(directory, key_dim, cfg.chunk_size, cfg.action_dim)
    push_episodes(ray, host, seeded)
    replica = FleetMemoryReplica(host, key_dim, cfg.chunk_size, cfg.action_dim,
                                 source="robot-0")
    local = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim)
    local.load_state_dict(replica.state_dict())  # the same rows, bit for bit
    assert len(replica) == len(local) == args.entries
    assert torch.equal(replica.keys(), local.keys())
    cal = calibrate_similarity(local, k=10, seed=args.seed)
    layout = ActionLayout(cfg.action_dim, grippers=[6, 13])

    def steered(memory):
        return RetrieveThenSteerPolicy(
            policy, memory, layout=layout, k=10, gamma_sim=cal.gamma_sim,
            guidance=AdaptiveGuidance(s_ref=cal.s_ref, s_scale=cal.s_scale))

    base = RetrieveThenSteerPolicy(policy, SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim),
                                   sampler="flow_euler")
    rts_local, rts_replica = steered(local), steered(replica)
    noise = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=gen)

    def decide(pol):
        return lambda: pol(obs.clone().set(("rts", "noise"), noise))

    def decide_replica():
        replica.apply_pending()  # what FleetMemorySync does between decisions
        return rts_replica(obs.clone().set(("rts", "noise"), noise))

    q = torch.nn.functional.normalize(query_key[None], dim=-1)

    def search_local():
        sims, rows, mask = local.search(q, 10, cal.gamma_sim)
        return local.column("actions", rows.reshape(-1))

    def search_remote():
        return ray.get(host.search.remote("fleet", q.numpy(), 10, cal.gamma_sim))

    a, b = decide(rts_local)(), decide_replica()
    same = torch.equal(a["vla_action", "chunk"], b["vla_action", "chunk"])
    timings = timeit_interleaved(
        {"base": decide(base), "RtS, local memory": decide(rts_local),
         "RtS, fleet replica": decide_replica, "retrieval, local": search_local,
         "retrieval, remote (one Ray call)": search_remote},
        repeats=args.repeats, warmup=5, rounds=10)

    # phase 2: another robot commits while this one decides
    stop = threading.Event()
    g2 = torch.Generator().manual_seed(args.seed + 1)

    def other_robot():
        for seq in range(args.commits):
            if stop.is_set():
                return
            keys = query_key + 0.3 * torch.randn(20, key_dim, generator=g2) * query_key.abs().mean()
            acts = torch.cumsum(torch.randn(20, cfg.chunk_size, cfg.action_dim, generator=g2)
                                * 0.01, 1)
            cols = {"key": keys.numpy(), "actions": acts.numpy()}
            ray.get(host.commit.remote("fleet", "robot-1", seq, {"columns": cols, "task": -1}))
            time.sleep(args.commit_every)

    delays_before = len(replica.visible_delays_s)
    thread = threading.Thread(target=other_robot)
    during = {"base": [], "replica": []}
    thread.start()
    while thread.is_alive():
        for name, fn in (("base", decide(base)), ("replica", decide_replica)):
            t = time.perf_counter()
            fn()
            during[name].append(1e3 * (time.perf_counter() - t))
    thread.join()
    time.sleep(0.5)
    decide_replica()
    delays = np.asarray(replica.visible_delays_s[delays_before:]) * 1e3
    replica.close()
    ray.get(host.close.remote())
    ray.shutdown()

    base_ms = timings["base"].median
    local_ms = timings["RtS, local memory"].median
    headers = ["path", "median ms", "IQR ms", "ratio vs base", "ratio vs local memory"]
    rows = []
    for k, v in timings.items():
        vs_local = f"{v.median / local_ms:.3f}x" if k.startswith("RtS") else ""
        if k == "retrieval, remote (one Ray call)":
            vs_local = f"{v.median / timings['retrieval, local'].median:.2f}x local retrieval"
        rows.append([k, f"{v.median:.2f}", f"{v.iqr:.2f}", f"{v.median / base_ms:.3f}x", vs_local])
    print(format_table(headers, rows))
    ratio = timings["RtS, fleet replica"].median / local_ms
    remote_cost = timings["retrieval, remote (one Ray call)"].median - timings[
        "retrieval, local"].median
    d_med, d_p99 = (float(np.median(delays)), float(np.quantile(delays, 0.99))) if delays.size \
        else (float("nan"), float("nan"))
    during_ratio = float(np.median(during["replica"]) / np.median(during["base"]))
    detail = (
        f"memory: {len(local):,} entries (key dim {key_dim}) on the host and in both memories; "
        f"replica and local memory give the same chunk: {same}. Remote retrieval adds "
        f"{remote_cost:.2f} ms per decision over local retrieval "
        f"({remote_cost / local_ms:.1%} of a local RtS decision) and puts the host on every "
        f"decision's path. While a second robot committed {args.commits} episodes of 20 entries "
        f"every {args.commit_every} s: commit -> applied before this robot's next decision: "
        f"median {d_med:.1f} ms, p99 {d_p99:.1f} ms ({delays.size} commits); replica decision "
        f"{during_ratio:.3f}x base meanwhile ({len(during['replica'])} decisions each)")
    print(detail)
    ok = ratio <= 1.1
    print(f"target (replica <= 1.1x local memory at {args.entries:,} entries): "
          f"{'met' if ok else 'NOT met'} ({ratio:.3f}x)")
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}` (seed {args.seed}, {args.repeats} timed calls per path, "
            "interleaved in 10 rounds; a local Ray instance, 2 CPUs).",
            "",
            f"Machine: {machine_info()}",
            "",
            format_table(headers, rows, markdown=True),
            "",
            detail + ".",
            "",
            f"Target (issue 13): the shared memory's decision <= 1.1x a local memory's at "
            f"{args.entries:,} entries: **{'met' if ok else 'not met'}** ({ratio:.3f}x).",
        ])
        write_section("Fleet: shared memory decision and commit-to-visible delay", md)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
