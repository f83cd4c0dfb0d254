"""Scripted demonstrators for the ALOHA tasks, in end-effector and joint space.

An end-effector demonstrator (:class:`ScriptedTransferCube`, :class:`ScriptedInsertion`)
builds, at reset, a waypoint plan per arm from the object poses at
``("observation", "env_state")`` and plays it in ``AlohaBimanualEnv(task,
action_mode="ee")``: positions are interpolated linearly and orientations by slerp
between waypoints, one EE action per control step. A joint-space demonstration is the
joint trajectory such a rollout reaches (:func:`record_joint_trajectory`), replayed as
joint targets in ``action_mode="joint"`` with the same seed (:class:`JointReplay`).

Every demonstrator follows the :class:`Demonstrator` protocol: ``reset(td, seed=seed)`` on
the tensordict that ``env.reset()`` returns (``seed``: the seed the env was given with
``env.set_seed`` before that reset, needed by demonstrators that re-run the episode, such as
:class:`JointReplayDemonstrator`), then ``__call__(td) -> action`` on each observation, a
``[14]`` tensor (``[n, 14]`` when built with ``actions_per_step=n`` for an env with
``actions_per_step=n``). :func:`run_episode` runs one seeded episode with either kind;
:meth:`as_policy` (or :func:`as_policy`) wraps one for :meth:`~torchrl.envs.EnvBase.rollout`.
The registry (:mod:`rts_torchrl.envs.tasks`) names each task's demonstrator.

What the plans are built around (measured on gym-aloha's MJCF, mujoco 3.8):

* The mocap weld holds ``vx300s_*/gripper_link`` 0.135 m *behind* the mocap point along
  the gripper's pointing axis: the commanded position is the point between the fingers
  about 2 cm short of the fingertips. With orientation 0 both grippers point
  horizontally toward the centre line, jaws opening along y.
* The weld is soft, weakest in rotation, and the arm joints have large friction loss: an
  open-loop plan lags by centimetres and tens of degrees, and a sideways move is first
  taken up by twisting the wrist (forearm roll against wrist rotate) rather than by the
  waist. The EE demonstrators therefore (a) give orientations relative to each arm's
  heading toward its target, (b) close a servo on the arm poses reached (forward
  kinematics of ``("observation", "state")``), (c) dwell before every grasp and (d) for
  the insertion, steer the peg onto the socket's axis from the object poses observed
  during the episode.
* gym-aloha's ``initialize_robots`` puts the mocaps 0.134 m off the poses the start
  joints satisfy, which would jerk the arms on the first step; the plans start from the
  satisfied poses (:data:`LEFT_START`, :data:`RIGHT_START`).

Examples:
    >>> from rts_torchrl.envs import AlohaBimanualEnv
    >>> from rts_torchrl.envs.scripted import ScriptedTransferCube, run_episode
    >>> env = AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=())
    >>> result = run_episode(env, ScriptedTransferCube(), seed=0)
    >>> result.success, result.steps < 400
    (True, True)

    The joint trajectory of such a rollout, replayed in joint space with the same seed:

    >>> from rts_torchrl.envs.scripted import JointReplay, record_joint_trajectory
    >>> demo = record_joint_trajectory("transfer_cube", seed=0)
    >>> demo.actions.shape, demo.success
    (torch.Size([400, 14]), True)
    >>> joint_env = AlohaBimanualEnv("transfer_cube", action_mode="joint", cameras=())
    >>> run_episode(joint_env, JointReplay(demo), seed=0).success
    True

    With TorchRL's ``rollout`` (reset the demonstrator on the reset tensordict first):

    >>> _ = env.set_seed(0)
    >>> td = env.reset()
    >>> policy = ScriptedTransferCube()
    >>> policy.reset(td)
    >>> traj = env.rollout(400, policy.as_policy(), tensordict=td, auto_reset=False)
    >>> bool(traj["next", "success"][-1])
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDictBase

from rts_torchrl.functional.so3 import (
    quat_conj,
    quat_from_rotvec,
    quat_mul,
    quat_rotate,
    quat_slerp,
    quat_to_rotvec,
)

__all__ = [
    "Demonstrator",
    "as_policy",
    "Waypoint",
    "interpolate_waypoints",
    "ScriptedEEPolicy",
    "ScriptedTransferCube",
    "ScriptedInsertion",
    "JointTrajectory",
    "JointReplay",
    "JointReplayDemonstrator",
    "record_joint_trajectory",
    "EpisodeResult",
    "run_episode",
    "LEFT_START",
    "RIGHT_START",
]

# The mocap poses that the arms' start joints (gym_aloha's START_ARM_POSE) satisfy, by
# forward kinematics through the welds (tests check them); the grippers point 0.1 rad
# above horizontal. gym-aloha's initialize_robots puts the mocaps at the gripper links'
# positions instead, 0.134 m further out.
LEFT_START = np.array([-0.18295112, 0.5, 0.30665924])
RIGHT_START = np.array([0.18295112, 0.50000204, 0.30665924])
LEFT_START_ROT = np.array([0.0, -0.1, 0.0])
RIGHT_START_ROT = np.array([0.0, 0.1, 0.0])


# --------------------------------------------------------------------------- waypoints
@dataclass(frozen=True)
class Waypoint:
    """One arm's target at control step ``t``: position, orientation and gripper.

    ``rotvec`` is an axis-angle orientation (the EE action's convention), in the world
    frame or, interpolated with ``heading_arm`` (as the demonstrators' plans are),
    relative to the arm's heading; ``gripper`` is the normalised opening (0 closed ..
    1 open).
    """

    t: int
    xyz: Sequence[float]
    rotvec: Sequence[float] = (0.0, 0.0, 0.0)
    gripper: float = 1.0


def _f64(x) -> torch.Tensor:
    """float64 tensor view of numpy data (the demonstrators plan in float64)."""
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64)


def interpolate_waypoints(
    waypoints: Sequence[Waypoint], horizon: int, *, heading_arm: str | None = None
) -> np.ndarray:
    """Per-step EE actions ``[horizon, 7]`` (xyz, axis-angle, gripper) for one arm.

    Step ``k`` gets the pose at time ``k``: positions and gripper interpolated linearly,
    orientations by slerp, between the waypoints around ``k``; before the first and after
    the last waypoint the pose is held. With ``heading_arm`` (``"left"`` or ``"right"``)
    the waypoint orientations are taken relative to that arm's heading: each step's
    orientation is turned about the vertical to point from the arm's base toward that
    step's position (the yaw the arm's waist gives on its own).

    Examples:
        >>> wps = [Waypoint(0, (0, 0, 0), gripper=0.0), Waypoint(10, (1, 0, 0), (0, 0, 1.0), 1.0)]
        >>> a = interpolate_waypoints(wps, 12)
        >>> a.shape, a[5].round(2).tolist()
        ((12, 7), [0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5])
        >>> a[11].tolist() == a[10].tolist()
        True
    """
    wps = sorted(waypoints, key=lambda w: w.t)
    if not wps:
        raise ValueError("interpolate_waypoints: need at least one waypoint.")
    times = [w.t for w in wps]
    if len(set(times)) != len(times):
        raise ValueError(f"interpolate_waypoints: duplicate waypoint times {times}.")
    xyz = np.array([np.asarray(w.xyz, float) for w in wps])  # [W, 3]
    grip = np.array([float(w.gripper) for w in wps])
    quats = quat_from_rotvec(_f64([np.asarray(w.rotvec, float) for w in wps]))  # [W, 4]
    steps = np.arange(horizon)
    # j: the last waypoint at or before step k; held before the first and after the last
    j = np.clip(np.searchsorted(times, steps, side="right") - 1, 0, len(wps) - 1)
    hold = (steps <= times[0]) | (j + 1 == len(wps))
    nxt = np.minimum(j + 1, len(wps) - 1)
    span = np.maximum(np.asarray(times)[nxt] - np.asarray(times)[j], 1)
    u = np.where(hold, 0.0, (steps - np.asarray(times)[j]) / span)
    pos = np.where(hold[:, None], xyz[j], (1 - u)[:, None] * xyz[j] + u[:, None] * xyz[nxt])
    quat = torch.where(torch.as_tensor(hold)[:, None], quats[j],
                       quat_slerp(quats[j], quats[nxt], torch.as_tensor(u)))
    if heading_arm is not None:
        yaw = np.deg2rad(_heading(heading_arm, pos))  # [horizon]
        turn = quat_from_rotvec(_f64(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1)))
        quat = quat_mul(turn, quat)
    out = np.empty((horizon, 7))
    out[:, :3] = pos
    out[:, 3:6] = quat_to_rotvec(quat).numpy()
    out[:, 6] = np.where(hold, grip[j], (1 - u) * grip[j] + u * grip[nxt])
    return out


_BASE_XY = {"left": np.array([-0.469, 0.5]), "right": np.array([0.469, 0.5])}


def _orientation(arm: str, pitch: float = 0.0, yaw: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Axis-angle orientation of ``arm``'s gripper, from angles in degrees.

    ``pitch`` points the fingers that far below horizontal, ``yaw`` turns the pointing
    direction about the vertical (counter-clockwise seen from above) and ``roll`` turns
    the gripper about its own pointing axis (jaws opening along y at 0).
    """
    sign = 1.0 if arm == "left" else -1.0  # the right gripper points along -x at rest
    about = quat_from_rotvec(_f64([[0.0, 0.0, yaw], [0.0, sign * pitch, 0.0], [sign * roll, 0.0, 0.0]])
                             * (np.pi / 180.0))
    q = quat_mul(quat_mul(about[0], about[1]), about[2])
    return quat_to_rotvec(q).numpy()


