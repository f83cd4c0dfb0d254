"""Retrieval quality against ground truth: do the retrieved entries come from the same situation?

In simulation the true situation of every decision is known: the cube position
(``("observation", "env_state")[:3]``) and the task stage. This script

1. runs the shipped frozen policy (base sampler) for ``--episodes`` episodes per setting through
   the package's runner, keeping every decision's observation;
2. builds, for several key designs computed from what the frozen policy sees (its camera tokens,
   its proprioception, its own conditioning features), a success memory of the successful
   episodes' decisions (oracle verification, prefix up to the progress peak) and queries it with
   every decision of the other episodes (leave-one-episode-out);
3. reports per key design and setting: the cube distance of the top-1 / top-K neighbours,
   precision@K within 1 cm / 2 cm (same stage, cube within the radius), the fraction of
   same-stage neighbours, and the top-1 cosine similarity at which neighbours are within 2 cm;
4. runs RtS deployments (the default confidence rule, without the guard) and relates, per steered episode, the mean
   cube distance of the entries actually retrieved to the episode's success.

Writes ``docs/retrieval.md`` (tables + figures under ``docs/figures/``).

    OMP_NUM_THREADS=1 python benchmarks/eval_retrieval.py [--episodes 40] [--seed 10000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import REPO_ROOT, command_line, format_table, machine_info  # noqa: E402

from rts_torchrl.deploy.build import make_memory  # noqa: E402
from rts_torchrl.deploy.config import DeployConfig, GuardConfig  # noqa: E402
from rts_torchrl.deploy.deployment import run_arm  # noqa: E402
from rts_torchrl.modules import ChunkExecutionActor  # noqa: E402
from rts_torchrl.policies import ReferenceVLA  # noqa: E402

SETTINGS = {"nominal": "none", "layout 0.3 (default)": {"layout": 0.3}, "layout 0.1": {"layout": 0.1}}
OBS_KEEP = [("observation", "image", "top"), ("observation", "state"), ("observation", "env_state"),
            "stage", ("next", "done"), ("next", "success"), "action"]
SPREAD_THRESHOLDS = (0.15, 0.2, 0.25, 0.3)


def collect(cfg: DeployConfig, frozen, arm: str):
    """Runs one arm (``rts deploy``'s own, without the guard: every RtS episode may steer);
    returns (records, per-episode rollouts[T] with observations, the RtS memory or None)."""
    cfg = dataclasses.replace(cfg, guard=GuardConfig(enabled=False))
    memory, keep, extra = None, None, []
    if arm != "base":
        memory = make_memory(cfg, frozen, 1)
        keep = (*ChunkExecutionActor.KEEP, "cand_index", "cand_mask", "sims")
        extra = [("rts", "cand_index"), ("rts", "cand_mask"), ("rts", "has_prior")]
    with torch.no_grad():
        records, info = run_arm(cfg, frozen, arm, memory=memory, keep=keep,
                                rollout_keys=OBS_KEEP + extra)
    return records, info["rollouts"], memory


# ----------------------------------------------------------------------------- key designs
def _normalise(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def features(frozen, rollouts):
    """Per decision: tokens [N, 6, 8, 32], conditioning [N, d], state [N, 14], cube [N, 3],
    stage [N], episode [N]."""
    from tensordict import TensorDict

    tokens, context, state, cube, stage, episode = [], [], [], [], [], []
    with torch.no_grad():
        for e, td in enumerate(rollouts):
            obs = TensorDict({"observation": {"image": {"top": td["observation", "image", "top"]},
                                              "state": td["observation", "state"]}},
                             batch_size=[td.shape[0]])
            enc = frozen.encode(obs)
            tokens.append(enc["tokens"][:, 0])
            context.append(enc["context"].mean(1))
            state.append((td["observation", "state"].float() - frozen.state_mean) / frozen.state_std)
            cube.append(td["observation", "env_state"][:, :3].float())
            stage.append(td["stage"].reshape(-1))
            episode.append(torch.full((td.shape[0],), e))
    return {k: torch.cat(v) for k, v in (("tokens", tokens), ("context", context), ("state", state),
                                          ("cube", cube), ("stage", stage), ("episode", episode))}


def pool(tokens: torch.Tensor, p: int) -> torch.Tensor:
    if p == 1:
        return tokens.flatten(1)
    x = tokens.permute(0, 3, 1, 2)  # [N, C, h, w]
    return torch.nn.functional.avg_pool2d(x, p, ceil_mode=True).flatten(1)


def key_designs(f, memory_rows: torch.Tensor):
    """name -> keys [N, D] (unit norm); centring uses the memory rows' mean only."""
    out = {}
    p2, p1 = pool(f["tokens"], 2), pool(f["tokens"], 1)
    out["pooled 2x2 (current)"] = _normalise(p2)
    out["no pooling"] = _normalise(p1)
    c2 = p2 - p2[memory_rows].mean(0)
    out["pooled 2x2, centred"] = _normalise(c2)
    c1 = p1 - p1[memory_rows].mean(0)
    out["no pooling, centred"] = _normalise(c1)
    st = f["state"]
    for w in (0.5, 1.0, 2.0):
        out[f"centred 2x2 + state (w={w})"] = _normalise(
            torch.cat([_normalise(c2), w * _normalise(st - st[memory_rows].mean(0))], -1))
    ctx = f["context"]
    out["policy conditioning, centred"] = _normalise(ctx - ctx[memory_rows].mean(0))
    return out


def neighbour_quality(keys, f, memory_rows, k=10):
    """Leave-one-episode-out top-K over the memory rows for every decision."""
    mem_keys, mem_ep = keys[memory_rows], f["episode"][memory_rows]
    sims = keys @ mem_keys.T  # [N, M]
    sims[f["episode"].unsqueeze(1) == mem_ep.unsqueeze(0)] = -2.0
    top_s, top_i = sims.topk(k, dim=1)
    rows = memory_rows[top_i]  # [N, K]
    dist = (f["cube"].unsqueeze(1) - f["cube"][rows]).norm(dim=-1)  # [N, K] metres
    same = f["stage"].unsqueeze(1) == f["stage"][rows]
    return {"dist": dist, "same": same, "sim": top_s}


def summarise(q):
    d, same = q["dist"], q["same"]
    return {
        "top1_cm": 100 * float(d[:, 0].median()),
        "topk_cm": 100 * float(d.mean(1).median()),
        "p1": float(((d < 0.01) & same).float().mean()),
        "p2": float(((d < 0.02) & same).float().mean()),
        "same_stage": float(same.float().mean()),
    }


def windows(frozen, rollouts, horizon: int, execute: int) -> torch.Tensor:
    """Per decision the executed actions from there on, ``a[t:t+H]`` (padded with the last
    action), in the policy's normalised space: what a memory entry of that decision holds."""
    out = []
    for td in rollouts:
        a = td["action"].reshape(-1, td["action"].shape[-1])
        pad = torch.cat([a, a[-1:].expand(horizon, a.shape[-1])])
        out.append(torch.stack([pad[execute * t: execute * t + horizon] for t in range(td.shape[0])]))
    return frozen.normalize(torch.cat(out))


def agreement(keys, f, memory_rows, wins, k=10):
    """Spread of the top-K neighbours' windows (what EvidenceGuidance measures) against their
    mean cube distance from the query (the ground truth)."""
    from rts_torchrl.functional.evidence import candidate_spread

    mem_keys, mem_ep = keys[memory_rows], f["episode"][memory_rows]
    sims = keys @ mem_keys.T
    sims[f["episode"].unsqueeze(1) == mem_ep.unsqueeze(0)] = -2.0
    rows = memory_rows[sims.topk(k, dim=1).indices]
    spread = candidate_spread(wins[rows], torch.ones(rows.shape, dtype=torch.bool))
    dist = (f["cube"].unsqueeze(1) - f["cube"][rows]).norm(dim=-1).mean(1)
    qs = torch.quantile(spread, torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9])).tolist()
    rows_out = []
    for thr in SPREAD_THRESHOLDS:
        m = spread < thr
        rows_out.append({"below": thr, "share": float(m.float().mean()),
                         "within_2cm": float((dist[m] < 0.02).float().mean()) if m.any() else float("nan"),
                         "within_2cm_rest": float((dist[~m] < 0.02).float().mean()) if (~m).any() else float("nan")})
    return {"quantiles": qs, "rows": rows_out}


