"""Success rate of a frozen policy with its base sampler (``rts evaluate``, in-training evaluation).

The episodes are those of ``rts deploy``'s base arm: the same runner, the same env seeding
and the same sampler-noise seeding, so ``rts evaluate seed=S episodes=N`` reproduces the
first ``N`` base-arm episodes of ``rts deploy seed=S`` (single env, same ``execute``).
"""

from __future__ import annotations

import statistics
from dataclasses import asdict

import torch

__all__ = ["evaluate_checkpoint", "evaluate_policy"]


def evaluate_checkpoint(checkpoint: str, **kwargs) -> dict:
    """Loads ``checkpoint`` and runs :func:`evaluate_policy` on it."""
    from rts_torchrl.deploy.config import resolve_checkpoint
    from rts_torchrl.policies import load_policy

    result = evaluate_policy(load_policy(resolve_checkpoint(checkpoint)), **kwargs)
    return {"checkpoint": str(checkpoint), **result}


def evaluate_policy(
    policy,
    *,
    task: str = "transfer_cube",
    action_mode: str = "ee",
    episodes: int = 50,
    seed: int = 10_000,
    execute: int = 10,
    shift="none",
    shift_seed: int = 0,
    max_steps: int = 400,
    progress: bool = True,
) -> dict:
    """Runs a frozen :class:`ReferenceVLA` with its base sampler for ``episodes`` episodes.

    Args:
        policy: the frozen policy (a :class:`~rts_torchrl.policies.ReferenceVLA`).

    Keyword Args:
        task, action_mode, shift, shift_seed, max_steps: the env (``shift`` as in
            :class:`~rts_torchrl.deploy.config.EnvConfig`: ``"none"``, ``"default"`` or a mapping).
        episodes (int): episodes to run. seed (int): the env / noise seed.
        execute (int): chunk actions executed per decision.

    Returns:
        the success rate, the distribution of the highest stage reached and the per-episode
        records.
    """
    from tqdm import tqdm

    from rts_torchrl.deploy.config import IN_MEMORY_POLICY, DeployConfig, EnvConfig, check_execute
    from rts_torchrl.deploy.deployment import run_arm

    check_execute("evaluate_policy", execute, getattr(policy, "chunk_size", None), "the policy")
    env = EnvConfig(task=task, action_mode=action_mode, shift=shift, shift_seed=shift_seed,
                    max_steps=max_steps)
    cfg = DeployConfig(checkpoint=IN_MEMORY_POLICY, episodes=episodes, seed=seed,
                       execute=execute, arms=["base"], env=env, logger="", progress=False)
    bar = tqdm(total=episodes, disable=not progress, desc=f"eval {env.resolved_shift() or 'nominal'}")
    with torch.no_grad():
        records, _ = run_arm(cfg, policy, "base", bar=bar)
    bar.close()
    from rts_torchrl.envs import get_task

    stages = get_task(task).num_stages
    return {
        "task": task,
        "shift": env.resolved_shift(),
        "episodes": len(records),
        "seed": seed,
        "success_rate": sum(r.success for r in records) / len(records),
        "mean_max_stage": statistics.mean(r.max_stage for r in records),
        "stage_counts": {s: sum(r.max_stage == s for r in records) for s in range(stages + 1)},
        "results": [asdict(r) for r in records],
    }
