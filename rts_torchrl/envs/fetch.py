"""Fetch manipulation tasks (gymnasium-robotics) as small, fast TorchRL envs for smoke tests.

:func:`make_fetch_env` wraps a gymnasium-robotics Fetch task in TorchRL's
:class:`~torchrl.envs.GymEnv` and reshapes its goal-conditioned dict observation into the
keys the rest of the package reads (TorchRL's VLA schema, like
:class:`~rts_torchrl.envs.AlohaBimanualEnv`, minus the images)::

    observation: {state: float32 [31]}   # observation (25) | achieved_goal (3) | desired_goal (3)
    language_instruction: str            # constant
    success: bool [1]                    # info["is_success"] of the last step (False at reset)
    step_count: int64 [1]                # StepCounter; truncation after max_steps

The env is state-only: nothing is rendered, and a 50-step episode takes about 0.1 s on
one CPU core. :class:`ScriptedFetchPickAndPlace` is a scripted demonstrator for
``FetchPickAndPlace`` (a :class:`~rts_torchrl.envs.scripted.Demonstrator`); its
:meth:`~ScriptedFetchPickAndPlace.as_policy` can be passed to ``env.rollout`` as the policy.

Layout of ``("observation", "state")`` for the object tasks (PickAndPlace, Push, Slide);
the slices are the module constants below (``FetchReach`` has no object: its state is
grip position (3) | finger joints (2) | grip velocity (3) | finger velocities (2) |
achieved_goal (3) | desired_goal (3), 16 entries)::

    [0:3]   GRIP_POS        gripper (grip site) position, world frame, metres
    [3:6]   OBJECT_POS      block position
    [6:9]   OBJECT_REL_POS  OBJECT_POS - GRIP_POS
    [9:11]  FINGERS         the two finger joint positions (about 0.05 each when open)
    [11:14] object rotation (Euler), [14:17] object linear velocity * dt,
    [17:20] object angular velocity * dt, [20:23] grip velocity * dt,
    [23:25] finger velocities * dt
    [25:28] ACHIEVED_GOAL   = OBJECT_POS
    [28:31] DESIRED_GOAL    the target position of the block

Actions are 4-D, ``[dx, dy, dz, gripper]`` in ``[-1, 1]``: a displacement of the gripper's
mocap target of up to 5 cm per axis and step, and the finger command (positive opens,
negative closes).
"""

from __future__ import annotations

import torch
from tensordict import NonTensorData, TensorDictBase
from torchrl.data import Categorical, Composite, NonTensor
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    GymEnv,
    RenameTransform,
    StepCounter,
    TensorDictPrimer,
    TransformedEnv,
)
from torchrl.envs.gym_like import BaseInfoDictReader

from rts_torchrl.envs._mujoco import ensure_headless_gl
from rts_torchrl.envs.scripted import as_policy
from rts_torchrl.keys import INSTRUCTION_KEY, STATE_KEY

__all__ = [
    "make_fetch_env",
    "ScriptedFetchPickAndPlace",
    "FETCH_TASKS",
    "FETCH_INSTRUCTIONS",
    "SuccessInfoReader",
    "GRIP_POS",
    "OBJECT_POS",
    "OBJECT_REL_POS",
    "FINGERS",
    "ACHIEVED_GOAL",
    "DESIRED_GOAL",
]

#: Fetch tasks of gymnasium-robotics 1.4 (``-v4``: the MuJoCo bindings, not mujoco-py).
FETCH_TASKS = (
    "FetchPickAndPlace-v4",
    "FetchPush-v4",
    "FetchSlide-v4",
    "FetchReach-v4",
    "FetchPickAndPlaceDense-v4",
    "FetchPushDense-v4",
    "FetchSlideDense-v4",
    "FetchReachDense-v4",
)
FETCH_INSTRUCTIONS = {
    "FetchPickAndPlace": "pick up the block and place it at the target",
    "FetchPush": "push the block to the target",
    "FetchSlide": "slide the puck to the target",
    "FetchReach": "move the gripper to the target",
}

GRIP_POS = slice(0, 3)
OBJECT_POS = slice(3, 6)
OBJECT_REL_POS = slice(6, 9)
FINGERS = slice(9, 11)
ACHIEVED_GOAL = slice(25, 28)
DESIRED_GOAL = slice(28, 31)

_FETCH_OBS_KEYS = ["observation", "achieved_goal", "desired_goal"]
_STATE_TMP = "_fetch_state"


def _register_fetch() -> None:
    ensure_headless_gl()
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)


def _instruction(task: str) -> str:
    family = task.split("-")[0].removesuffix("Dense")
    return FETCH_INSTRUCTIONS.get(family, "reach the goal")