AGREEMENT_THRESHOLDS = (0.15, 0.2, 0.25, 0.3)


def policy_agreement(frozen, rollouts, keys, f, memory_rows, wins, k=10):
    """The frozen policy's own verdict on a prior (what ``PolicyAgreementGate`` measures):
    per decision the policy's mean action from its velocity at t = 1, the prior (mean of the
    top-K neighbours' windows), their RMS distance, against the neighbours' cube distance."""
    from tensordict import TensorDict

    from rts_torchrl.functional import flow_mean_action, prior_disagreement

    gen = torch.Generator().manual_seed(0)
    means = []
    with torch.no_grad():
        for td in rollouts:
            n = td.shape[0]
            obs = TensorDict({"observation": {"image": {"top": td["observation", "image", "top"]},
                                              "state": td["observation", "state"]}}, batch_size=[n])
            cond = frozen.encode(obs)
            noise = torch.randn(n, frozen.chunk_size, frozen.action_dim, generator=gen)
            means.append(flow_mean_action(noise, frozen.velocity(noise, torch.ones(n), cond)))
    mean = torch.cat(means)
    mem_keys, mem_ep = keys[memory_rows], f["episode"][memory_rows]
    sims = keys @ mem_keys.T
    sims[f["episode"].unsqueeze(1) == mem_ep.unsqueeze(0)] = -2.0
    rows = memory_rows[sims.topk(k, dim=1).indices]
    delta = prior_disagreement(wins[rows].mean(1), mean)
    own = prior_disagreement(wins, mean)  # the policy's own executed window
    near = (f["cube"].unsqueeze(1) - f["cube"][rows]).norm(dim=-1).mean(1) < 0.02
    qs = torch.tensor([0.1, 0.5, 0.9])
    out = {"own": torch.quantile(own, qs).tolist(),
           "near": torch.quantile(delta[near], qs).tolist() if near.any() else None,
           "far": torch.quantile(delta[~near], qs).tolist() if (~near).any() else None,
           "within_2cm": float(near.float().mean()), "rows": []}
    for thr in AGREEMENT_THRESHOLDS:
        m = delta < thr
        out["rows"].append({"below": thr, "share": float(m.float().mean()),
                            "within_2cm": float(near[m].float().mean()) if m.any() else float("nan")})
    return out