def _heading(arm: str, xy):
    """Yaw (degrees) that points ``arm``'s gripper from its base toward ``xy`` (``[..., >= 2]``;
    a float for one point)."""
    xy = np.asarray(xy, float)
    d = xy[..., :2] - _BASE_XY[arm]
    if arm == "right":
        d = -d
    yaw = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    return float(yaw) if yaw.ndim == 0 else yaw


# ------------------------------------------------------------------------ policies
@runtime_checkable
class Demonstrator(Protocol):
    """The one demonstrator protocol of the package (scripted ALOHA and Fetch policies,
    joint replays, scripted failures).

    ``reset(tensordict, seed=None)`` starts an episode on the tensordict ``env.reset()``
    returned; ``seed`` is the seed given to ``env.set_seed`` before that reset (demonstrators
    that re-run or perturb the episode from its seed need it, the others ignore it). Then
    ``demonstrator(tensordict)`` returns the action for that observation (a tensor; it
    writes nothing). :func:`as_policy` turns a demonstrator into a TorchRL ``td -> td`` policy.
    """

    def reset(self, tensordict: TensorDictBase, *, seed: int | None = None) -> None: ...

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor: ...


_Policy = Demonstrator  # the name run_episode's annotation uses


class _DemonstratorPolicy:
    """A :class:`Demonstrator` as a TorchRL policy: writes ``demonstrator(td)`` to ``"action"``."""

    def __init__(self, demonstrator: Demonstrator, action_key: Any = "action") -> None:
        self.demonstrator = demonstrator
        self.action_key = action_key

    def reset(self, tensordict: TensorDictBase, *, seed: int | None = None) -> None:
        self.demonstrator.reset(tensordict, seed=seed)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.action_key, self.demonstrator(tensordict))


