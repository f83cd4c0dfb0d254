"""Running a (steered) policy for whole episodes with chunked execution."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from rts_torchrl.keys import ACTION_CHUNK_KEY, HAS_PRIOR_KEY, KEY_KEY, T0_KEY
from rts_torchrl.memory import SuccessMemory

__all__ = ["EpisodeResult", "run_episode"]


@dataclass
class EpisodeResult:
    """What one episode did."""

    seed: int
    success: bool
    max_stage: int
    steps: int
    decisions: int
    prior_fraction: float
    mean_t0: float
    decision_latency_s: float
    stages: list[int] = field(default_factory=list)


def run_episode(
    env,
    policy,
    seed: int,
    *,
    execute: int,
    memory: SuccessMemory | None = None,
    env_index: int = 0,
    noise_seed: int | None = None,
    task: str | int = -1,
) -> EpisodeResult:
    """One episode: decide a chunk, execute its first ``execute`` actions, repeat.

    ``env`` must step ``execute`` control actions at a time (``actions_per_step=execute``),
    so frames are rendered on decision steps only. With ``memory``, every decision's key and
    executed actions are recorded and the episode is committed at the end with the stage
    signal at each decision (oracle progress).

    Args:
        env: an env with ``actions_per_step == execute`` (e.g. :class:`AlohaBimanualEnv`).
        policy: a :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` (any sampler).
        seed (int): the episode's layout seed (``env.set_seed(seed)`` before reset).

    Keyword Args:
        execute (int): actions executed per decision.
        memory (SuccessMemory, optional): records and commits the episode.
        noise_seed (int, optional): seeds the sampler noise of each decision.
    """
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed if noise_seed is None else noise_seed)
    chunk = policy.policy.chunk_size
    adim = policy.policy.action_dim
    if execute > chunk:
        raise ValueError(f"run_episode: execute={execute} exceeds the chunk size {chunk}.")
    stages = [int(td["stage"])]
    priors, t0s, latency = [], [], 0.0
    decisions, steps, success = 0, 0, False
    while True:
        td.set(("rts", "noise"), torch.randn(chunk, adim, generator=gen))
        start = time.perf_counter()
        td = policy(td)
        latency += time.perf_counter() - start
        decisions += 1
        priors.append(bool(td[HAS_PRIOR_KEY]))
        t0s.append(float(td[T0_KEY]))
        actions = td[ACTION_CHUNK_KEY][:execute]
        if memory is not None:
            memory.record_decision(td[KEY_KEY], env_index)
        td["action"] = actions if execute > 1 else actions[0]
        out = env.step(td)
        nxt = out["next"]
        done_steps = int(nxt.get("executed_actions", torch.tensor([execute])).reshape(-1)[0])
        if memory is not None:
            for a in actions[:done_steps]:
                memory.record_action(a, env_index)
        steps += done_steps
        stages.append(int(nxt["stage"]))
        success = success or bool(nxt["success"])
        if bool(nxt["done"]):
            break
        td = nxt.clone()
    if memory is not None:
        memory.commit(env_index, torch.tensor(stages), task=task)
    return EpisodeResult(
        seed=seed, success=success, max_stage=max(stages), steps=steps, decisions=decisions,
        prior_fraction=sum(priors) / len(priors), mean_t0=sum(t0s) / len(t0s),
        decision_latency_s=latency / decisions, stages=stages,
    )


def success_rate(results: Sequence[EpisodeResult]) -> float:
    return sum(r.success for r in results) / max(1, len(results))