def success_rows(records, rollouts, f):
    """Memory rows: decisions of successful episodes up to their first stage-4 decision."""
    rows, offset = [], 0
    for rec, td in zip(records, rollouts):
        n = td.shape[0]
        if rec.success:
            rows.extend(range(offset, offset + n))
        offset += n
    return torch.tensor(rows, dtype=torch.long)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--out", default="outputs/eval_retrieval")
    parser.add_argument("--report", default="docs/retrieval.md")
    args = parser.parse_args()
    torch.set_num_threads(1)
    frozen = ReferenceVLA.load(str(REPO_ROOT / "checkpoints" / "transfer_cube_ee_flow.pt"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    tables, steered = {}, {}
    for name, shift in SETTINGS.items():
        cfg = DeployConfig(episodes=args.episodes, seed=args.seed, env={"shift": shift},
                           logger="", progress=False)
        recs, rolls, _ = collect(cfg, frozen, "base")
        f = features(frozen, rolls)
        rows = success_rows(recs, rolls, f)
        per = {}
        designs = key_designs(f, rows)
        wins = windows(frozen, rolls, frozen.chunk_size, cfg.execute)
        agree = agreement(designs["pooled 2x2 (current)"], f, rows, wins)
        verdict = policy_agreement(frozen, rolls, designs["pooled 2x2 (current)"], f, rows, wins)
        for design, keys in designs.items():
            q = neighbour_quality(keys, f, rows)
            per[design] = summarise(q)
            if design == "pooled 2x2 (current)":
                per[design]["_sim_vs_dist"] = (q["sim"][:, 0].tolist(), q["dist"][:, 0].tolist())
        tables[name] = {"base_success": sum(r.success for r in recs) / len(recs),
                        "memory_rows": int(rows.numel()), "designs": per, "agreement": agree,
                        "policy_agreement": verdict}
        # the steered arm: distance of what RtS actually retrieved vs the episode's success
        recs_r, rolls_r, memory = collect(cfg, frozen, "rts")
        fr = features(frozen, rolls_r)
        mem = memory.get(slice(0, len(memory)))
        ep_of_row, step_of_row = mem["episode"].tolist(), mem["step"].tolist()
        offsets = [0]
        for td in rolls_r:
            offsets.append(offsets[-1] + td.shape[0])
        per_ep = []
        for e, (rec, td) in enumerate(zip(recs_r, rolls_r)):
            dists = []
            for t in range(td.shape[0]):
                if not bool(td["rts", "has_prior"][t]):
                    continue
                idx = td["rts", "cand_index"][t][td["rts", "cand_mask"][t]]
                q_cube = fr["cube"][offsets[e] + t]
                for row in idx.tolist():
                    src = offsets[ep_of_row[row]] + step_of_row[row]
                    dists.append(float((q_cube - fr["cube"][src]).norm()))
            if dists:
                per_ep.append((sum(dists) / len(dists), bool(rec.success)))
        steered[name] = {"rts_success": sum(r.success for r in recs_r) / len(recs_r),
                         "episodes": per_ep}
        print(f"{name}: done ({(time.time() - start) / 60:.1f} min)", flush=True)
    (out / "eval_retrieval.json").write_text(json.dumps({"tables": tables, "steered": steered}))
    write_report(tables, steered, args, time.time() - start)
    return 0


def write_report(tables, steered, args, wall):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = REPO_ROOT / "docs" / "figures"
    lines = ["# Retrieval quality against ground truth", "",
             f"Command: `{command_line()}`", "",
             f"{machine_info()}; wall time {wall / 60:.1f} min. Frozen policy: the shipped "
             f"`checkpoints/transfer_cube_ee_flow.pt`; {args.episodes} episodes per setting, seed "
             f"{args.seed} (the runner's seeding: the episodes of `rts evaluate seed={args.seed}`).",
             "",
             "Ground truth of a decision: the cube position (`env_state[:3]`) and the task stage. "
             "Memory: every decision of the successful episodes of the frozen base run; queries: "
             "every decision of every episode, neighbours taken from other episodes only. "
             "precision@10 within r: the share of the top-10 neighbours at the same stage with "
             "the cube within r of the query's. Keys are unit-norm; 'centred' subtracts the "
             "memory's mean key first (a statistic the memory can keep online).", ""]
    fig, axes = plt.subplots(1, len(tables), figsize=(4 * len(tables), 3.2), dpi=110)
    for ax, (name, t) in zip(axes, tables.items()):
        lines += [f"## {name}", "",
                  f"Base success {t['base_success']:.3f}; memory rows {t['memory_rows']}.", ""]
        rows = []
        for design, s in t["designs"].items():
            rows.append([design, f"{s['top1_cm']:.2f}", f"{s['topk_cm']:.2f}", f"{s['p1']:.3f}",
                         f"{s['p2']:.3f}", f"{s['same_stage']:.3f}"])
        lines += [format_table(["key design", "top-1 cube dist (cm, median)",
                                "top-10 mean dist (cm, median)", "precision@10 (1 cm)",
                                "precision@10 (2 cm)", "same stage"], rows), ""]
        sims, dists = t["designs"]["pooled 2x2 (current)"]["_sim_vs_dist"]
        ax.scatter(sims, [100 * d for d in dists], s=3, alpha=0.3)
        ax.set_xlabel("top-1 cosine similarity (current key)")
        ax.set_ylabel("top-1 cube distance (cm)")
        ax.set_title(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(figs / "retrieval_sim_vs_distance.png")
    plt.close(fig)
    lines += ["![top-1 similarity vs cube distance](figures/retrieval_sim_vs_distance.png)", "",
              "## Candidate agreement vs neighbour distance", "",
              "The spread `d` of the top-10 neighbours' action windows (RMS around their mean, "
              "the policy's normalised action space; `rts_torchrl.functional.candidate_spread`, "
              "what `EvidenceGuidance` measures at decision time) against whether they come from "
              "the query's situation (mean cube distance < 2 cm).", ""]
    rows = []
    for name, t in tables.items():
        a = t["agreement"]
        q = ", ".join(f"{v:.3f}" for v in a["quantiles"])
        cells = [f"{r['share']:.2f} / {r['within_2cm']:.2f} / {r['within_2cm_rest']:.2f}"
                 for r in a["rows"]]
        rows.append([name, q, *cells])
    lines += [format_table(["setting", "spread quantiles 10/25/50/75/90%",
                            *[f"d < {t}: share / within 2 cm / rest within 2 cm"
                              for t in SPREAD_THRESHOLDS]], rows), "",
              "## The policy's own verdict: prior vs the frozen policy's mean action", "",
              "`δ`: RMS distance (normalised action space) between the prior (mean of the "
              "top-10 neighbours' windows) and the frozen policy's mean action for the query, "
              "read from its velocity at t = 1 (`rts_torchrl.functional.flow_mean_action`; "
              "what `PolicyAgreementGate` measures, for free). 'own': the distance of the "
              "policy's own executed window from its mean: how far a prior from the same "
              "situation is expected to lie.", ""]
    rows = []
    for name, t in tables.items():
        v = t["policy_agreement"]

        def fmt(q):
            return "-" if q is None else ", ".join(f"{x:.3f}" for x in q)

        rows.append([name, f"{v['within_2cm']:.2f}", fmt(v["own"]), fmt(v["near"]), fmt(v["far"]),
                     *[f"{r['share']:.2f} / {r['within_2cm']:.2f}" for r in v["rows"]]])
    lines += [format_table(["setting", "priors within 2 cm", "own δ 10/50/90%",
                            "δ, prior within 2 cm", "δ, prior farther",
                            *[f"δ < {t}: share / within 2 cm" for t in AGREEMENT_THRESHOLDS]],
                           rows), "",
              "## Success vs neighbour distance: RtS with the default rule (evidence confidence and the agreement gate; this script runs it without the guard)", ""]
    rows = []
    for name, s in steered.items():
        eps = s["episodes"]
        near = [ok for d, ok in eps if d < 0.02]
        far = [ok for d, ok in eps if d >= 0.02]
        rows.append([name, f"{tables[name]['base_success']:.3f}", f"{s['rts_success']:.3f}",
                     str(len(eps)),
                     f"{sum(near) / len(near):.3f} (n={len(near)})" if near else "-",
                     f"{sum(far) / len(far):.3f} (n={len(far)})" if far else "-"])
    lines += [format_table(["setting", "base success", "RtS success", "steered episodes",
                            "success, retrieved within 2 cm", "success, retrieved farther"], rows),
              ""]
    (REPO_ROOT / args.report).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