def as_policy(demonstrator: Demonstrator, *, action_key: Any = "action"):
    """Wraps a :class:`Demonstrator` into a ``td -> td`` callable for ``env.rollout(policy=...)``
    (it forwards ``reset(td, seed=...)``; call it on the reset tensordict first).

    Raises:
        TypeError: ``demonstrator`` does not follow the :class:`Demonstrator` protocol.
    """
    if isinstance(demonstrator, _DemonstratorPolicy):
        return demonstrator
    if not isinstance(demonstrator, Demonstrator):
        raise TypeError(
            f"as_policy: {type(demonstrator).__name__} is not a Demonstrator; it needs "
            "reset(td, seed=None) and __call__(td) -> action."
        )
    return _DemonstratorPolicy(demonstrator, action_key)


class _OpenLoop:
    """Plays a precomputed ``[T, 14]`` action sequence, ``actions_per_step`` rows a call."""

    def __init__(self, actions_per_step: int = 1) -> None:
        if actions_per_step < 1:
            raise ValueError(f"actions_per_step must be >= 1, got {actions_per_step}.")
        self.actions_per_step = int(actions_per_step)
        self._actions: torch.Tensor | None = None
        self._cursor = 0

    def _start(self, actions: torch.Tensor) -> None:
        self._actions = actions
        self._cursor = 0

    def __call__(self, td: TensorDictBase | None = None) -> torch.Tensor:
        """The next action, ``[14]`` (``[actions_per_step, 14]`` if that is > 1)."""
        if self._actions is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(td) at the start of each episode.")
        n, last = self.actions_per_step, len(self._actions) - 1
        rows = torch.arange(self._cursor, self._cursor + n).clamp_(max=last)
        self._cursor += n
        out = self._actions[rows]
        return out[0] if n == 1 else out

    def as_policy(self):
        """A ``td -> td`` callable that writes ``self(td)`` to ``"action"`` (for
        ``env.rollout``; call :meth:`reset` on the reset tensordict first)."""
        return as_policy(self)


