"""Decision overhead of RtS in a real deployment: shipped policy, real memory, real frames.

First an RtS deployment of ``--episodes`` episodes (shipped transfer-cube checkpoint, layout
shift ``--layout``) fills a success memory through the Collector and the memory writer, with
the online gate calibration of ``rts deploy``. Then the observations of fresh episodes
(steered by RtS, as in the deployment) are replayed, and each decision is timed
interleaved call by call in one run (``rts_torchrl.deploy.latency.time_decisions``, the
replay ``rts deploy`` reports as ``results.json`` -> ``latency``) for

- ``base``: the frozen policy's own sampler (10 Euler steps from noise);
- ``full RtS``: key, retrieval over that memory, DTW filter, aggregation, adaptive t0 and the
  prior-guided sampler, on the same observation and noise;
- ``full RtS, t0 forced to 1``: the same pipeline running every Euler step. With the
  policy-agreement gate (the default) a start time of 1 saves no Euler step, so the gate would
  drop every prior: the pipeline sees that from the guidance's ``t0_floor`` before DTW and
  runs retrieval only;
- ``full RtS, t0 forced to 1, every stage``: the same with the gate's step rule off
  (``num_steps=None``), so DTW, guidance, aggregation and the gate run on every decision
  with a candidate and the sampler starts from the prior at t0 = 1: the pipeline's own cost;
- ``full RtS, no candidate passes the similarity gate``: the same policy with the retriever's
  gate at ``+inf``: the key, the search, the candidates' windows, the policy's mean action
  and the agreement gate run, then the decision takes its no-prior values. The least a
  decision that retrieves costs in this pipeline (what a memory that never helps costs),
  against which *full RtS* <= 1.0x on a memory that rarely steers is to be read.

With ``--torch-aggregation`` the *every stage* path is also timed, stage by stage
(``one_call_steering = False``), with the aggregation on
its torch path (the compiled Karcher mean inside it) instead of the one compiled call of
``csrc/aggregate.cpp``, and with ``--torch-karcher`` with the torch aggregation and the
Karcher mean's torch iteration (``csrc/so3.cpp`` off too: the path before session 12), in
the same interleaved run: what the kernels save where every stage runs.

With ``--no-grad`` base, full RtS and the *every stage* path are also timed with their
decisions under ``torch.no_grad`` instead of ``torch.inference_mode``
(``RetrieveThenSteerPolicy.inference_mode = False``, the path before session 15), in the
same interleaved run.

With ``--stage-forwards`` full RtS and the *every stage* path are also timed with the stages
after retrieval run one by one (``one_call_steering = False``, their forwards before session
17) instead of in one compiled call.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_deploy_overhead.py`` (target: full <= 1.05x).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import command_line, format_table, machine_info, torch_path, write_section  # noqa: E402

from rts_torchrl.deploy.build import make_env, make_memory, make_policy  # noqa: E402
from rts_torchrl.deploy.config import DeployConfig, resolve_checkpoint  # noqa: E402
from rts_torchrl.deploy.deployment import run_arm  # noqa: E402
from rts_torchrl.deploy.latency import time_decisions  # noqa: E402
from rts_torchrl.functional import _dtw_kernel  # noqa: E402
from rts_torchrl.modules import (
    AdaptiveGuidance,  # noqa: E402
    OnlineSimilarityCalibration,  # noqa: E402
)
from rts_torchrl.policies import ReferenceVLA  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=15, help="episodes that fill the memory")
    parser.add_argument("--layout", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--decisions", type=int, default=30, help="replayed decisions timed")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per decision and path")
    parser.add_argument("--agreement-filter", action="store_true",
                        help="rts.agreement_filter=true (candidates checked before DTW)")
    parser.add_argument("--torch-aggregation", action="store_true",
                        help="also time the every-stage path with the aggregation's torch "
                             "path (compiled Karcher mean) instead of its compiled call")
    parser.add_argument("--torch-karcher", action="store_true",
                        help="also time the every-stage path with the torch aggregation and "
                             "the Karcher mean's torch iteration")
    parser.add_argument("--no-grad", action="store_true",
                        help="also time base, full RtS and the every-stage path with decisions "
                             "under torch.no_grad instead of torch.inference_mode (the path "
                             "before session 15)")
    parser.add_argument("--serial", action="store_true",
                        help="also time full RtS and the every-stage path with "
                             "background_search=false (the prior built after the gate's "
                             "first evaluation, on the calling thread)")
    parser.add_argument("--stage-forwards", action="store_true",
                        help="also time full RtS and every stage with the stages' own forwards "
                             "instead of their one compiled call (one_call_steering=False)")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()

    cfg = DeployConfig.from_dict({"episodes": args.episodes, "seed": args.seed, "progress": False,
                                  "env": {"shift": {"layout": args.layout}}, "logger": "",
                                  "rts": {"agreement_filter": args.agreement_filter}})
    frozen = ReferenceVLA.load(str(resolve_checkpoint(cfg.checkpoint)))
    memory = make_memory(cfg, frozen, 1)
    _, info = run_arm(cfg, frozen, "rts", memory=memory)
    memory_stats = info["memory"]
    rts = make_policy(cfg, frozen, memory, "rts")
    OnlineSimilarityCalibration(rts)  # gate from this memory, as at the end of a deployment
    base = make_policy(cfg, frozen, memory, "base")
    forced = make_policy(cfg, frozen, memory, "rts")
    forced.retriever.gamma_sim = rts.retriever.gamma_sim
    p = dict(rts.guidance.params)
    forced.guidance = AdaptiveGuidance(s_ref=p["s_ref"], s_scale=p["s_scale"], fixed_t0=1.0)
    forced.set_keys()  # the replaced stage takes the policy's keys
    every = make_policy(cfg, frozen, memory, "rts")
    every.retriever.gamma_sim = rts.retriever.gamma_sim
    every.guidance = AdaptiveGuidance(s_ref=p["s_ref"], s_scale=p["s_scale"], fixed_t0=1.0)
    if every.agreement_gate is not None:
        every.agreement_gate.num_steps = None  # no step rule: priors that agree are kept
    every.set_keys()
    nothing = make_policy(cfg, frozen, memory, "rts")
    nothing.retriever.gamma_sim = float("inf")  # no candidate is kept

    # observations of fresh episodes (new seeds), decided by RtS as in the deployment
    env = make_env(cfg, frozen)
    env.set_seed(args.seed + 99_991)
    observations = []
    td = env.reset()
    while len(observations) < args.decisions:
        observations.append(td.clone())
        td = rts(td)
        td["action"] = td["vla_action", "chunk"][: cfg.execute]
        td = env.step(td)["next"]
        if bool(td["done"]):
            td = env.reset()
    env.close()
    gen = torch.Generator().manual_seed(0)
    observations = [o.set(("rts", "noise"), torch.randn(frozen.chunk_size, frozen.action_dim,
                                                         generator=gen)) for o in observations]
    paths = {"base": base, "full RtS": rts, "full RtS, t0 forced to 1": forced,
             "full RtS, t0 forced to 1, every stage": every,
             "full RtS, no candidate passes the similarity gate": nothing}
    def stage_by_stage(td):
        """The every-stage path with the stages' forwards (the aggregation's own call)."""
        every.one_call_steering = False
        try:
            return every(td)
        finally:
            every.one_call_steering = True

    if args.torch_aggregation:
        def every_torch_aggregation(td):
            # the aggregation's torch path (what csrc/aggregate.cpp replaced), for this call
            # only, with the stages one by one (the one compiled call has it built in)
            with torch_path(_dtw_kernel, "fused_elite_aggregate"):
                return stage_by_stage(td)

        paths["full RtS, t0 forced to 1, every stage, torch aggregation"] = every_torch_aggregation
    if args.torch_karcher:
        def every_torch_karcher(td):
            # and the Karcher mean's torch iteration (what csrc/so3.cpp replaced)
            with torch_path(_dtw_kernel, "fused_elite_aggregate"), \
                    torch_path(_dtw_kernel, "fused_karcher_mean"):
                return stage_by_stage(td)

        paths["full RtS, t0 forced to 1, every stage, torch aggregation and Karcher mean"] = (
            every_torch_karcher)
    def with_setting(policy, name, value):
        """The same policy with one attribute changed for each of its calls only."""
        def decide(td):
            before = getattr(policy, name)
            setattr(policy, name, value)
            try:
                return policy(td)
            finally:
                setattr(policy, name, before)
        return decide

    if args.no_grad:  # decisions under torch.no_grad only
        paths["base, torch.no_grad"] = with_setting(base, "inference_mode", False)
        paths["full RtS, torch.no_grad"] = with_setting(rts, "inference_mode", False)
        paths["full RtS, t0 forced to 1, every stage, torch.no_grad"] = with_setting(
            every, "inference_mode", False)
    if args.serial:  # the prior built on the calling thread
        paths["full RtS, serial"] = with_setting(rts, "background_search", False)
        paths["full RtS, t0 forced to 1, every stage, serial"] = with_setting(
            every, "background_search", False)
    if args.stage_forwards:  # the stages after retrieval one by one (before session 17)
        paths["full RtS, stage forwards"] = with_setting(rts, "one_call_steering", False)
        paths["full RtS, t0 forced to 1, every stage, stage forwards"] = stage_by_stage
    timings = time_decisions(paths, observations, repeats=args.repeats, warmup=1)
    t0s = [float(out["rts", "t0"]) for out in timings.outputs["full RtS"]]
    per = len(observations)

    def paired(name: str) -> float:  # median over decisions of path / base on the same one
        return statistics.median(p / b for p, b in zip(timings.per_decision(name),
                                                       timings.per_decision("base")))

    headers = ["path", "median ms / decision", "ratio vs base (median of paired ratios)"]
    rows = [[k, f"{1e3 * statistics.median(timings.per_decision(k)):.2f}", f"{paired(k):.3f}x"]
            for k in timings.seconds]
    print(format_table(headers, rows))
    ratio = paired("full RtS")
    with_prior = sum(t < 1.0 for t in t0s)
    detail = (f"memory: {memory_stats['size']} entries from {memory_stats['episodes_committed']} "
              f"successful of {args.episodes} episodes (layout {args.layout}, seed {args.seed}); "
              f"{per} replayed decisions, {with_prior} with a prior, mean t0 "
              f"{statistics.mean(t0s):.3f}; gate {rts.retriever.gamma_sim:.4f} (calibrated); "
              f"policy-agreement gate {'on' if rts.agreement_gate is not None else 'off'}, "
              f"candidate filter {'on' if rts.agreement_filter is not None else 'off'}; "
              f"prior built beside the gate's first evaluation: "
              f"{rts._prior_in_background(None)} (torch threads "
              f"{torch.get_num_threads()})")
    print(detail)
    ok = ratio <= 1.05
    # DESIGN.md: the pipeline's own cost <= 1.03x the base sampler, full RtS <= 1.0x
    pipeline = paired("full RtS, t0 forced to 1, every stage")
    verdicts = [("full RtS <= 1.05x", ok), ("full RtS <= 1.0x", ratio <= 1.0),
                ("every stage at t0 = 1 <= 1.03x", pipeline <= 1.03)]
    floor = paired("full RtS, no candidate passes the similarity gate")
    print(f"a decision whose retrieval keeps no candidate: {floor:.3f}x")
    line = "; ".join(f"{name}: {'met' if met else 'NOT met'}" for name, met in verdicts)
    print(f"targets: {line}")
    if not args.no_write:
        md = "\n".join([
            f"Command: `{command_line()}`; each path replays the same {per} decisions "
            f"{args.repeats} times, interleaved call by call (order rotated), each call timed "
            "alone; per decision the median of its calls, ratios the median over decisions of "
            "path / base on the same decision.", "", f"Machine: {machine_info()}", "",
            format_table(headers, rows, markdown=True), "", detail + ".", "",
            "Targets against the base sampler: "
            + "; ".join(f"{name}: **{'met' if met else 'not met'}**" for name, met in verdicts)
            + ". With the policy-agreement gate, a t0 forced to 1 saves no Euler step, so the "
            "gate would drop every prior: the pipeline drops them before DTW (guidance "
            "`t0_floor`), and the row *every stage* turns the gate's step rule off to time "
            "the whole pipeline. The row *no candidate passes the similarity gate* is the "
            f"least a decision that retrieves costs here ({floor:.3f}x): the key, the search, "
            "the candidates' windows, the mean action and the gate, no prior.",
        ])
        title = "Decision overhead in a real deployment"
        if args.layout != parser.get_default("layout"):  # another memory: its own section
            title += f", layout {args.layout}"
        write_section(title, md)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
