"""Scripted failure episodes for the progress critic, and the progress of their frames.

A critic trained only on successful demonstrations learns that the arms' motion *is* the
progress: in a scripted demo the cube always moves with the grippers, so the arm pose alone
predicts the label. A frozen policy mostly fails by missing the cube and then going through
the handover motions empty-handed, which such a critic scores as a success (measured in
``docs/critic.md``). These failure episodes give the critic the counter-examples: the
scripted transfer-cube demonstrator (:class:`~rts_torchrl.envs.scripted.ScriptedTransferCube`)
with one deliberate fault per episode, chosen from the episode's seed
(:class:`ScriptedFailureTransferCube`, a :class:`~rts_torchrl.envs.Demonstrator` reset with
``reset(td, seed=seed)``; recorded by :func:`record_failure_demos`):

* ``"miss"``: the plan is made for a cube displaced by 3-6 cm, so the right gripper closes
  on air and the arms then hand over nothing;
* ``"drop"``: the right gripper opens at ``t_drop`` (after the grasp, before the handover),
  so the cube falls back to the table;

and, with ``wander=True``, from ``t_wander`` on both arms add smooth random excursions
(sinusoids of 3-8 cm per axis) and toggle their grippers at random, like a confused policy
after a failed grasp.

Each frame gets a progress value :math:`p_t \\in [0, 1]` on the time scale of a successful
demo (:math:`T_\\mathrm{ref}` control steps to completion): it follows :math:`t / T_\\mathrm{ref}`
while the episode is still on a successful path, then stays at the level of "cube on the
table, not grasped", :math:`t_\\mathrm{close} / T_\\mathrm{ref}` (the moment the grasp would
close), after a miss or a drop. Pair labels follow from :func:`progress_pair_labels`, which
reduces to the VLAC labels :func:`~rts_torchrl.functional.vlac_pair_labels` for
:math:`p_t = t / T`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from rts_torchrl.envs.scripted import ScriptedTransferCube

__all__ = [
    "FAILURE_MODES",
    "T_CLOSE",
    "T_REF",
    "failure_plan",
    "failure_progress",
    "progress_pair_labels",
    "ScriptedFailureTransferCube",
    "failure_demonstrator",
    "record_failure_demos",
]

FAILURE_MODES = ("miss", "drop")
T_CLOSE = 135  #: ScriptedTransferCube: the right gripper starts closing on the cube
T_REF = 220  #: ScriptedTransferCube: stage 4 (completion) in a successful episode


def failure_plan(seed: int, *, wander: bool = False) -> dict[str, Any]:
    """The deterministic fault of episode ``seed``: mode, and offset or drop time (and, with
    ``wander``, the start and seed of the random excursions).

    Examples:
        >>> failure_plan(0)["mode"], failure_plan(1)["mode"], failure_plan(2, wander=True)["wander"] is None
        ('miss', 'drop', False)
    """
    rng = np.random.default_rng(10_000 + int(seed))
    mode = FAILURE_MODES[int(seed) % len(FAILURE_MODES)]
    angle = float(rng.uniform(0, 2 * np.pi))
    radius = float(rng.uniform(0.03, 0.06))
    plan = {
        "mode": mode,
        "offset": [radius * np.cos(angle), radius * np.sin(angle)] if mode == "miss" else [0.0, 0.0],
        "t_drop": int(rng.integers(165, 206)) if mode == "drop" else None,
        "wander": None,
    }
    if wander:
        plan["wander"] = {"start": int(rng.integers(170, 260)), "seed": int(rng.integers(2**31))}
    return plan


def _wander(actions: Tensor, start: int, seed: int) -> None:
    """Adds smooth random excursions to both arms' positions from ``start`` on (in place)."""
    rng = np.random.default_rng(seed)
    n = len(actions) - start
    if n <= 0:
        return
    t = np.arange(n, dtype=float)
    ramp = np.clip(t / 20.0, 0.0, 1.0)
    for arm in (0, 7):
        for axis in range(3):
            amp = rng.uniform(0.03, 0.08)
            freq = rng.uniform(1 / 90, 1 / 30)
            phase = rng.uniform(0, 2 * np.pi)
            wave = amp * (np.sin(2 * np.pi * freq * t + phase) - np.sin(phase)) * ramp
            actions[start:, arm + axis] += torch.as_tensor(wave, dtype=actions.dtype)
        grip = actions[start:, arm + 6].clone()
        k = 0
        while k < n:
            k += int(rng.integers(25, 60))
            grip[k:] = float(rng.integers(0, 2))
        actions[start:, arm + 6] = grip


