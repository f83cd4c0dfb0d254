"""The task registry: every fact about a task in one place, beside the env that runs it.

In the spirit of dm_control's ``suite`` registry, one frozen :class:`TaskSpec` per task
holds what the rest of the package needs to know about it: the instruction, the object
layout ranges, gym-aloha's MJCF model and task class per action mode, the default
deployment shift, the number of reward stages, the action layout of each action mode (as
plain data, so that ``envs`` never imports ``modules``) and the scripted demonstrator.
:class:`~rts_torchrl.envs.AlohaBimanualEnv` reads its facts from here; so do the commands
(``rts demos``, ``rts deploy``, ...) through :func:`get_task`.

Adding a task: write its scripted demonstrator (a subclass of
:class:`~rts_torchrl.envs.scripted.ScriptedEEPolicy`), build a :class:`TaskSpec` and pass it
to :func:`register_task`.

Examples:
    >>> spec = get_task("transfer_cube")
    >>> spec.num_stages, dict(spec.default_shift), spec.action_modes
    (4, {'layout': 0.3}, ('joint', 'ee'))
    >>> spec.action_layout("ee")
    {'action_dim': 14, 'rotations': [3, 10], 'grippers': [6, 13], 'gripper_mode': 'continuous', 'gripper_low': 0.0, 'gripper_high': 1.0}
    >>> get_task("stack")
    Traceback (most recent call last):
    ...
    ValueError: unknown task 'stack'; valid tasks are ['insertion', 'transfer_cube'].
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from rts_torchrl.envs.scripted import (
    JointReplayDemonstrator,
    ScriptedEEPolicy,
    ScriptedInsertion,
    ScriptedTransferCube,
)
from rts_torchrl.envs.shifts import parse_shifts

__all__ = ["TaskSpec", "TASKS", "get_task", "register_task", "ACTION_MODES", "ALOHA_ACTION_LAYOUTS"]

#: the action modes of the ALOHA tasks: joint targets, or end-effector (mocap) poses
ACTION_MODES = ("joint", "ee")

#: Action layouts of the ALOHA action modes, as keyword arguments of
#: :class:`~rts_torchrl.modules.ActionLayout` (``ActionLayout(**layout)``). Both are 14-D,
#: left arm first. ``ee``: per arm the mocap position (3, euclidean), an axis-angle
#: orientation (3, starting at 3 and 10) and the gripper; ``joint``: per arm 6 joint
#: targets and the gripper. Grippers (6 and 13) are continuous openings in ``[0, 1]``.
ALOHA_ACTION_LAYOUTS: Mapping[str, Mapping[str, Any]] = MappingProxyType({
    "joint": MappingProxyType({"action_dim": 14, "rotations": (), "grippers": (6, 13),
                               "gripper_mode": "continuous", "gripper_low": 0.0,
                               "gripper_high": 1.0}),
    "ee": MappingProxyType({"action_dim": 14, "rotations": (3, 10), "grippers": (6, 13),
                            "gripper_mode": "continuous", "gripper_low": 0.0,
                            "gripper_high": 1.0}),
})

# Camera offsets of 0.1 (5 mm, 1 deg) and actuation biases of 1 cm already take the shipped
# transfer-cube policy to 0/30 (docs/policy.md), so the default deployment shift of each
# task is the object layout narrowed to a local region covering 30% of the training range
# per axis (fixed for a whole deployment).
_DEFAULT_LAYOUT_SHIFT = {"layout": 0.3}


def _frozen(mapping: Mapping) -> Mapping:
    return MappingProxyType(dict(mapping))


@dataclass(frozen=True)
class TaskSpec:
    """The facts of one task; ``__post_init__`` names any bad field.

    Args:
        name (str): the task's registry name.
        instruction (str): the language instruction of every episode.
        layout (mapping): ``{free joint: (low xyz, high xyz)}``, the box each object's
            reset position is sampled from (gym-aloha's ranges), in the order of
            ``("observation", "env_state")``.
        models (mapping): ``{action mode: MJCF file name}`` in gym-aloha's assets directory.
        task_classes (mapping): ``{action mode: "module:Class"}``, gym-aloha's task logic
            (imported only when an env is built, see :meth:`task_class`).
        demonstrator (type): the end-effector scripted demonstrator class; joint-space
            demonstrations replay its recorded joints (:meth:`make_demonstrator`).

    Keyword Args:
        default_shift (mapping, optional): ``{shift: magnitude}``, the deployment shift that
            ``shift="default"`` means. Defaults to ``{"layout": 0.3}``.
        num_stages (int, optional): the reward stage that means "task complete" (the
            env's ``stage`` runs ``0 .. num_stages``). Defaults to ``4``.
        action_layouts (mapping, optional): ``{action mode: ActionLayout keyword
            arguments}``. Defaults to :data:`ALOHA_ACTION_LAYOUTS`.
    """

    name: str
    instruction: str
    layout: Mapping[str, tuple[tuple[float, float, float], tuple[float, float, float]]]
    models: Mapping[str, str]
    task_classes: Mapping[str, str]
    demonstrator: type
    default_shift: Mapping[str, float] = field(default_factory=lambda: dict(_DEFAULT_LAYOUT_SHIFT))
    num_stages: int = 4
    action_layouts: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: ALOHA_ACTION_LAYOUTS)

    def __post_init__(self) -> None:
        owner = f"TaskSpec({self.name!r})"
        if not self.layout:
            raise ValueError(f"{owner}.layout must name at least one object joint, got {self.layout!r}.")
        for joint, box in self.layout.items():
            if len(box) != 2 or any(len(v) != 3 for v in box):
                raise ValueError(f"{owner}.layout[{joint!r}] must be (low xyz, high xyz), got {box!r}.")
        modes = set(self.task_classes)
        for name in ("models", "action_layouts"):
            if set(getattr(self, name)) != modes:
                raise ValueError(
                    f"{owner}.{name} must name the action modes of task_classes "
                    f"{sorted(modes)}, got {sorted(getattr(self, name))}."
                )
        for mode, path in self.task_classes.items():
            if ":" not in path:
                raise ValueError(f"{owner}.task_classes[{mode!r}] must be 'module:Class', got {path!r}.")
        if int(self.num_stages) < 1:
            raise ValueError(f"{owner}.num_stages must be >= 1, got {self.num_stages!r}.")
        if not (isinstance(self.demonstrator, type) and issubclass(self.demonstrator, ScriptedEEPolicy)):
            raise ValueError(f"{owner}.demonstrator must be a ScriptedEEPolicy subclass, got {self.demonstrator!r}.")
        parse_shifts(dict(self.default_shift))  # unknown shifts / magnitudes fail here
        layout = {j: (tuple(map(float, lo)), tuple(map(float, hi))) for j, (lo, hi) in self.layout.items()}
        object.__setattr__(self, "layout", _frozen(layout))
        object.__setattr__(self, "models", _frozen(self.models))
        object.__setattr__(self, "task_classes", _frozen(self.task_classes))
        object.__setattr__(self, "default_shift", _frozen(self.default_shift))
        object.__setattr__(self, "action_layouts",
                           _frozen({m: _frozen(v) for m, v in self.action_layouts.items()}))
        object.__setattr__(self, "num_stages", int(self.num_stages))

    @property
    def action_modes(self) -> tuple[str, ...]:
        """The action modes the task runs in."""
        return tuple(self.task_classes)

    @property
    def num_objects(self) -> int:
        """Objects placed at reset (each ``xyz + quat`` in ``("observation", "env_state")``)."""
        return len(self.layout)

    def check_action_mode(self, action_mode: str) -> str:
        """Returns ``action_mode`` or raises a ``ValueError`` listing the valid ones."""
        if action_mode not in self.task_classes:
            raise ValueError(
                f"task {self.name!r}: action_mode must be one of {list(self.action_modes)}, "
                f"got {action_mode!r}."
            )
        return action_mode

    def action_layout(self, action_mode: str) -> dict[str, Any]:
        """Keyword arguments of :class:`~rts_torchrl.modules.ActionLayout` for ``action_mode``
        (plain data: lists, numbers and strings).

        Examples:
            >>> get_task("insertion").action_layout("joint")["grippers"]
            [6, 13]
        """
        layout = self.action_layouts[self.check_action_mode(action_mode)]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in layout.items()}

    def task_class(self, action_mode: str) -> type:
        """gym-aloha's task class for ``action_mode`` (imports gym-aloha, headless GL first)."""
        from rts_torchrl.envs._mujoco import require_aloha

        require_aloha()
        module, _, name = self.task_classes[self.check_action_mode(action_mode)].partition(":")
        return getattr(importlib.import_module(module), name)

    def model_path(self, action_mode: str):
        """Path of the task's MJCF model for ``action_mode`` in gym-aloha's assets."""
        from rts_torchrl.envs._mujoco import require_aloha

        require_aloha()
        from gym_aloha.constants import ASSETS_DIR

        return ASSETS_DIR / self.models[self.check_action_mode(action_mode)]

    def make_demonstrator(self, action_mode: str, **env_kwargs):
        """The task's scripted :class:`~rts_torchrl.envs.scripted.Demonstrator` for ``action_mode``.

        ``"ee"``: :attr:`demonstrator` (the waypoint script, servoed); ``"joint"``: a
        :class:`~rts_torchrl.envs.scripted.JointReplayDemonstrator`, which runs that script
        in the EE env for each episode's seed and replays the joints it reached
        (``env_kwargs``, e.g. a layout ``shift``, reach that EE env).
        """
        if self.check_action_mode(action_mode) == "ee":
            return self.demonstrator()
        return JointReplayDemonstrator(self.name, env_kwargs)


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, *, overwrite: bool = False) -> TaskSpec:
    """Adds ``spec`` to :data:`TASKS` under ``spec.name`` (refuses to replace one unless
    ``overwrite``)."""
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task: expected a TaskSpec, got {type(spec).__name__}.")
    if spec.name in TASKS and not overwrite:
        raise ValueError(f"register_task: task {spec.name!r} is registered; pass overwrite=True to replace it.")
    TASKS[spec.name] = spec
    return spec


def get_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` registered as ``name``; a ``ValueError`` lists the valid tasks."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; valid tasks are {sorted(TASKS)}.") from None


register_task(TaskSpec(
    name="transfer_cube",
    instruction="pick up the red cube with the right arm and hand it over to the left arm",
    layout={"red_box_joint": ((0.0, 0.4, 0.05), (0.2, 0.6, 0.05))},
    models={"joint": "bimanual_viperx_transfer_cube.xml",
            "ee": "bimanual_viperx_end_effector_transfer_cube.xml"},
    task_classes={"joint": "gym_aloha.tasks.sim:TransferCubeTask",
                  "ee": "gym_aloha.tasks.sim_end_effector:TransferCubeEndEffectorTask"},
    demonstrator=ScriptedTransferCube,
))
register_task(TaskSpec(
    name="insertion",
    instruction="pick up the peg and the socket and insert the peg into the socket",
    layout={"red_peg_joint": ((0.1, 0.4, 0.05), (0.2, 0.6, 0.05)),
            "blue_socket_joint": ((-0.2, 0.4, 0.05), (-0.1, 0.6, 0.05))},
    models={"joint": "bimanual_viperx_insertion.xml",
            "ee": "bimanual_viperx_end_effector_insertion.xml"},
    task_classes={"joint": "gym_aloha.tasks.sim:InsertionTask",
                  "ee": "gym_aloha.tasks.sim_end_effector:InsertionEndEffectorTask"},
    demonstrator=ScriptedInsertion,
))
