"""A guard against harm and lock-in: exploration episodes and a sequential test on success.

Without an oracle the deployment cannot know whether steering helps, but it can measure it: a
small share of episodes runs the frozen base sampler (exploration), and the success rates of
steered and unsteered episodes are compared as the deployment goes. When steered episodes
fail credibly more often than unsteered ones, the guard *backs off*: most episodes run
unsteered (their successes still enter the memory, so the memory keeps growing and can
recover) and only a few steered probes continue; when the evidence turns, it steers again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical

from rts_torchrl.envs.episodes import _EpisodeTransform, _reset_envs
from rts_torchrl.keys import STEER_KEY

__all__ = ["SteeringGuard", "steering_worse_probability"]


def steering_worse_probability(steered: tuple[int, int], unsteered: tuple[int, int], *,
                               margin: float = 0.0, samples: int = 4000,
                               generator: torch.Generator | None = None) -> float:
    r""":math:`P(p_s < p_u - \delta)` under independent Beta(1 + wins, 1 + losses) posteriors of
    the steered and unsteered success rates (Monte Carlo).

    Args:
        steered, unsteered: ``(successes, episodes)``.

    Keyword Args:
        margin (float, optional): :math:`\delta`. Defaults to ``0``.
        samples (int, optional): Monte Carlo samples. Defaults to ``4000``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> round(steering_worse_probability((0, 10), (5, 5), generator=g), 2)
        1.0
        >>> round(steering_worse_probability((5, 10), (5, 10), generator=g), 1)
        0.5
    """
    (ks, ns), (ku, nu) = steered, unsteered
    if not (0 <= ks <= ns and 0 <= ku <= nu):
        raise ValueError(f"steering_worse_probability: bad counts {steered}, {unsteered}.")
    beta = torch.distributions.Beta
    gen_state = None
    if generator is not None:
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (), generator=generator)))
    try:
        ps = beta(torch.tensor(1.0 + ks), torch.tensor(1.0 + ns - ks)).sample((samples,))
        pu = beta(torch.tensor(1.0 + ku), torch.tensor(1.0 + nu - ku)).sample((samples,))
    finally:
        if gen_state is not None:
            torch.random.set_rng_state(gen_state)
    return float((ps < pu - margin).float().mean())


class SteeringGuard(_EpisodeTransform):
    """Decides per episode whether the policy may steer, and backs off when steering hurts.

    At every reset the guard draws, per environment, whether the new episode is steered (with
    probability ``1 - explore`` normally, ``backoff_share`` while backed off) and writes the
    decision at ``("rts", "steer")`` into the reset and step outputs, which
    :class:`~rts_torchrl.modules.EvidenceGuidance` reads (``False``: the frozen base sampler
    for the whole episode). When an episode ends its success is counted for its kind; after
    each episode, once both kinds have ``min_episodes``, the guard computes
    :func:`steering_worse_probability` and backs off when it exceeds ``backoff_at``
    (resumes when it falls below ``resume_at``). Every change is logged in :attr:`history`.

    Keyword Args:
        explore (float, optional): share of unsteered episodes while steering. Defaults to ``0.1``.
        backoff_share (float, optional): share of steered (probe) episodes while backed off.
            Defaults to ``0.2``.
        min_episodes (int, optional): episodes of each kind before any test. Defaults to ``4``.
        backoff_at (float, optional): back off when P(steered worse) exceeds it. Defaults to ``0.9``.
        resume_at (float, optional): steer again when it falls below it. Defaults to ``0.5``.
        seed (int, optional): seed of the draws. Defaults to ``0``.
        on_change (callable, optional): called with each logged decision (a dict).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> guard = SteeringGuard(explore=0.5, seed=1)
        >>> env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=2), guard)
        >>> td = env.reset()
        >>> td["rts", "steer"].dtype, guard.counts()
        (torch.bool, {'steered': (0, 0), 'unsteered': (0, 0)})
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`SteeringGuard`.

        Attributes:
            steer: the switch written. Defaults to ``("rts", "steer")``.
            success: episode success (read at done). Defaults to ``"success"``.
            done, reset: end of episode / partial-reset mask, from the parent env by default.
        """

        steer: NestedKey = STEER_KEY
        success: NestedKey = "success"
        done: NestedKey = "done"
        reset: NestedKey = "_reset"

    def __init__(self, *, explore: float = 0.1, backoff_share: float = 0.2, min_episodes: int = 4,
                 backoff_at: float = 0.9, resume_at: float = 0.5, seed: int = 0,
                 on_change: Callable[[dict], None] | None = None) -> None:
        for name, value in (("explore", explore), ("backoff_share", backoff_share),
                            ("backoff_at", backoff_at), ("resume_at", resume_at)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"SteeringGuard: {name} must be in [0, 1], got {value!r}.")
        if resume_at > backoff_at:
            raise ValueError(
                f"SteeringGuard: resume_at ({resume_at}) must not exceed backoff_at ({backoff_at})."
            )
        if int(min_episodes) < 1:
            raise ValueError(f"SteeringGuard: min_episodes must be >= 1, got {min_episodes!r}.")
        super().__init__()
        self.out_keys = [self._tensor_keys.steer]
        self.explore, self.backoff_share = float(explore), float(backoff_share)
        self.min_episodes = int(min_episodes)
        self.backoff_at, self.resume_at = float(backoff_at), float(resume_at)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.on_change = on_change
        self.backed_off = False
        self.history: list[dict[str, Any]] = []
        self._wins = {True: 0, False: 0}
        self._episodes = {True: 0, False: 0}
        self._current: dict[int, bool] = {}
        self._finished = 0

    def set_keys(self, **kwargs) -> SteeringGuard:
        """Renames the keys the guard reads or writes, e.g. ``set_keys(steer=("my", "steer"))``."""
        super().set_keys(**kwargs)
        self.out_keys = [self._tensor_keys.steer]
        return self

    # ------------------------------------------------------------------ state
    @property
    def steered_share(self) -> float:
        """Probability that a new episode is steered."""
        return self.backoff_share if self.backed_off else 1.0 - self.explore

    def counts(self) -> dict[str, tuple[int, int]]:
        """``(successes, episodes)`` of steered and unsteered episodes so far."""
        return {"steered": (self._wins[True], self._episodes[True]),
                "unsteered": (self._wins[False], self._episodes[False])}

    def start_episode(self, env_index: int = 0) -> bool:
        """Draws whether the episode starting in ``env_index`` is steered (called at reset)."""
        steer = bool(torch.rand((), generator=self.generator) < self.steered_share)
        self._current[env_index] = steer
        return steer

    def end_episode(self, env_index: int, success: bool) -> None:
        """Counts the finished episode of ``env_index`` and updates the back-off decision
        (called when the env reports done)."""
        kind = self._current.get(env_index, True)
        self._episodes[kind] += 1
        self._wins[kind] += int(bool(success))
        self._finished += 1
        self._update()

    def _update(self) -> None:
        c = self.counts()
        if min(c["steered"][1], c["unsteered"][1]) < self.min_episodes:
            return
        p = steering_worse_probability(c["steered"], c["unsteered"], generator=self.generator)
        reason = None
        if not self.backed_off and p > self.backoff_at:
            self.backed_off, reason = True, "back off: steered episodes fail more often"
        elif self.backed_off and p < self.resume_at:
            self.backed_off, reason = False, "resume: steering no longer worse"
        if reason is not None:
            entry = {"episode": self._finished, "steered_share": self.steered_share,
                     "steered": c["steered"], "unsteered": c["unsteered"], "p_worse": p,
                     "reason": reason}
            self.history.append(entry)
            if self.on_change is not None:
                self.on_change(entry)

    # ------------------------------------------------------------ transform API
    def _flag(self, td: TensorDictBase) -> None:
        n = max(1, td.batch_size.numel())
        flags = torch.tensor([self._current.get(b, True) for b in range(n)], dtype=torch.bool)
        td.set(self.tensor_keys.steer, flags.reshape(td.batch_size) if td.batch_dims else flags[0])

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = max(1, tensordict_reset.batch_size.numel())
        for b in _reset_envs(self, tensordict, n):
            self.start_episode(b)
        self._flag(tensordict_reset)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        n = max(1, next_tensordict.batch_size.numel())
        done = next_tensordict.get(self.tensor_keys.done).reshape(n)
        success = next_tensordict.get(self.tensor_keys.success).reshape(n)
        for b in range(n):
            if done[b]:
                self.end_episode(b, bool(success[b]))
        self._flag(next_tensordict)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.tensor_keys.steer] = Categorical(
            2, shape=observation_spec.shape, dtype=torch.bool, device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(explore={self.explore}, backoff_share={self.backoff_share}, "
                f"backed_off={self.backed_off})")