def failure_progress(plan: dict[str, Any], length: int, *, t_ref: int = T_REF,
                     t_close: int = T_CLOSE) -> Tensor:
    """Per-frame progress ``[length]`` in ``[0, 1)`` of a failure episode of ``plan``.

    Examples:
        >>> p = failure_progress({"mode": "drop", "t_drop": 180}, 300, t_ref=200, t_close=100)
        >>> p[[0, 100, 180, 181, 299]].tolist()
        [0.0, 0.5, 0.8999999761581421, 0.5, 0.5]
        >>> failure_progress({"mode": "miss"}, 300, t_ref=200, t_close=100)[[50, 150]].tolist()
        [0.25, 0.5]
    """
    t = torch.arange(length, dtype=torch.float32)
    if plan["mode"] == "miss":
        stall = torch.full_like(t, float(t_close))
        return torch.minimum(t, stall) / t_ref
    if plan["mode"] == "drop":
        p = t / t_ref
        return torch.where(t > plan["t_drop"], torch.full_like(t, t_close / t_ref), p)
    raise ValueError(f"failure_progress: unknown mode {plan['mode']!r}; valid: {FAILURE_MODES}.")


def progress_pair_labels(p_first: Tensor, p_second: Tensor) -> Tensor:
    r"""Signed change between frames of progress :math:`p_a, p_b \in [0, 1]`, on ``[-100, 100]``.

    .. math::

        c = 100 \, \frac{p_b - p_a}{1 - \min(p_a, p_b)}

    the share of the remaining work done (or undone) between the two frames: accumulating it
    along an episode recovers :math:`100 p` wherever it rises, and reversed pairs get exactly
    the negative. With :math:`p_t = t / T` this is
    :func:`~rts_torchrl.functional.vlac_pair_labels`.

    Examples:
        >>> import torch
        >>> progress_pair_labels(torch.tensor([0.0, 0.5, 0.5, 0.75]), torch.tensor([0.25, 0.75, 0.5, 0.5]))
        tensor([ 25.,  50.,   0., -50.])
    """
    lo = torch.minimum(p_first, p_second)
    room = (1.0 - lo).clamp_min(1e-6)
    return (100.0 * (p_second - p_first) / room).clamp(-100.0, 100.0)


class ScriptedFailureTransferCube(ScriptedTransferCube):
    """The scripted transfer-cube demonstrator with the fault :func:`failure_plan` picks from
    the episode's seed.

    A :class:`~rts_torchrl.envs.Demonstrator`: ``reset(td, seed=seed)`` (the seed given to
    ``env.set_seed`` before the reset; ``record_demos`` passes it) plans the faulty episode.

    Args:
        *args, **kwargs: those of :class:`~rts_torchrl.envs.scripted.ScriptedTransferCube`.

    Keyword Args:
        wander (bool, optional): add the random excursions of :func:`failure_plan` after the
            fault. Defaults to ``False``.
    """

    def __init__(self, *args, wander: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.wander = bool(wander)
        self.fault: dict[str, Any] | None = None

    def reset(self, td: TensorDictBase, *, seed: int | None = None) -> None:
        if seed is None:
            raise ValueError(
                "ScriptedFailureTransferCube: reset(td, seed=seed) needs the episode's seed, which "
                "picks the fault (failure_plan(seed))."
            )
        self.fault = failure_plan(int(seed), wander=self.wander)
        env_state = td.get(("observation", "env_state")).detach().cpu().double().numpy().copy()
        believed = env_state.copy()
        believed[:2] += np.asarray(self.fault["offset"])
        self.waypoints = self.plan(believed)
        actions = self.actions(believed, self.horizon)
        if self.fault["mode"] == "drop":
            t = int(self.fault["t_drop"])
            ramp = torch.linspace(0.0, 1.0, 8)
            actions[t : t + 8, 13] = ramp[: max(0, min(8, len(actions) - t))]
            actions[t + 8 :, 13] = 1.0
        if self.fault.get("wander"):
            _wander(actions, int(self.fault["wander"]["start"]), int(self.fault["wander"]["seed"]))
        self._start(actions)


def failure_demonstrator(**kwargs) -> ScriptedFailureTransferCube:
    """``ScriptedFailureTransferCube(**kwargs)`` (kept as the function callers used)."""
    return ScriptedFailureTransferCube(**kwargs)


def record_failure_demos(
    out: str | os.PathLike,
    episodes: int,
    *,
    seed: int = 1000,
    cameras=("top", "left_wrist", "right_wrist"),
    image_size=(96, 128),
    max_steps: int = 330,
    wander: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Records ``episodes`` scripted failure episodes (seeds ``seed, seed + 1, ...``) to ``out``.

    The dataset has the layout of :func:`~rts_torchrl.envs.record_demos` (failures kept;
    an episode that succeeds despite its fault is stored with ``success: true`` and left out
    by the critic's training); the manifest's ``failure_plans`` maps each seed to its fault.
    ``wander=True`` adds the random excursions of :func:`failure_plan` (use a longer
    ``max_steps``, e.g. 400, the policy's episode length).
    """
    from rts_torchrl.envs import AlohaBimanualEnv, record_demos

    plans = {str(seed + i): failure_plan(seed + i, wander=wander) for i in range(2 * episodes)}

    def make_env():
        return AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=tuple(cameras),
                                image_size=tuple(image_size), max_steps=max_steps)

    demonstrator = ScriptedFailureTransferCube(wander=wander)
    return record_demos(make_env, demonstrator, episodes, out, seed=seed, keep_failures=True,
                        overwrite=overwrite, progress=progress,
                        metadata={"failure_plans": plans, "t_ref": T_REF, "t_close": T_CLOSE})
