"""A small end-to-end Retrieve-then-Steer deployment on TorchRL's ``ToyVLAEnv``.

The frozen policy is TorchRL's own :class:`~torchrl.modules.FlowMatchingPolicy`, trained
here for a few seconds to produce action chunks that track the target the env exposes in
its state. Briefly trained, its chunks scatter around the target: it succeeds in part of
the episodes. Base and RtS then run on the same sequence of seeds; RtS stores its own
successful chunks and steers later decisions with them.

This is the package's smoke-sized main job until the ALOHA deployment lands.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torchrl.collectors import paired_comparison
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import FlowMatchingPolicy

from rts_torchrl.keys import ACTION_CHUNK_KEY, KEY_KEY
from rts_torchrl.memory import EnvStageProgress, SuccessMemory
from rts_torchrl.modules import AdaptiveGuidance, RetrieveThenSteerPolicy
from rts_torchrl.policies import FlowMatchingPolicyAdapter, parameter_hash

__all__ = ["ToyConfig", "train_toy_flow_policy", "run_toy_episode", "run_toy_deployment", "summary_table"]


@dataclass
class ToyConfig:
    """Settings of the toy deployment (see ``configs/toy.yaml``)."""

    episodes: int = 60
    seed: int = 0
    action_dim: int = 2
    chunk_size: int = 4
    decisions: int = 2
    success_steps: int = 8
    success_tol: float = 0.2
    train_steps: int = 250
    hidden: int = 64
    num_steps: int = 10
    sampler: str = "prior_guided_flow"
    k: int = 10
    gamma_sim: float = 0.999
    s_scale: float = 0.001
    tau: float = 0.05
    t_min: float = 0.3
    eta: float = 0.95


def _oracle_batch(cfg: ToyConfig, n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    a = cfg.action_dim
    echo = torch.rand(n, a, generator=gen) * 2 - 1
    target = torch.rand(n, a, generator=gen) - 0.5
    obs = torch.cat([echo, target], -1)
    chunk = target.unsqueeze(1).expand(n, cfg.chunk_size, a).reshape(n, -1)
    return obs, chunk


def train_toy_flow_policy(cfg: ToyConfig) -> FlowMatchingPolicy:
    """Trains a TorchRL ``FlowMatchingPolicy`` on oracle chunks (flow-matching loss)."""
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    flat = cfg.chunk_size * cfg.action_dim
    obs_dim = 2 * cfg.action_dim
    net = torch.nn.Sequential(
        torch.nn.Linear(obs_dim + flat + 1, cfg.hidden),
        torch.nn.SiLU(),
        torch.nn.Linear(cfg.hidden, cfg.hidden),
        torch.nn.SiLU(),
        torch.nn.Linear(cfg.hidden, flat),
    )
    actor = FlowMatchingPolicy(
        net, action_dim=flat, num_steps=cfg.num_steps, low=-1.0, high=1.0,
        in_keys=[("observation", "state"), "noise"], out_keys=["action"],
    )
    model = actor.module
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(cfg.train_steps):
        obs, data = _oracle_batch(cfg, 256, gen)
        noise = torch.randn(data.shape, generator=gen)
        time_ = torch.rand(data.shape[0], 1, generator=gen)
        x = (1 - time_) * noise + time_ * data
        loss = (model.velocity(obs, x, time_) - (data - noise)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return actor


def run_toy_episode(env: ToyVLAEnv, policy: RetrieveThenSteerPolicy, cfg: ToyConfig, seed: int,
                    memory: SuccessMemory | None) -> dict:
    """One episode of chunked execution; records decisions into ``memory`` and commits."""
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed + 7919)
    success, signal, t0s, priors, latency = False, [0.0], [], [], []
    for _ in range(cfg.decisions):
        td.set(("rts", "noise"), torch.randn(cfg.chunk_size, cfg.action_dim, generator=gen))
        start = time.perf_counter()
        td = policy(td)
        latency.append(time.perf_counter() - start)
        t0s.append(float(td["rts", "t0"]))
        priors.append(bool(td["rts", "has_prior"]))
        if memory is not None:
            memory.record_decision(td[KEY_KEY])
        chunk = td[ACTION_CHUNK_KEY]
        for h in range(cfg.chunk_size):
            td["action"] = chunk[h]
            td = env.step(td)
            if memory is not None:
                memory.record_action(chunk[h])
            nxt = td["next"]
            success = success or bool(nxt["success"])
            td = nxt.clone()
            if success:
                break
        signal.append(float(success))
        if success:
            break
    if memory is not None:
        memory.commit(0, torch.tensor(signal))
    return {"success": success, "mean_t0": sum(t0s) / len(t0s),
            "prior_fraction": sum(priors) / len(priors), "latency": sum(latency) / len(latency)}


def run_toy_deployment(cfg: ToyConfig, progress: bool = True) -> dict:
    """Base vs RtS over the same seeds; returns per-episode records and the summary."""
    from tqdm import tqdm

    actor = train_toy_flow_policy(cfg)
    # Retrieval features: the target part of the state plus a constant, so that cosine
    # similarity separates targets of different magnitude along the same direction.
    def tokens(obs: torch.Tensor) -> torch.Tensor:
        target = obs[..., cfg.action_dim :]
        return torch.cat([target, torch.ones_like(target[..., :1])], -1)

    frozen = FlowMatchingPolicyAdapter(actor, cfg.chunk_size, cfg.action_dim, token_fn=tokens)
    frozen_hash = parameter_hash(frozen)
    env = ToyVLAEnv(action_dim=cfg.action_dim, state_dim=2 * cfg.action_dim,
                    success_steps=cfg.success_steps, success_tol=cfg.success_tol, seed=cfg.seed)
    memory = SuccessMemory(cfg.action_dim + 1, cfg.chunk_size, cfg.action_dim,
                           estimator=EnvStageProgress(num_stages=1), eta=cfg.eta)
    guidance = AdaptiveGuidance(s_ref=cfg.gamma_sim, s_scale=cfg.s_scale, t_min=cfg.t_min)
    base = RetrieveThenSteerPolicy(frozen, SuccessMemory(cfg.action_dim + 1, cfg.chunk_size,
                                   cfg.action_dim), sampler="flow_euler")
    rts = RetrieveThenSteerPolicy(frozen, memory, sampler=cfg.sampler, k=cfg.k,
                                  gamma_sim=cfg.gamma_sim, tau=cfg.tau, guidance=guidance)
    seeds = [cfg.seed * 100_000 + i for i in range(cfg.episodes)]
    records = {"base": [], "rts": []}
    bar = tqdm(total=2 * cfg.episodes, disable=not progress, desc="toy deploy")
    for name, pol, mem in (("base", base, None), ("rts", rts, memory)):
        for s in seeds:
            rec = run_toy_episode(env, pol, cfg, s, mem)
            rec["memory_size"] = len(memory) if mem is not None else 0
            records[name].append(rec)
            ok = [r["success"] for r in records[name]]
            bar.set_postfix({name: f"{sum(ok) / len(ok):.2f}", "memory": len(memory)})
            bar.update()
    bar.close()
    b = torch.tensor([float(r["success"]) for r in records["base"]])
    r = torch.tensor([float(x["success"]) for x in records["rts"]])
    cmp = paired_comparison(r, b, generator=torch.Generator().manual_seed(cfg.seed))
    lat_b = sum(x["latency"] for x in records["base"]) / cfg.episodes
    lat_r = sum(x["latency"] for x in records["rts"]) / cfg.episodes
    return {
        "config": cfg.__dict__,
        "seeds": seeds,
        "base_success": float(b.mean()),
        "rts_success": float(r.mean()),
        "paired_difference": float(cmp["estimate"]),
        "paired_ci": [float(cmp["ci_low"]), float(cmp["ci_high"])],
        "probability_of_improvement": float(cmp["probability_of_improvement"]),
        "rts_prior_fraction": sum(x["prior_fraction"] for x in records["rts"]) / cfg.episodes,
        "rts_mean_t0": sum(x["mean_t0"] for x in records["rts"]) / cfg.episodes,
        "latency_ratio": lat_r / lat_b,
        "memory": memory.stats(),
        "policy_unchanged": parameter_hash(frozen) == frozen_hash,
        "episodes": records,
    }


def summary_table(result: dict) -> str:
    """A printable table of the toy deployment's result."""
    lo, hi = result["paired_ci"]
    rows = [
        ("base success", f"{result['base_success']:.3f}"),
        ("RtS success", f"{result['rts_success']:.3f}"),
        ("paired diff (RtS - base)", f"{result['paired_difference']:+.3f}  95% CI [{lo:+.3f}, {hi:+.3f}]"),
        ("P(improvement)", f"{result['probability_of_improvement']:.3f}"),
        ("decisions with a prior", f"{result['rts_prior_fraction']:.3f}"),
        ("mean t0 (RtS)", f"{result['rts_mean_t0']:.3f}"),
        ("decision latency RtS / base", f"{result['latency_ratio']:.2f}x"),
        ("memory entries", str(result["memory"]["size"])),
        ("frozen policy unchanged", str(result["policy_unchanged"])),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