class _ArmKinematics:
    """Forward kinematics of both arms on gym-aloha's EE model (no physics stepped).

    :meth:`mocap_pose` returns, for a 14-D joint state, the mocap poses that the welds
    would hold exactly: the gripper links' poses moved back through the welds' relative
    poses (read from the compiled model).
    """

    _shared: _ArmKinematics | None = None

    def __init__(self) -> None:
        from rts_torchrl.envs._mujoco import require_aloha

        require_aloha()  # MuJoCo picks its GL backend when first imported
        import mujoco
        from gym_aloha.constants import ASSETS_DIR

        self._mj = mujoco
        path = ASSETS_DIR / "bimanual_viperx_end_effector_transfer_cube.xml"
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._grippers = [m.body(f"vx300s_{arm}/gripper_link").id for arm in ("left", "right")]
        self._arm_qpos = [
            [m.jnt_qposadr[m.joint(f"vx300s_{arm}/{j}").id] for j in _ARM_JOINTS]
            for arm in ("left", "right")
        ]
        rel = [int(np.flatnonzero(m.eq_obj2id == body)[0]) for body in self._grippers]
        self._rel_pos = _f64(m.eq_data[rel, 3:6])  # [2, 3]
        self._rel_quat_conj = quat_conj(_f64(m.eq_data[rel, 6:10]))  # [2, 4]

    @classmethod
    def shared(cls) -> _ArmKinematics:
        if cls._shared is None:
            cls._shared = cls()
        return cls._shared

    def mocap_pose(self, state: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(pos, quat), (pos, quat)]`` (left, right) for the 14-D joint ``state``."""
        d = self.data
        d.qpos[self._arm_qpos[0]] = state[0:6]
        d.qpos[self._arm_qpos[1]] = state[7:13]
        self._mj.mj_kinematics(self.model, d)
        q_m = quat_mul(_f64(d.xquat[self._grippers]), self._rel_quat_conj)  # [2, 4]
        p_m = _f64(d.xpos[self._grippers]) - quat_rotate(q_m, self._rel_pos)
        return [(p_m[arm].numpy(), q_m[arm].numpy()) for arm in range(2)]


_ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` (``[..., d]``) scaled down to norm ``limit`` where it is longer."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, limit / np.maximum(n, 1e-300))


class ScriptedEEPolicy(_OpenLoop):
    """Base class of the end-effector demonstrators: a waypoint plan, tracked by a servo.

    Subclasses implement :meth:`plan` (object poses -> left and right waypoints); the plan
    is fixed at :meth:`reset`. Each call measures the poses the arms reached (forward
    kinematics of ``("observation", "state")``) and commands the planned pose shifted
    beyond it by ``gain`` times the position error and ``rot_gain`` times the
    orientation error, at most ``max_correction`` (with ``actions_per_step=n``, one
    measurement serves the ``n`` rows of a call and the gains are divided by ``n``).
    ``gain=rot_gain=0`` plays the plan open loop (about a third of the transfer-cube and
    40% of the insertion seeds then fail, against at most 1% with the servo).

    Args:
        actions_per_step (int, optional): control steps per call (the env's
            ``actions_per_step``); the correction measured at a call applies to all of
            its rows. Defaults to ``1``.
        horizon (int, optional): length of the precomputed action sequence; calls past it
            repeat the last action. Defaults to ``400``.

    Keyword Args:
        gain (float, optional): position servo gain. Defaults to ``2``.
        rot_gain (float, optional): orientation servo gain. Defaults to ``1``.
        max_correction (tuple, optional): largest position (m) and orientation (rad)
            correction. Defaults to ``(0.15, 1.0)``.
    """

    task: ClassVar[str]
    #: whether waypoint orientations are relative to each arm's heading toward its target
    #: (one flag for both arms, or ``(left, right)``)
    radial: ClassVar[bool | tuple[bool, bool]] = True
    default_gain: ClassVar[float] = 2.0
    default_rot_gain: ClassVar[float] = 1.0

    def __init__(
        self,
        actions_per_step: int = 1,
        horizon: int = 400,
        *,
        gain: float | None = None,
        rot_gain: float | None = None,
        max_correction: tuple[float, float] = (0.15, 1.0),
    ) -> None:
        super().__init__(actions_per_step)
        self.horizon = int(horizon)
        self.gain = float(self.default_gain if gain is None else gain)
        self.rot_gain = float(self.default_rot_gain if rot_gain is None else rot_gain)
        self.max_correction = (float(max_correction[0]), float(max_correction[1]))
        self.waypoints: tuple[list[Waypoint], list[Waypoint]] | None = None
        self._kin = _ArmKinematics.shared() if max(self.gain, self.rot_gain) > 0 else None

    @classmethod
    def plan(cls, env_state) -> tuple[list[Waypoint], list[Waypoint]]:
        """Left-arm and right-arm waypoints for the object poses ``env_state``."""
        raise NotImplementedError

    @classmethod
    def _radial(cls, arm: int) -> bool:
        return bool(cls.radial[arm] if isinstance(cls.radial, tuple) else cls.radial)

    @classmethod
    def actions(cls, env_state, horizon: int = 400) -> torch.Tensor:
        """The plan for ``env_state`` as a ``[horizon, 14]`` float32 EE action sequence."""
        left, right = cls.plan(env_state)
        seq = np.concatenate(
            [
                interpolate_waypoints(left, horizon, heading_arm="left" if cls._radial(0) else None),
                interpolate_waypoints(right, horizon, heading_arm="right" if cls._radial(1) else None),
            ],
            axis=1,
        )
        return torch.as_tensor(seq, dtype=torch.float32)

    def reset(self, td: TensorDictBase, *, seed: int | None = None) -> None:
        """Plans the episode from ``td["observation", "env_state"]`` (a reset tensordict;
        ``seed`` is not needed)."""
        env_state = td.get(("observation", "env_state")).detach().cpu().double().numpy()
        self.waypoints = self.plan(env_state)
        self._start(self.actions(env_state, self.horizon))

    def _steer(self, step: int, rows: np.ndarray, td: TensorDictBase) -> None:
        """Hook: shift the planned rows (``[n, 14]``, in place) from the observation."""

    def __call__(self, td: TensorDictBase | None = None) -> torch.Tensor:
        """The next EE action for observation ``td`` (``None``: the plan, uncorrected)."""
        step = self._cursor
        out = super().__call__(td)
        if td is None:
            return out
        rows = out.reshape(-1, 14).double().numpy().copy()
        self._steer(step, rows, td)
        if self._kin is not None:
            self._servo(rows, td.get(("observation", "state")).detach().cpu().double().numpy())
        return torch.as_tensor(rows, dtype=torch.float32).reshape(out.shape)

    def _servo(self, rows: np.ndarray, state: np.ndarray) -> None:
        # Both arms at once: [2, ...] per quantity, left first.
        target = rows[0].reshape(2, 7)
        max_pos, max_rot = self.max_correction
        # One measurement per call: spread over a chunk of n steps, the gain is cut by n.
        gain, rot_gain = self.gain / len(rows), self.rot_gain / len(rows)
        reached = self._kin.mocap_pose(state)
        pos = np.stack([p for p, _ in reached])
        quat = _f64(np.stack([q for _, q in reached]))
        t_pos = target[:, :3].copy()
        # Aim the orientation from where the arm is, not where it should be: a lagging
        # waist then asks for no yaw, which the wrist would give by twisting.
        yaw = [np.deg2rad(_heading(name, pos[arm]) - _heading(name, t_pos[arm])) if self._radial(arm) else 0.0
               for arm, name in enumerate(("left", "right"))]
        turn = quat_from_rotvec(_f64([[0.0, 0.0, y] for y in yaw]))
        t_quat = quat_mul(turn, quat_from_rotvec(_f64(target[:, 3:6])))
        e_rot = quat_to_rotvec(quat_mul(t_quat, quat_conj(quat))).numpy()
        dp = _clip_norm(gain * (t_pos - pos), max_pos)
        dq = quat_mul(quat_from_rotvec(_f64(_clip_norm(rot_gain * e_rot, max_rot))), turn)
        arms = rows.reshape(len(rows), 2, 7)  # a view: rows change in place
        arms[..., :3] += dp
        arms[..., 3:6] = quat_to_rotvec(quat_mul(dq, quat_from_rotvec(_f64(arms[..., 3:6])))).numpy()


def _object(env_state, index: int) -> np.ndarray:
    state = np.asarray(env_state, float).reshape(-1)
    return state[7 * index : 7 * index + 3].copy()


class ScriptedTransferCube(ScriptedEEPolicy):
    """Cube handover (``env_state``: the cube's ``xyz + quat``).

    The right arm tilts its fingers 60 degrees down over the cube's row, hovers above the
    cube, goes down, closes and carries the cube to a meeting point on the centre line;
    the left arm, rolled 90 degrees (jaws opening vertically), comes to the meeting point
    from its side and closes on the cube (stage 4 as its finger touches the lifted
    cube, about step 220); then the right arm opens and backs off. Distances in metres,
    times in control steps; positions are mocap points (between the fingers).
    """

    task = "transfer_cube"
    meet = (0.0, 0.5, 0.25)  # the right tool's point at the handover
    cube_half = 0.02
    pick_pitch = 60.0
    t_pitch = 25  # the right gripper is tilted down by then, over the cube's row...
    pitch_at = (0.16, 0.5, 0.25)  # ... here, y replaced by the cube's y
    above = 0.08  # hover height above the cube's centre
    grasp_dz = 0.01
    left_dz = -0.02  # the left tool's offset from the meeting point
    left_reach = -0.02
    # right: above, hover until, down, closing starts, closed, lifted, at the meeting
    # point; left: near, at, closed; right open; end.
    times = (60, 90, 120, 135, 155, 200, 220, 200, 245, 265, 285, 330)

    @classmethod
    def plan(cls, env_state) -> tuple[list[Waypoint], list[Waypoint]]:
        cube = _object(env_state, 0)
        cube[2] = cls.cube_half  # the reset pose is in the air; the cube settles on the table
        meet = np.asarray(cls.meet, float)
        pick = carry = _orientation("right", cls.pick_pitch)
        side = _orientation("left", roll=90)
        (t_above, t_hover, t_down, t_close, t_closed, t_lift, t_meet,
         l_near, l_at, l_closed, r_open, end) = cls.times
        grasp = cube + [0.0, 0.0, cls.grasp_dz]
        above = cube + [0.0, 0.0, cls.above]
        pitch_at = np.array([cls.pitch_at[0], cube[1], cls.pitch_at[2]])
        left_at = meet + [cls.left_reach, 0.0, cls.left_dz]
        right = [
            Waypoint(0, RIGHT_START, RIGHT_START_ROT, 0.0),
            Waypoint(cls.t_pitch, pitch_at, pick, 0.5),
            Waypoint(t_above, above, pick, 1.0),
            Waypoint(t_hover, above, pick, 1.0),
            Waypoint(t_down, grasp, pick, 1.0),
            Waypoint(t_close, grasp, pick, 1.0),
            Waypoint(t_closed, grasp, pick, 0.0),
            Waypoint(t_lift, meet + [0.05, 0.0, 0.0], carry, 0.0),
            Waypoint(t_meet, meet, carry, 0.0),
            Waypoint(r_open - 20, meet, carry, 0.0),
            Waypoint(r_open, meet, carry, 1.0),
            Waypoint(end, meet + [0.12, 0.0, 0.0], carry, 1.0),
        ]
        left = [
            Waypoint(0, LEFT_START, LEFT_START_ROT, 0.0),
            Waypoint(l_near, left_at + [-0.08, 0.0, 0.0], side, 1.0),
            Waypoint(l_at, left_at, side, 1.0),
            Waypoint(l_closed, left_at, side, 0.0),
            Waypoint(end, left_at + [-0.08, 0.0, 0.0], side, 0.0),
        ]
        return left, right


class ScriptedInsertion(ScriptedEEPolicy):
    """Peg insertion (``env_state``: peg then socket, ``xyz + quat`` each).

    Mirrored plans: each arm tilts its fingers 60 degrees down over its object's row
    (left: socket, right: peg), hovers, goes down, closes, lifts and brings its object
    to face the other across the centre line, waits there for the wrists to settle
    (the objects tilt with any orientation lag), then both push toward the centre
    until the peg meets the pin (stage 4, about step 330). From the facing pose on, the
    right arm's targets are shifted to keep the peg's leading end on the socket's axis
    (object poses from ``("observation", "env_state")``, ``align_rate`` of the offset
    per step), which absorbs grasp offsets and tracking errors.
    """

    task = "insertion"
    meet = (0.0, 0.5, 0.15)
    peg_half = 0.01
    socket_centre = 0.022
    pick_pitch = (60.0, 60.0)  # left, right
    t_pitch = 25  # tilted down by then, over the object's row
    above = 0.08
    grasp_dz = (0.0, 0.005)  # tool height above the centre: left (socket), right (peg)
    apart = 0.10  # each tool's distance from the meeting point before insertion
    inserted = 0.04  # ... and at the end (contact at about 0.05)
    peg_length = 0.12
    socket_length = 0.12
    align_rate = 0.05
    max_align = 0.04
    # above, hover until, down, closing starts, closed, lifted, facing, pushing starts,
    # pushed
    times = (60, 80, 105, 125, 140, 175, 230, 290, 350)

    @classmethod
    def _arm(cls, arm: str, obj: np.ndarray, dz: float, sign: float) -> list[Waypoint]:
        start, start_rot = (LEFT_START, LEFT_START_ROT) if arm == "left" else (RIGHT_START, RIGHT_START_ROT)
        pick = carry = _orientation(arm, cls.pick_pitch[0 if arm == "left" else 1])
        t_above, t_hover, t_down, t_close, t_closed, t_lift, t_face, t_push, t_in = cls.times
        meet = np.asarray(cls.meet, float)
        grasp = obj + [0.0, 0.0, dz]
        above = obj + [0.0, 0.0, cls.above]
        pitch_at = np.array([0.16 * sign, obj[1], 0.25])
        return [
            Waypoint(0, start, start_rot, 0.0),
            Waypoint(cls.t_pitch, pitch_at, carry, 0.5),
            Waypoint(t_above, above, pick, 1.0),
            Waypoint(t_hover, above, pick, 1.0),
            Waypoint(t_down, grasp, pick, 1.0),
            Waypoint(t_close, grasp, pick, 1.0),
            Waypoint(t_closed, grasp, pick, 0.0),
            Waypoint(t_lift, grasp + [0.0, 0.0, cls.above], carry, 0.0),
            Waypoint(t_face, meet + [sign * cls.apart, 0.0, dz], carry, 0.0),
            Waypoint(t_push, meet + [sign * cls.apart, 0.0, dz], carry, 0.0),
            Waypoint(t_in, meet + [sign * cls.inserted, 0.0, dz], carry, 0.0),
        ]

    def reset(self, td: TensorDictBase, *, seed: int | None = None) -> None:
        super().reset(td, seed=seed)
        self._align = np.zeros(3)

    def _steer(self, step: int, rows: np.ndarray, td: TensorDictBase) -> None:
        # The peg's offset across the socket's axis is integrated into a shift of the
        # right arm's targets, frozen once the peg's end is inside the socket.
        if step < self.times[6] or self.align_rate <= 0:
            return
        state = td.get(("observation", "env_state")).detach().cpu().double()
        q_peg = state[3:7] / state[3:7].norm()
        q_socket = state[10:14] / state[10:14].norm()
        # The peg's two ends, then the one nearer the socket, in the socket's frame.
        half = _f64([[-self.peg_length / 2, 0.0, 0.0], [self.peg_length / 2, 0.0, 0.0]])
        ends = state[0:3] + quat_rotate(q_peg.expand(2, 4), half)
        ends = quat_rotate(quat_conj(q_socket).expand(2, 4), ends - state[7:10]).numpy()
        tip = min(ends, key=lambda e: abs(e[0]))
        if abs(tip[0]) < self.socket_length / 2:  # inside the socket: leave it to contact
            rows[:, 7:10] += self._align
            return
        offset = np.array([0.0, tip[1], tip[2]])
        step_back = self.align_rate * quat_rotate(q_socket, _f64(offset)).numpy()  # per call
        self._align = _clip_norm(self._align - step_back, self.max_align)
        rows[:, 7:10] += self._align

    @classmethod
    def plan(cls, env_state) -> tuple[list[Waypoint], list[Waypoint]]:
        peg, socket = _object(env_state, 0), _object(env_state, 1)
        peg[2], socket[2] = cls.peg_half, cls.socket_centre  # resting heights
        # Each tool meets at its grasp offset above the centre line: the axes line up.
        left = cls._arm("left", socket, cls.grasp_dz[0], -1.0)
        right = cls._arm("right", peg, cls.grasp_dz[1], 1.0)
        return left, right


# ---------------------------------------------------------------------- episodes
@dataclass
class EpisodeResult:
    """Outcome of :func:`run_episode`.

    ``steps``: control steps until success (or all steps taken); ``states``: the 14-D
    ``("observation", "state")`` after every control step of the episode's TorchRL steps
    (``[steps_taken, 14]``; with ``actions_per_step > 1``, one row per TorchRL step);
    ``actions``: the actions sent (one row per TorchRL step).
    """

    success: bool
    steps: int
    stage: int
    env_state: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor


def run_episode(env, policy: _Policy, *, seed: int | None = None) -> EpisodeResult:
    """Runs one episode of ``policy`` in ``env`` (seeded with ``env.set_seed(seed)`` first).

    The episode runs through the package's one episode loop,
    :func:`~rts_torchrl.envs.run_episodes` (a TorchRL Collector), with the demonstrator as a
    :class:`~rts_torchrl.envs.DemonstratorActor`. It ends when the env says done (success
    with ``terminate_on_success`` or ``max_steps``). Steps to success count control steps.
    """
    from rts_torchrl.envs.runner import DemonstratorActor, run_episodes

    keep = ["action", ("observation", "env_state"), ("next", "observation", "state"),
            ("next", "success"), ("next", "executed_actions")]
    run = run_episodes(env, DemonstratorActor(policy, seed=seed), episodes_per_env=1, seed=seed,
                       num_stages=env.num_stages, keep=keep)
    (rec,), (steps,) = run.records, run.rollouts
    n = getattr(env, "actions_per_step", 1)
    executed = steps.get(("next", "executed_actions"), None)
    counts = (torch.full((steps.shape[0],), n) if executed is None
              else executed.reshape(steps.shape[0]))
    done_at = counts.cumsum(0)
    success = steps.get(("next", "success")).reshape(-1)
    first = success.nonzero()
    return EpisodeResult(
        success=bool(first.numel()),
        steps=int(done_at[first[0, 0]]) if first.numel() else rec.control_steps,
        stage=rec.max_stage,
        env_state=steps.get(("observation", "env_state"))[0].clone(),
        states=steps.get(("next", "observation", "state")),
        actions=steps.get("action"),
    )


# ------------------------------------------------------------- joint demonstrations
@dataclass
class JointTrajectory:
    """A joint-space demonstration recorded from an EE rollout.

    ``actions[t]`` (``[T, 14]``): the joint positions reached after EE control step ``t``
    (``("observation", "state")``), with the gripper entries replaced by the normalised
    gripper commanded at that step: the joint targets for step ``t`` of a replay.
    ``ee_actions``: the EE actions sent; ``env_state``: the object poses at reset (a
    replay checks it starts from the same layout); ``success``/``steps``: the EE run's
    outcome and control steps to success.
    """

    task: str
    seed: int
    actions: torch.Tensor
    ee_actions: torch.Tensor
    env_state: torch.Tensor
    success: bool
    steps: int


def record_joint_trajectory(
    task: str,
    seed: int,
    *,
    policy: ScriptedEEPolicy | None = None,
    max_steps: int = 400,
    **env_kwargs,
) -> JointTrajectory:
    """Runs the EE demonstrator of ``task`` on ``seed`` and records its joint trajectory.

    The EE env is seeded with ``env.set_seed(seed)`` before its reset, as a replay must be.
    The rollout takes all ``max_steps`` control steps, one per env step
    (``terminate_on_success=False``, ``actions_per_step=1``), so that a replay reaching
    stage 4 a little later than the EE run still has targets. ``policy`` defaults to the
    task's registered demonstrator (``get_task(task).demonstrator()``); ``env_kwargs`` go to
    :class:`AlohaBimanualEnv` (``cameras=()`` unless given).
    """
    from rts_torchrl.envs.aloha import AlohaBimanualEnv
    from rts_torchrl.envs.tasks import get_task

    policy = policy if policy is not None else get_task(task).demonstrator()
    if policy.actions_per_step != 1:
        raise ValueError("record_joint_trajectory: the policy must take one control step a call.")
    env_kwargs.setdefault("cameras", ())
    env = AlohaBimanualEnv(
        task, action_mode="ee", max_steps=max_steps, terminate_on_success=False, **env_kwargs
    )
    try:
        env.set_seed(int(seed))
        td = env.reset()
        policy.reset(td)
        env_state = td.get(("observation", "env_state")).clone()
        joints, ee_actions = [], []
        success_step = None
        for step in range(1, max_steps + 1):
            action = policy(td)
            td.set("action", action)
            td = env.step(td).get("next")
            qpos = td.get(("observation", "state")).clone()
            qpos[6], qpos[13] = action[6], action[13]
            joints.append(qpos)
            ee_actions.append(action.clone())
            if success_step is None and bool(td.get("success").item()):
                success_step = step
    finally:
        env.close()
    return JointTrajectory(
        task=task,
        seed=int(seed),
        actions=torch.stack(joints),
        ee_actions=torch.stack(ee_actions),
        env_state=env_state,
        success=success_step is not None,
        steps=success_step if success_step is not None else max_steps,
    )


class JointReplay(_OpenLoop):
    """Replays a :class:`JointTrajectory` as joint targets in ``action_mode="joint"``.

    Run it on an env seeded like the recording (``env.set_seed(trajectory.seed)`` before
    ``reset``); :meth:`reset` raises a ``ValueError`` if the object layout differs
    (``check_layout=False`` skips the check). The joints' position actuators stop short
    of their targets by up to their friction loss over their gain (several centiradians at
    the shoulder and elbow); with ``gain > 0`` each call adds ``gain`` times the arm
    joints' remaining error to the targets (grippers are left as recorded; with
    ``actions_per_step=n`` the gain is divided by ``n``). ``gain=0`` is the plain replay.

    Args:
        trajectory (JointTrajectory): the demonstration.
        actions_per_step (int, optional): control steps per call. Defaults to ``1``.

    Keyword Args:
        gain (float, optional): joint servo gain. Defaults to ``1``.
        check_layout (bool, optional): check the layout at reset. Defaults to ``True``.
    """

    def __init__(
        self,
        trajectory: JointTrajectory,
        actions_per_step: int = 1,
        *,
        gain: float = 1.0,
        check_layout: bool = True,
    ) -> None:
        super().__init__(actions_per_step)
        self.trajectory = trajectory
        self.gain = float(gain)
        self.check_layout = check_layout

    def reset(self, td: TensorDictBase, *, seed: int | None = None) -> None:
        """Starts the replay; ``td`` is the tensordict ``env.reset()`` returned (``seed`` is
        not needed: the layout check compares the object poses)."""
        if self.check_layout:
            env_state = td.get(("observation", "env_state")).detach().cpu()
            if not torch.allclose(env_state, self.trajectory.env_state.cpu(), atol=1e-5):
                raise ValueError(
                    "JointReplay: the env's object layout differs from the recording's "
                    f"(seed {self.trajectory.seed}); seed the env with env.set_seed(seed) "
                    "before reset."
                )
        self._start(self.trajectory.actions)

    def __call__(self, td: TensorDictBase | None = None) -> torch.Tensor:
        out = super().__call__(td)
        if self.gain <= 0 or td is None:
            return out
        state = td.get(("observation", "state")).detach().cpu().to(out.dtype)
        rows = out.reshape(-1, 14).clone()
        err = rows[0] - state
        err[[6, 13]] = 0.0  # grippers: commanded openings, not positions to reach
        rows += (self.gain / len(rows)) * err
        return rows.reshape(out.shape)


class JointReplayDemonstrator:
    """The joint-space demonstrator of a task: for each episode, runs the task's EE script on
    the episode's seed (:func:`record_joint_trajectory`) and replays the joints it reached
    (:class:`JointReplay`).

    ``reset(td, seed=seed)`` needs the seed the joint env was given before its reset (the EE
    recording is seeded the same way, so both start from the same layout).

    Args:
        task (str): a registered task.
        env_kwargs (dict, optional): extra :class:`AlohaBimanualEnv` arguments of the EE
            recording env (e.g. a layout ``shift``, ``max_steps``).

    Keyword Args:
        actions_per_step (int, optional): control steps per call. Defaults to ``1``.
        gain (float, optional): :class:`JointReplay`'s joint servo gain. Defaults to ``1``.
    """

    def __init__(self, task: str, env_kwargs: dict | None = None, *, actions_per_step: int = 1,
                 gain: float = 1.0) -> None:
        self.task = task
        self.env_kwargs = dict(env_kwargs or {})
        self.actions_per_step = int(actions_per_step)
        self.gain = float(gain)
        self.replay: JointReplay | None = None

    def reset(self, td: TensorDictBase, *, seed: int | None = None) -> None:
        if seed is None:
            raise ValueError(
                "JointReplayDemonstrator: reset(td, seed=seed) needs the episode's seed (the one "
                "given to env.set_seed before the reset): the joint trajectory is recorded by "
                "running the EE demonstrator on that seed."
            )
        trajectory = record_joint_trajectory(self.task, int(seed), **self.env_kwargs)
        self.replay = JointReplay(trajectory, self.actions_per_step, gain=self.gain)
        self.replay.reset(td)

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        if self.replay is None:
            raise RuntimeError("JointReplayDemonstrator: call reset(td, seed=seed) at the start of each episode.")
        return self.replay(td)