class SuccessInfoReader(BaseInfoDictReader):
    """Writes ``info["is_success"]`` as a boolean ``success`` entry of shape ``[1]``.

    gymnasium-robotics returns ``is_success`` as a float32 scalar on every step and no info
    at reset; the reset value is ``False``.
    """

    def __init__(self, key: str = "success", device: torch.device | str | None = None) -> None:
        self.key = key
        self._spec = Composite(
            {key: Categorical(2, dtype=torch.bool, shape=(1,), device=device)}, shape=()
        )

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        value = bool(float(info_dict.get("is_success", 0.0)) > 0.5)
        tensordict.set(self.key, torch.tensor([value], device=tensordict.device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._spec


def make_fetch_env(
    task: str = "FetchPickAndPlace-v4",
    *,
    seed: int | None = None,
    max_steps: int = 50,
    device: torch.device | str = "cpu",
) -> TransformedEnv:
    """A gymnasium-robotics Fetch task as a state-only TorchRL env (see the module doc).

    Built as ``TransformedEnv(GymEnv(task), Compose(...))`` with TorchRL's own pieces:
    gymnasium's ``TimeLimit`` is disabled (``max_episode_steps=-1``) and truncation is a
    :class:`~torchrl.envs.StepCounter`; :class:`~torchrl.envs.DoubleToFloat`,
    :class:`~torchrl.envs.CatTensors` and :class:`~torchrl.envs.RenameTransform` build
    ``("observation", "state")``; a :class:`SuccessInfoReader` reads ``success`` from the
    info dict; a :class:`~torchrl.envs.TensorDictPrimer` writes the constant
    ``language_instruction`` (a ``NonTensor`` entry, carried over on every step). Fetch
    tasks never terminate; episodes end by truncation only.

    Args:
        task (str): a Fetch id registered by gymnasium-robotics, e.g. one of
            :data:`FETCH_TASKS`. Defaults to ``"FetchPickAndPlace-v4"``.

    Keyword Args:
        seed (int, optional): seeds the env (``env.set_seed``); episodes, and so the
            initial object and goal positions, are then reproducible. Defaults to
            ``None`` (gymnasium seeds itself from the OS).
        max_steps (int, optional): steps before truncation. Defaults to ``50`` (the
            registered episode length of the Fetch tasks).
        device (torch.device or str, optional): device of the output tensors. Defaults
            to ``"cpu"``.

    Examples:
        >>> env = make_fetch_env(seed=0)
        >>> td = env.reset()
        >>> td["observation", "state"].shape, td["observation", "state"].dtype
        (torch.Size([31]), torch.float32)
        >>> td["language_instruction"]
        'pick up the block and place it at the target'
        >>> rollout = env.rollout(100, ScriptedFetchPickAndPlace().as_policy())
        >>> rollout.shape, bool(rollout["next", "success"][-1])
        (torch.Size([50]), True)
    """
    if max_steps < 1:
        raise ValueError(f"make_fetch_env: max_steps must be >= 1, got {max_steps}.")
    _register_fetch()
    import gymnasium

    if task not in gymnasium.envs.registry or not task.startswith("Fetch"):
        known = sorted(k for k in gymnasium.envs.registry if k.startswith("Fetch"))
        raise ValueError(f"make_fetch_env: unknown Fetch task {task!r}; registered: {known}.")
    base = GymEnv(task, device=device, max_episode_steps=-1)
    base.set_info_dict_reader(SuccessInfoReader(device=device))
    instruction = _instruction(task)
    env = TransformedEnv(
        base,
        Compose(
            DoubleToFloat(),
            CatTensors(_FETCH_OBS_KEYS, out_key=_STATE_TMP, sort=False),
            RenameTransform([_STATE_TMP], [STATE_KEY]),
            TensorDictPrimer(
                primers={INSTRUCTION_KEY: NonTensor(shape=(), example_data=instruction)},
                default_value={INSTRUCTION_KEY: lambda: NonTensorData(instruction)},
            ),
            StepCounter(max_steps),
        ),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


class ScriptedFetchPickAndPlace:
    """Scripted pick-and-place demonstrator for ``FetchPickAndPlace``.

    A :class:`~rts_torchrl.envs.scripted.Demonstrator`: ``reset(td, seed=None)`` (a no-op),
    then ``demonstrator(td) -> action``; :meth:`as_policy` is the TorchRL ``td -> td`` policy
    (for ``env.rollout``).

    A stateless phase controller on ``("observation", "state")`` (see the module doc
    for the slices it reads: :data:`GRIP_POS`, :data:`OBJECT_POS`, :data:`FINGERS`,
    :data:`DESIRED_GOAL`). The phase is read off the state on every step, so the
    controller has no memory, works on any batch shape and recovers from a missed or
    dropped grasp:

    1. *approach*: gripper open, move to ``hover`` metres above the block;
    2. *descend*: once within ``align_tol`` of the block horizontally, go down onto it;
    3. *grasp*: once the grip site is within ``grasp_tol`` of the block, close the
       fingers and hold position;
    4. *transport*: while the fingers are closed on the block (their summed opening
       between ``min_width`` and ``closed_width``) and the grip site stays within
       ``hold_tol`` of it, keep them closed and move the block to the goal. A block that
       slips out of the hand, or fingers that closed on nothing, send it back to 1.

    Position commands are ``gain * error`` clipped to ``[-1, 1]`` (one unit is 5 cm of
    mocap displacement).

    Keyword Args:
        gain (float): proportional gain. Defaults to ``10.0``.
        hover (float): approach height above the block, metres. Defaults to ``0.05``.
        align_tol (float): horizontal distance below which the descent starts.
            Defaults to ``0.01``.
        grasp_tol (float): distance grip site - block below which the fingers close.
            Defaults to ``0.01``.
        closed_width (float): summed finger opening below which the block counts as
            grasped (fully open is about 0.1, closed on the 5 cm block about 0.05).
            Defaults to ``0.07``.
        min_width (float): summed finger opening below which the fingers closed on
            nothing. Defaults to ``0.02``.
        hold_tol (float): distance grip site - block within which a closed hand
            holds the block. Defaults to ``0.03``.
        state_key, action_key: the keys read, and written by :meth:`as_policy`.

    Examples:
        >>> env = make_fetch_env(seed=1)
        >>> demo = ScriptedFetchPickAndPlace()
        >>> demo(env.reset()).shape
        torch.Size([4])
        >>> env.reset().update(demo.as_policy()(env.reset()))["action"].shape
        torch.Size([4])
    """

    def __init__(
        self,
        *,
        gain: float = 10.0,
        hover: float = 0.05,
        align_tol: float = 0.01,
        grasp_tol: float = 0.01,
        closed_width: float = 0.07,
        min_width: float = 0.02,
        hold_tol: float = 0.03,
        state_key=STATE_KEY,
        action_key="action",
    ) -> None:
        self.gain = float(gain)
        self.hover = float(hover)
        self.align_tol = float(align_tol)
        self.grasp_tol = float(grasp_tol)
        self.closed_width = float(closed_width)
        self.min_width = float(min_width)
        self.hold_tol = float(hold_tol)
        self.state_key = state_key
        self.action_key = action_key

    def action(self, state: torch.Tensor) -> torch.Tensor:
        """Actions ``[*B, 4]`` for states ``[*B, 31]``."""
        if state.shape[-1] != 31:
            raise ValueError(
                "ScriptedFetchPickAndPlace: expected the 31-D state of an object Fetch "
                f"task, got a last dimension of {state.shape[-1]}."
            )
        grip = state[..., GRIP_POS]
        obj = state[..., OBJECT_POS]
        goal = state[..., DESIRED_GOAL]
        width = state[..., FINGERS].sum(-1, keepdim=True)
        rel = obj - grip
        dist = rel.norm(dim=-1, keepdim=True)
        xy_dist = rel[..., :2].norm(dim=-1, keepdim=True)
        at_block = dist < self.grasp_tol
        holding = (dist < self.hold_tol) & (width < self.closed_width) & (width > self.min_width)

        hover = torch.zeros_like(obj)
        hover[..., 2] = self.hover
        reach_target = torch.where(xy_dist > self.align_tol, obj + hover, obj)
        # Transport moves the block (not the grip site) onto the goal.
        delta = torch.where(holding, goal - obj, reach_target - grip)
        move = (self.gain * delta).clamp(-1.0, 1.0)
        move = torch.where(at_block & ~holding, torch.zeros_like(move), move)
        close = at_block | holding
        fingers = torch.where(close, -torch.ones_like(width), torch.ones_like(width))
        return torch.cat([move, fingers], dim=-1)

    def reset(self, tensordict: TensorDictBase | None = None, *, seed: int | None = None) -> None:
        """No-op (the controller is stateless); here for the
        :class:`~rts_torchrl.envs.scripted.Demonstrator` protocol."""

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action ``[*B, 4]`` for the observation in ``tensordict`` (nothing is written)."""
        return self.action(tensordict.get(self.state_key))

    def as_policy(self):
        """A ``td -> td`` TorchRL policy writing ``self(td)`` to ``action_key`` (for ``env.rollout``)."""
        return as_policy(self, action_key=self.action_key)
