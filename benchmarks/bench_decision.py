"""Decision overhead of Retrieve-then-Steer against the base sampler of the same policy.

Measured per decision (batch 1), interleaved in one run on the reference policy
(:class:`rts_torchrl.policies.ReferenceVLA`, 3 cameras at 96x128, chunk 50 x 14, 10 Euler
steps, random weights: timing does not depend on the weights):

- ``base``: ``policy.encode`` + the base Euler sampler from pure noise (what the frozen
  policy does alone), under ``torch.inference_mode`` as RtS decisions run (before session
  15 both ran under ``torch.no_grad``);
- ``prior-guided sampler``: ``policy.encode`` + the prior-guided sampler started from a
  ready prior at the t0 the full pipeline chose ("Ours w/o retrieval" in the paper);
- ``full RtS``: :class:`RetrieveThenSteerPolicy` (key, retrieval over ``--entries``
  memory entries, DTW filter, aggregation, adaptive t0, prior-guided sampling).

The memory holds ``--entries`` entries from ``--episodes`` synthetic episodes whose keys are
noisy copies of the query's key (so retrieval finds similar entries and builds priors) and
whose chunks are smooth random trajectories; the similarity gate and scale come from
:func:`rts_torchrl.memory.calibrate_similarity` on that memory, as in the shipped configs.

With ``--key-dim 256 --index-min-size 0`` the memory holds compact keys and retrieval goes
through the approximate index (:class:`rts_torchrl.memory.ApproximateKeyIndex`): the
fleet-scale configuration, e.g. ``--entries 1000000``; that run writes its own section.

With ``--near-entries K`` only ``K`` entries are noisy copies of the query's key and the
rest come from ``--situations`` other situations (keys around random directions): a fleet
memory where most entries are irrelevant to this decision, which the approximate index's
cells separate (the all-near memory puts most entries in a few cells, and every query scans
its cap).

With ``--torch-dtw-filter`` the forced-t0 path is also timed with the DTW consistency
filter's torch path instead of its one-call kernel (the chunks are the same bit for bit).

With ``--stage-forwards`` the forced-t0 path is also timed with the stages after retrieval
run one by one (``one_call_steering = False``) instead of in one compiled call.

With ``--float32-search`` the forced-t0 path is also timed with the memory's float32 scan
instead of its float16 pre-scan (``SuccessMemory(float16_search=False)``; the memory uses the
pre-scan from :attr:`~rts_torchrl.memory.Float16KeyCodes.MIN_VALUES` key values, e.g.
``--entries 20000``; the candidates are the same).

With ``--agreement-gate`` both RtS paths carry the deployment's
:class:`rts_torchrl.modules.PolicyAgreementGate` (scale wide open, so every prior agrees: the
random-weight policy's mean action says nothing about the synthetic memory; the forced-t0 path
without the gate's step rule, so every stage runs), whose first network evaluation comes before
retrieval: the memory search then runs beside it on a background thread where the cores hold
twice torch's threads (``background_search``), and each RtS path is also timed with the search
kept serial (``background_search=False``), interleaved in the same run. That run writes its
own section. While the search runs there, the policy takes the base sampler's Euler steps
(``RetrieveThenSteerPolicy.base_steps_during_search``, where the memory searches its
approximate index: ``--index-min-size``), kept where the decision ends at ``t0 = 1`` and
dropped where it steers; with ``--wait-for-search`` both RtS paths are also timed waiting for
the search instead (``base_steps_during_search = False``, the path before session 19).

Run: ``python benchmarks/bench_decision.py`` (targets: full <= 1.05x, sampler alone < 1.0x).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import (  # noqa: E402
    command_line,
    format_table,
    machine_info,
    timeit_interleaved,
    torch_path,
    write_section,
)

from rts_torchrl.memory import (  # noqa: E402
    ApproximateKeyIndex,
    Float16KeyCodes,
    SuccessMemory,
    calibrate_similarity,
)
from rts_torchrl.modules import (  # noqa: E402
    ActionLayout,
    AdaptiveGuidance,
    FlowEulerSampler,
    PolicyAgreementGate,
    PriorGuidedFlowSampler,
    RetrievalKeyEncoder,
    RetrieveThenSteerPolicy,
)
from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig  # noqa: E402

CAMERAS = ("top", "left_wrist", "right_wrist")


def observation(gen: torch.Generator, cfg: ReferenceVLAConfig) -> TensorDict:
    h, w = cfg.image_size
    td = TensorDict(
        {
            ("observation", "image", c): torch.randint(
                0, 255, (1, 3, h, w), generator=gen, dtype=torch.uint8
            )
            for c in cfg.cameras
        },
        batch_size=[1],
    )
    td["observation", "state"] = torch.randn(1, cfg.state_dim, generator=gen)
    return td


def fill_memory(
    memory: SuccessMemory,
    query_key: torch.Tensor,
    episodes: int,
    entries: int,
    gen: torch.Generator,
) -> None:
    per = entries // episodes
    horizon, adim = memory.horizon, memory.action_dim
    base_traj = torch.cumsum(torch.randn(horizon, adim, generator=gen) * 0.05, 0)
    for ep in range(episodes):
        noise = torch.rand(per, 1, generator=gen) * 0.6
        keys = (
            query_key
            + noise * torch.randn(per, query_key.shape[-1], generator=gen) * query_key.abs().mean()
        )
        drift = torch.cumsum(torch.randn(per, horizon, adim, generator=gen) * 0.01, 1)
        memory.extend(keys, base_traj + drift, episode=ep, step=torch.arange(per))


def fill_other_situations(memory: SuccessMemory, query_key: torch.Tensor, entries: int,
                          situations: int, first_episode: int, gen: torch.Generator) -> None:
    """``entries`` entries from ``situations`` other situations: keys around random
    directions (cosine ~0 to the query's), with the near entries' relative noise, so the
    query's neighbours stay among the near entries (a fleet memory where most entries come
    from elsewhere)."""
    horizon, adim = memory.horizon, memory.action_dim
    d, scale = query_key.shape[-1], query_key.abs().mean()
    centres = torch.randn(situations, d, generator=gen) * (query_key.norm() / d ** 0.5)
    traj = torch.cumsum(torch.randn(horizon, adim, generator=gen) * 0.05, 0)
    block = 20_000
    for i, start in enumerate(range(0, entries, block)):
        n = min(block, entries - start)
        which = torch.randint(0, situations, (n,), generator=gen)
        noise = torch.rand(n, 1, generator=gen) * 0.6
        keys = centres[which] + noise * torch.randn(n, d, generator=gen) * scale
        memory.extend(keys, traj.expand(n, horizon, adim), episode=first_episode + i,
                      step=torch.arange(n))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--entries", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--key-dim", type=int, default=None, help="compact key size")
    parser.add_argument("--index-min-size", type=int, default=None,
                        help="attach an ApproximateKeyIndex with this min_size")
    parser.add_argument("--near-entries", type=int, default=None,
                        help="only this many entries near the query's key; the rest of "
                             "--entries from --situations other situations")
    parser.add_argument("--situations", type=int, default=1000,
                        help="other situations the far entries come from")
    parser.add_argument("--agreement-gate", action="store_true",
                        help="the deployment pipeline: RtS paths with the policy-agreement gate")
    parser.add_argument("--torch-dtw-filter", action="store_true",
                        help="also time the forced-t0 path with the DTW filter's torch path "
                             "instead of its one-call kernel")
    parser.add_argument("--float32-search", action="store_true",
                        help="also time the forced-t0 path with the memory's float32 scan "
                             "instead of its float16 pre-scan")
    parser.add_argument("--stage-forwards", action="store_true",
                        help="also time the forced-t0 path with the stages' own forwards "
                             "instead of their one compiled call (one_call_steering=False)")
    parser.add_argument("--wait-for-search", action="store_true",
                        help="also time the background-search paths waiting for the search "
                        "instead of taking base Euler steps meanwhile (with --agreement-gate)")
    parser.add_argument("--no-write", action="store_true", help="print only, do not touch docs/")
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cfg = ReferenceVLAConfig(cameras=CAMERAS)
    policy = ReferenceVLA(cfg)
    obs = observation(gen, cfg)
    key_dim = RetrievalKeyEncoder.key_dim(policy.token_shape)  # pooled tokens of its views
    if args.key_dim is not None:
        key_dim = args.key_dim
    index = None if args.index_min_size is None else ApproximateKeyIndex(
        min_size=args.index_min_size)
    memory = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim, index=index)

    def encoder():
        return RetrievalKeyEncoder(dim=args.key_dim)

    probe = RetrieveThenSteerPolicy(policy, memory, sampler="flow_euler", key_encoder=encoder())
    query_key = probe(obs.clone())["rts", "key"][0]
    near = args.entries if args.near_entries is None else args.near_entries
    if not 0 < near <= args.entries:
        parser.error(f"--near-entries must be in [1, --entries], got {near}")
    fill_memory(memory, query_key, args.episodes, near, gen)
    if near < args.entries:
        fill_other_situations(memory, query_key, args.entries - near, args.situations,
                              args.episodes, gen)
    cal = calibrate_similarity(memory, k=10, seed=args.seed)
    layout = ActionLayout(cfg.action_dim, grippers=[6, 13])

    def make_rts(fixed_t0=None, background=None):
        """The pipeline; ``fixed_t0=1.0`` runs every Euler step (with the gate, without its
        step rule), so that row is the pure cost of retrieval, DTW and aggregation."""
        gated = {}
        if args.agreement_gate:
            gated = dict(agreement_gate=PolicyAgreementGate(
                low=1e6, high=2e6, num_steps=None if fixed_t0 is not None else cfg.num_steps,
                action_transform=policy.normalize), background_search=background)
        return RetrieveThenSteerPolicy(
            policy, memory, layout=layout, k=10, gamma_sim=cal.gamma_sim,
            guidance=AdaptiveGuidance(s_ref=cal.s_ref, s_scale=cal.s_scale, fixed_t0=fixed_t0),
            key_encoder=encoder(), **gated)

    rts, rts_t1 = make_rts(), make_rts(fixed_t0=1.0)
    serial = {}
    if args.agreement_gate:  # the same two paths with the search on the calling thread
        serial["full RtS, serial search"] = make_rts(background=False)
        serial["full RtS, t0 forced to 1, serial search"] = make_rts(1.0, background=False)
    if args.wait_for_search:
        if not args.agreement_gate:
            parser.error("--wait-for-search needs --agreement-gate (the search runs in the "
                         "background only after the gate's first evaluation)")
        if args.index_min_size is None or args.index_min_size > args.entries:
            parser.error("--wait-for-search needs the approximate index in use "
                         "(--index-min-size <= --entries): with an exact memory the policy "
                         "waits for the search either way")
        for name, fixed in (("full RtS", None), ("full RtS, t0 forced to 1", 1.0)):
            waiting = make_rts(fixed)
            waiting.base_steps_during_search = False
            serial[f"{name}, waiting for the search"] = waiting
    noise = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=gen)
    ready = rts(obs.clone().set(("rts", "noise"), noise))
    prior = policy.normalize(ready["rts", "prior"])
    t0, has = ready["rts", "t0"], ready["rts", "has_prior"]
    base_sampler, guided = FlowEulerSampler(), PriorGuidedFlowSampler()

    # the samplers alone under the mode RtS decisions run under (session 15): a caller
    # running the frozen policy by itself can use inference mode as well, so the ratios are
    # the pipeline's cost, not the gap between torch.no_grad and inference mode (~7 %)
    @torch.inference_mode()
    def run_base():
        cond = policy.encode(obs)
        return base_sampler(policy, cond, noise)

    @torch.inference_mode()
    def run_guided():
        cond = policy.encode(obs)
        return guided(policy, cond, noise, prior=prior, t0=t0, has_prior=has)

    def run_full():
        return rts(obs.clone().set(("rts", "noise"), noise))

    def run_full_t1():
        return rts_t1(obs.clone().set(("rts", "noise"), noise))

    def runner(module):
        return lambda: module(obs.clone().set(("rts", "noise"), noise))

    paths = {"base": run_base, "prior-guided sampler": run_guided, "full RtS": run_full,
             "full RtS, t0 forced to 1": run_full_t1}
    paths.update({name: runner(module) for name, module in serial.items()})
    if args.torch_dtw_filter:
        dtw_module = sys.modules["rts_torchrl.functional.dtw"]

        def run_t1_torch_filter():
            # the filter's torch path (what the kernel replaced), for this call only
            with torch_path(dtw_module, "fused_consistency_filter"):
                return rts_t1(obs.clone().set(("rts", "noise"), noise))

        paths["full RtS, t0 forced to 1, torch DTW filter"] = run_t1_torch_filter
    if args.float32_search:
        def run_t1_float32_search():
            memory.float16_search = False  # the float32 scan, for this call only
            try:
                return rts_t1(obs.clone().set(("rts", "noise"), noise))
            finally:
                memory.float16_search = True

        paths["full RtS, t0 forced to 1, float32 scan"] = run_t1_float32_search
    if args.stage_forwards:
        def run_t1_stage_forwards():
            rts_t1.one_call_steering = False  # the stages one by one, for this call only
            try:
                return rts_t1(obs.clone().set(("rts", "noise"), noise))
            finally:
                rts_t1.one_call_steering = True

        paths["full RtS, t0 forced to 1, stage forwards"] = run_t1_stage_forwards
    timings = timeit_interleaved(
        paths,
        repeats=args.repeats,
        warmup=5,
        rounds=10,
    )
    steps = int(torch.ceil(t0 * cfg.num_steps - 1e-6).clamp(1, cfg.num_steps))
    base_ms = timings["base"].median
    headers = ["path", "median ms", "IQR ms", "ratio vs base"]
    rows = [
        [k, f"{v.median:.2f}", f"{v.iqr:.2f}", f"{v.median / base_ms:.3f}x"]
        for k, v in timings.items()
    ]
    print(format_table(headers, rows))
    ratio_full = timings["full RtS"].median / base_ms
    ratio_guided = timings["prior-guided sampler"].median / base_ms
    detail = (
        f"memory: {len(memory):,} entries"
        + ("" if near == args.entries else
           f" ({near:,} near the query, the rest from {args.situations:,} other situations)")
        + f", key dim {key_dim}"
        + (f", approximate index (IVF, {index.nlist_trained} cells, nprobe {index.nprobe}, in "
           f"use: {index.ready(memory)})" if index is not None else ", exact retrieval")
        + (" (float16 pre-scan)" if index is None and len(memory) * key_dim
           >= Float16KeyCodes.MIN_VALUES else "")
        + "; kept candidates "
        f"{int(ready['rts', 'cand_mask'].sum())}/10; t0 = {float(t0):.3f} "
        f"({steps} of {cfg.num_steps} Euler steps); gamma_sim = {cal.gamma_sim:.5f}, "
        f"s_scale = {cal.s_scale:.2e} (calibrated)"
    )
    if args.agreement_gate:
        detail += (f"; agreement gate on (wide open); background search in use: "
                   f"{rts_t1._search_in_background(None)} (torch threads "
                   f"{torch.get_num_threads()})")
    print(detail)
    ok = ratio_full <= 1.05 and ratio_guided < 1.0
    print(f"targets (full <= 1.05x, sampler alone < 1.0x): {'met' if ok else 'NOT met'}")
    # DESIGN.md: the pipeline's own cost (t0 forced to 1) <= 1.03x, full RtS <= 1.0x
    ratio_t1 = timings["full RtS, t0 forced to 1"].median / base_ms
    pipeline = [("t0 forced to 1 <= 1.03x", ratio_t1 <= 1.03), ("full <= 1.0x", ratio_full <= 1.0)]
    print("pipeline-cost targets: " + "; ".join(
        f"{name}: {'met' if met else 'NOT met'}" for name, met in pipeline))
    if not args.no_write:
        md = "\n".join(
            [
                f"Command: `{command_line()}` (seed {args.seed}, {args.repeats} timed calls per path, "
                "interleaved in 10 rounds).",
                "",
                f"Machine: {machine_info()}",
                "",
                format_table(headers, rows, markdown=True),
                "",
                detail + ".",
                "",
                "Policy: `ReferenceVLA` (3 cameras 96x128, chunk 50 x 14, 10 Euler steps, 2-layer "
                "d=128 action expert, random weights), batch 1. Paper (pi0.5 on LIBERO): sampler "
                "alone 0.95x, full 1.10x. Targets here: full <= 1.05x, sampler alone < 1.0x: "
                f"**{'met' if ok else 'not met'}**. Pipeline-cost targets (DESIGN.md): "
                + "; ".join(f"{name}: **{'met' if met else 'not met'}**" for name, met in pipeline)
                + ".",
            ]
        )
        default = args.key_dim is None and index is None and args.entries == 5000
        title = ("Decision overhead" if default else
                 f"Decision overhead at {args.entries:,} entries")
        if near < args.entries:
            title += f", {near:,} near the query"
        if args.agreement_gate:
            title += ", deployment pipeline (agreement gate)"
        if args.torch_dtw_filter:
            title += ", DTW filter kernel vs torch path"
        if args.float32_search:
            title += ", float16 pre-scan vs float32 scan"
        if args.wait_for_search:
            title += ", base steps during the search vs waiting"
        write_section(title, md)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
