"""Continuous deployment on TorchRL's :class:`~torchrl.collectors.Collector`.

A deployment runs one *arm* (the frozen base sampler, or RtS with its memory) for a number
of episodes on a seeded environment batch: episodes flow through the collector, the
:class:`~rts_torchrl.envs.SuccessMemoryWriter` commits verified prefixes as they finish and
later decisions retrieve them. Every arm resets its environments with the same seeds, so
episode ``k`` of environment ``b`` starts from the same state in every arm and arms are
compared pairwise.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from torchrl.collectors import Collector

from rts_torchrl.deploy.actor import LATENCY_KEY, ChunkExecutionActor
from rts_torchrl.keys import HAS_PRIOR_KEY, T0_KEY

__all__ = ["EpisodeRecord", "collect_episodes", "episodes_per_env"]

_ENV_STATE_KEY = ("observation", "env_state")


@dataclass
class EpisodeRecord:
    """What one deployed episode did (one row of ``episodes.csv``)."""

    arm: str
    episode: int  #: order of completion within the arm
    env: int  #: environment of the batch
    env_episode: int  #: ordinal of the episode within its environment (the pairing index)
    success: bool
    max_stage: int
    completion: float  #: max stage / final stage (0..1)
    decisions: int
    control_steps: int
    prior_fraction: float
    mean_t0: float
    latency_s: float  #: mean decision latency
    memory_size: int  #: entries in the memory when the episode ended
    committed: bool  #: the episode wrote entries to the memory
    score: float  #: completion score P of the memory's progress calibration (-1 without)
    initial_state: list[float] = field(default_factory=list, repr=False)

    def row(self) -> dict[str, Any]:
        row = dict(self.__dict__)
        row.pop("initial_state")
        row["success"] = int(self.success)
        row["committed"] = int(self.committed)
        return row


class _Running:
    __slots__ = ("stages", "priors", "t0s", "latency", "steps", "initial")

    def __init__(self) -> None:
        self.stages, self.priors, self.t0s = [], [], []
        self.latency, self.steps, self.initial = 0.0, 0, None


def collect_episodes(
    env,
    actor: ChunkExecutionActor,
    *,
    episodes_per_env: int,
    arm: str = "rts",
    seed: int = 0,
    num_stages: int = 4,
    steps_per_batch: int = 1,
    commits: dict[int, deque] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    max_batches: int | None = None,
) -> list[EpisodeRecord]:
    """Runs ``actor`` on ``env`` through a :class:`~torchrl.collectors.Collector`.

    ``env`` (batched or not) is seeded with ``seed`` first; collection stops once every
    environment finished ``episodes_per_env`` episodes (episodes finishing after that are
    not recorded).

    Args:
        env: the deployment env (with a :class:`SuccessMemoryWriter` for RtS).
        actor (ChunkExecutionActor): the deployed actor.

    Keyword Args:
        episodes_per_env (int): episodes recorded per environment of the batch.
        arm (str, optional): name written into the records. Defaults to ``"rts"``.
        seed (int, optional): env seed. Defaults to ``0``.
        num_stages (int, optional): stage of task completion. Defaults to ``4``.
        steps_per_batch (int, optional): decision steps per env per collector batch.
        commits (dict, optional): per-env queues of ``(calibration, wrote entries, memory
            size)`` filled by the writer's ``on_commit``, matched to finished episodes in order.
        on_episode (callable, optional): called with each finished :class:`EpisodeRecord`.
        max_batches (int, optional): a safety cap on collector batches.
    """
    if episodes_per_env < 1:
        raise ValueError(f"collect_episodes: episodes_per_env must be >= 1, got {episodes_per_env}.")
    env.set_seed(int(seed))
    num_envs = max(1, env.batch_size.numel())
    collector = Collector(
        env, actor, frames_per_batch=num_envs * int(steps_per_batch), total_frames=-1,
        trust_policy=True, use_buffers=False, auto_register_policy_transforms=False,
    )
    running = [_Running() for _ in range(num_envs)]
    done_count = [0] * num_envs
    records: list[EpisodeRecord] = []
    try:
        for i, batch in enumerate(collector):
            batch = batch.reshape(num_envs, -1) if batch.batch_dims != 2 else batch
            for t in range(batch.shape[1]):
                step = batch[:, t]
                has_prior = step.get(HAS_PRIOR_KEY).reshape(num_envs)
                t0 = step.get(T0_KEY).reshape(num_envs)
                latency = step.get(LATENCY_KEY).reshape(num_envs)
                stage = step.get(("next", "stage")).reshape(num_envs)
                executed = step.get(("next", "executed_actions"), None)
                done = step.get(("next", "done")).reshape(num_envs)
                success = step.get(("next", "success")).reshape(num_envs)
                state = step.get(_ENV_STATE_KEY, None)
                for b in range(num_envs):
                    run = running[b]
                    if run.initial is None:
                        run.initial = ([] if state is None else
                                       state[b].reshape(-1).tolist())
                        run.stages.append(int(step.get("stage").reshape(num_envs)[b]))
                    run.priors.append(bool(has_prior[b]))
                    run.t0s.append(float(t0[b]))
                    run.latency += float(latency[b])
                    run.steps += (int(executed.reshape(num_envs)[b]) if executed is not None
                                  else actor.execute)
                    run.stages.append(int(stage[b]))
                    if not done[b]:
                        continue
                    cal, wrote, size = (None, False, 0)
                    if commits is not None and commits.get(b):
                        cal, wrote, size = commits[b].popleft()
                    if done_count[b] < episodes_per_env:
                        n = len(run.priors)
                        rec = EpisodeRecord(
                            arm=arm, episode=len(records), env=b, env_episode=done_count[b],
                            success=bool(success[b]) or max(run.stages) >= num_stages,
                            max_stage=max(run.stages),
                            completion=max(run.stages) / num_stages, decisions=n,
                            control_steps=run.steps, prior_fraction=sum(run.priors) / n,
                            mean_t0=sum(run.t0s) / n, latency_s=run.latency / n,
                            memory_size=size, committed=wrote,
                            score=-1.0 if cal is None else float(cal.score),
                            initial_state=run.initial,
                        )
                        records.append(rec)
                        if on_episode is not None:
                            on_episode(rec)
                    done_count[b] += 1
                    running[b] = _Running()
            if min(done_count) >= episodes_per_env:
                break
            if max_batches is not None and i + 1 >= max_batches:
                break
    finally:
        collector.shutdown(close_env=False)
    return records


def episodes_per_env(episodes: int, num_envs: int) -> int:
    """Episodes each environment runs so that the batch runs at least ``episodes``."""
    return math.ceil(int(episodes) / max(1, int(num_envs)))
