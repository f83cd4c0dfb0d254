"""Success rate of a frozen policy (base sampler) in nominal and shifted settings."""

from __future__ import annotations

import statistics
from dataclasses import asdict

import torch

from rts_torchrl.deploy.episodes import run_episode, success_rate
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import RetrieveThenSteerPolicy

__all__ = ["evaluate_checkpoint", "evaluate_policy", "DEFAULT_SHIFTS"]

#: the default deployment shift of each task (fixed for a whole deployment): the object
#: layout narrowed to a local region covering 30% of the training range per axis. Camera
#: offsets of 0.1 (5 mm, 1 deg) and actuation biases of 1 cm already take the shipped
#: transfer-cube policy to 0/30 (docs/policy.md), so they are not the default.
DEFAULT_SHIFTS = {
    "transfer_cube": {"layout": 0.3},
    "insertion": {"layout": 0.3},
}


def evaluate_checkpoint(checkpoint: str, **kwargs) -> dict:
    """Loads ``checkpoint`` and runs :func:`evaluate_policy` on it."""
    from rts_torchrl.policies import ReferenceVLA

    result = evaluate_policy(ReferenceVLA.load(checkpoint), **kwargs)
    return {"checkpoint": str(checkpoint), **result}


def evaluate_policy(
    policy,
    *,
    task: str = "transfer_cube",
    action_mode: str = "ee",
    episodes: int = 50,
    seed: int = 10_000,
    execute: int = 10,
    shift=None,
    progress: bool = True,
) -> dict:
    """Runs a frozen :class:`ReferenceVLA` with its base sampler for ``episodes`` seeded episodes.

    Episode ``i`` uses layout seed ``seed + i``. Returns the success rate, the distribution of
    the highest stage reached and the per-episode results.
    """
    from tqdm import tqdm

    from rts_torchrl.deploy.deployment import reference_key_dim
    from rts_torchrl.envs import AlohaBimanualEnv

    cfg = policy.config
    env = AlohaBimanualEnv(task, action_mode=action_mode, cameras=cfg.cameras,
                           image_size=cfg.image_size, actions_per_step=execute, shift=shift)
    base = RetrieveThenSteerPolicy(policy, SuccessMemory(reference_key_dim(cfg), cfg.chunk_size,
                                                         cfg.action_dim),
                                   sampler="flow_euler" if cfg.kind == "flow" else "ddim")
    results = []
    with torch.no_grad():
        for i in tqdm(range(episodes), disable=not progress, desc=f"eval {shift or 'nominal'}"):
            results.append(run_episode(env, base, seed + i, execute=execute))
    env.close()
    return {
        "task": task,
        "shift": shift,
        "episodes": episodes,
        "seeds": [seed, seed + episodes - 1],
        "success_rate": success_rate(results),
        "mean_max_stage": statistics.mean(r.max_stage for r in results),
        "stage_counts": {s: sum(r.max_stage == s for r in results) for s in range(5)},
        "results": [asdict(r) for r in results],
    }
