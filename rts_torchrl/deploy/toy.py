"""A small end-to-end Retrieve-then-Steer deployment on TorchRL's ``ToyVLAEnv``.

The frozen policy is TorchRL's own :class:`~torchrl.modules.FlowMatchingPolicy`, trained
here for a few seconds to produce action chunks that track the target the env exposes in
its state. Briefly trained, its chunks scatter around the target: it succeeds in part of
the episodes. Base and RtS then run on the same sequence of seeds; RtS stores its own
successful chunks and steers later decisions with them.

Episodes run through the same runner as ``rts deploy`` (:func:`rts_torchrl.envs.run_episodes`):
the chunk is executed open loop by TorchRL's :class:`~torchrl.envs.MultiAction`, successes
are committed by the :class:`~rts_torchrl.envs.SuccessMemoryWriter`. A smoke-sized job.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torchrl.envs import Compose, MultiAction, StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import FlowMatchingPolicy

from rts_torchrl.deploy.summary import summarize
from rts_torchrl.deploy.summary import summary_table as deploy_summary_table
from rts_torchrl.envs.episodes import EpisodeStatistics
from rts_torchrl.envs.runner import run_episodes
from rts_torchrl.envs.transforms import SuccessMemoryWriter
from rts_torchrl.memory import EnvStageProgress, SuccessMemory
from rts_torchrl.modules import AdaptiveGuidance, RetrieveThenSteerPolicy
from rts_torchrl.modules.actor import ChunkExecutionActor
from rts_torchrl.modules.samplers import make_sampler
from rts_torchrl.policies import FlowMatchingPolicyAdapter, parameter_hash

__all__ = ["ToyConfig", "train_toy_flow_policy", "make_toy_env", "run_toy_deployment", "summary_table"]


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
    sampler: dict[str, Any] = field(default_factory=lambda: {"name": "prior_guided_flow"})
    k: int = 10
    gamma_sim: float = 0.999
    s_scale: float = 0.001
    tau: float = 0.05
    t_min: float = 0.3
    eta: float = 0.95
    out_dir: str = "outputs/toy"
    progress: bool = True

    def __post_init__(self) -> None:
        from rts_torchrl.deploy.config import (
            _check_positive,
            _check_range,
            _check_sampler,
            check_output_path,
            check_seed,
        )

        owner = "rts toy"
        self.sampler = dict(self.sampler)
        _check_sampler(owner, self.sampler.get("name"))
        for name in ("episodes", "action_dim", "chunk_size", "decisions", "success_steps",
                     "train_steps", "hidden", "num_steps", "k"):
            _check_range(owner, name, getattr(self, name), 1)
        check_seed(owner, "seed", self.seed)
        _check_range(owner, "success_tol", self.success_tol, 0.0, 0.5)
        _check_range(owner, "eta", self.eta, 0.0, 1.0)
        _check_range(owner, "t_min", self.t_min, 0.0, 1.0)
        _check_range(owner, "gamma_sim", self.gamma_sim, -1.0, 1.0)
        _check_positive(owner, "s_scale", self.s_scale)
        _check_positive(owner, "tau", self.tau)
        check_output_path(owner, "out_dir", self.out_dir)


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


def make_toy_env(cfg: ToyConfig, transforms=()) -> TransformedEnv:
    """ToyVLAEnv stepping one chunk per TorchRL step (:class:`~torchrl.envs.MultiAction`),
    for at most ``decisions`` chunks (:class:`~torchrl.envs.StepCounter` counts the actions)."""
    env = ToyVLAEnv(action_dim=cfg.action_dim, state_dim=2 * cfg.action_dim,
                    success_steps=cfg.success_steps, success_tol=cfg.success_tol, seed=cfg.seed)
    limit = StepCounter(max_steps=cfg.decisions * cfg.chunk_size)
    return TransformedEnv(env, Compose(limit, MultiAction(), *transforms))


def run_toy_deployment(cfg: ToyConfig) -> dict:
    """Base vs RtS on the same seeded episodes; returns per-episode records and the summary."""
    from tqdm import tqdm

    actor = train_toy_flow_policy(cfg)

    # Retrieval features: the target part of the state plus a constant, so that cosine
    # similarity separates targets of different magnitude along the same direction.
    def tokens(obs: torch.Tensor) -> torch.Tensor:
        target = obs[..., cfg.action_dim :]
        return torch.cat([target, torch.ones_like(target[..., :1])], -1)

    frozen = FlowMatchingPolicyAdapter(actor, cfg.chunk_size, cfg.action_dim, token_fn=tokens)
    frozen_hash = parameter_hash(frozen)
    key_dim = cfg.action_dim + 1
    memory = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim,
                           estimator=EnvStageProgress(1, signal_key="success"), eta=cfg.eta)
    guidance = AdaptiveGuidance(s_ref=cfg.gamma_sim, s_scale=cfg.s_scale, t_min=cfg.t_min)
    sampler_kwargs = {k: v for k, v in cfg.sampler.items() if k != "name"}
    arms = {
        "base": RetrieveThenSteerPolicy(
            frozen, SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim), sampler="flow_euler",
            generator=torch.Generator().manual_seed(cfg.seed)),
        "rts": RetrieveThenSteerPolicy(
            frozen, memory, sampler=make_sampler(cfg.sampler["name"], kind="flow", **sampler_kwargs),
            k=cfg.k, gamma_sim=cfg.gamma_sim, tau=cfg.tau, guidance=guidance,
            generator=torch.Generator().manual_seed(cfg.seed)),
    }
    bar = tqdm(total=2 * cfg.episodes, disable=not cfg.progress, desc="toy deploy")
    records = {}
    for name, policy in arms.items():
        stats = EpisodeStatistics(num_stages=1, arm=name, actions_per_step=cfg.chunk_size,
                                  on_episode=lambda rec: bar.update())
        stats.set_keys(stage="success", env_state=("observation", "state"))
        transforms = []
        if name == "rts":
            def on_commit(b, result, stats=stats):
                stats.note_commit(b, written=result.written, score=result.score,
                                  memory_size=len(memory))

            transforms.append(SuccessMemoryWriter(memory, on_commit=on_commit))
        env = make_toy_env(cfg, transforms)
        records[name] = run_episodes(env, ChunkExecutionActor(policy, cfg.chunk_size),
                                     episodes_per_env=cfg.episodes, seed=cfg.seed,
                                     statistics=stats).records
    bar.close()
    summary = summarize(records, seed=cfg.seed)
    return {
        "config": asdict(cfg),
        "summary": summary,
        "memory": memory.stats(),
        "policy_unchanged": parameter_hash(frozen) == frozen_hash,
        "records": records,
    }


def summary_table(result: dict) -> str:
    """A printable table of the toy deployment's result."""
    return deploy_summary_table(result["summary"], extra=[
        ("memory entries", str(result["memory"]["size"])),
        ("frozen policy unchanged", str(result["policy_unchanged"])),
    ])
