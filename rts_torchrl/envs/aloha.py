"""Bimanual ALOHA tasks as TorchRL environments, on gym-aloha's MJCF models and task logic.

The stock gym-aloha env renders three 480x640 frames on every step. This one drives the
same dm_control physics and gym-aloha task classes directly: it renders only the requested
cameras, at a low resolution, with shadows and reflections off, and only when an
observation is returned. With ``actions_per_step = n`` one TorchRL step executes ``n``
control steps (a chunk slice, like TorchRL's ``MultiAction``) and renders once; a video camera
(``video_camera``) is rendered after every control step, in the episodes asked for only.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from rts_torchrl.envs._mujoco import require_aloha
from rts_torchrl.envs.shifts import DeploymentShift, parse_shifts, resolve_shift
from rts_torchrl.envs.tasks import TASKS, get_task
from rts_torchrl.functional.so3 import quat_from_rotvec, quat_mul

__all__ = ["AlohaBimanualEnv", "TASKS", "CAMERAS", "INSTRUCTIONS", "control_hz"]

CAMERAS = ("top", "left_wrist", "right_wrist", "angle", "front_close")
#: ``{task: instruction}``, a view of the registry (:mod:`rts_torchrl.envs.tasks`)
INSTRUCTIONS = {name: spec.instruction for name, spec in TASKS.items()}
# End-effector action bounds of one arm (xyz, axis-angle, gripper): the robot's reach.
_EE_LOW = np.array([-0.6, 0.0, 0.0, -np.pi, -np.pi, -np.pi, 0.0], dtype=np.float32)
_EE_HIGH = np.array([0.6, 1.0, 0.7, np.pi, np.pi, np.pi, 1.0], dtype=np.float32)


def control_hz() -> float:
    """ALOHA's control rate in control steps per second, ``1 / gym_aloha.constants.DT``
    (the frame rate of control-rate videos).

    Examples:
        >>> control_hz()
        50.0
    """
    require_aloha()
    from gym_aloha.constants import DT

    return 1.0 / DT


class AlohaBimanualEnv(EnvBase):
    """ALOHA bimanual transfer-cube / peg-insertion task as a TorchRL env.

    Observations follow TorchRL's VLA schema: ``("observation", "image", <camera>)``
    uint8 ``[3, H, W]`` per requested camera, ``("observation", "state")`` the 14 joint
    positions (6 joints + normalised gripper per arm), ``"language_instruction"``, plus
    ``success`` (bool), ``stage`` (the task's reward, bounded ``0 .. num_stages``; 4 for
    both ALOHA tasks), ``executed_actions`` (control
    actions applied by the last step: fewer than ``actions_per_step`` when the episode ended
    inside the step, ``0`` after a reset) and, for scripted
    demonstrators, ``("observation", "env_state")`` (object poses). The reward is the stage.

    With ``video_camera``, ``"video_frames"`` holds uint8 ``[n, 3, H, W]`` frames of that
    camera at the control rate (``n = actions_per_step``): after a step, the frame after each
    executed control action (the first ``executed_actions`` of them; the rest repeat the last
    one); after a reset, the initial frame ``n`` times. Only episodes in ``video_episodes``
    (ordinals since the last :meth:`set_seed`, the pairing index of
    :func:`~rts_torchrl.envs.run_episodes`) are rendered; the others hold zeros, at no
    rendering cost. :class:`~rts_torchrl.envs.EpisodeVideo` writes them as MP4.

    Actions (14-D): ``joint`` mode, 6 joint targets + gripper (0 closed .. 1 open) per arm
    (left first); ``ee`` mode, per arm the mocap position (3), an axis-angle orientation
    (3) and the gripper. Actions outside the bounds of the action spec are **clipped** to
    them; a NaN/Inf or wrongly shaped action raises a ``ValueError`` and leaves the env
    usable. If the simulation becomes unstable (dm_control's ``PhysicsError``) the episode
    ends as truncated, with a warning.

    The task's facts (instruction, object layout ranges, gym-aloha model and task class,
    number of stages, default shift) come from its :class:`~rts_torchrl.envs.tasks.TaskSpec`
    (:attr:`spec`).

    Args:
        task (str): a registered task (:data:`~rts_torchrl.envs.tasks.TASKS`):
            ``"transfer_cube"`` or ``"insertion"``.

    Keyword Args:
        action_mode (str, optional): ``"joint"`` or ``"ee"``. Defaults to ``"joint"``.
        cameras (sequence of str, optional): cameras to render (any of :data:`CAMERAS`,
            possibly none). Defaults to ``("top",)``.
        image_size (tuple, optional): ``(H, W)``. Defaults to ``(96, 128)``.
        max_steps (int, optional): control steps before truncation. Defaults to ``400``.
        actions_per_step (int, optional): control steps per TorchRL step; the action then
            has shape ``[n, 14]`` and frames are rendered once per step. Defaults to ``1``.
        terminate_on_success (bool, optional): end the episode at the last stage. Defaults
            to ``True``.
        shift: deployment shifts: ``"default"`` / ``"none"`` or a ``"name=magnitude"``
            string (see :func:`~rts_torchrl.envs.shifts.resolve_shift`), or anything
            :func:`~rts_torchrl.envs.shifts.parse_shifts` takes (mappings,
            :class:`~rts_torchrl.envs.DeploymentShift` objects, lists of those).
        seed (int, optional): seed of the object layouts.
        video_camera (str, optional): a camera of :data:`CAMERAS` to render at the control
            rate into ``"video_frames"``. Defaults to ``None`` (no entry).
        video_size (tuple, optional): ``(H, W)`` of the video frames. Defaults to ``(240, 320)``.
        video_episodes (sequence of int, optional): episode ordinals (``0`` = the first
            episode after :meth:`set_seed`) whose video frames are rendered. Defaults to
            ``None``: every episode.

    Examples:
        >>> env = AlohaBimanualEnv("transfer_cube", cameras=("top",), seed=0)
        >>> td = env.reset()
        >>> td["observation", "image", "top"].shape, td["observation", "state"].shape
        (torch.Size([3, 96, 128]), torch.Size([14]))
        >>> td["action"] = env.action_spec.zero()
        >>> env.step(td)["next", "stage"]
        tensor([0])

        Control-rate frames of episode 0 (one per control action):

        >>> env = AlohaBimanualEnv("transfer_cube", cameras=(), actions_per_step=5, seed=0,
        ...                        video_camera="angle", video_size=(24, 32), video_episodes=[0])
        >>> td = env.reset()
        >>> td["action"] = env.action_spec.zero()
        >>> frames = env.step(td)["next", "video_frames"]
        >>> frames.shape, bool(frames.any())
        (torch.Size([5, 3, 24, 32]), True)
    """

    batch_locked = True

    def __init__(
        self,
        task: str = "transfer_cube",
        *,
        action_mode: Literal["joint", "ee"] = "joint",
        cameras: Sequence[str] = ("top",),
        image_size: tuple[int, int] = (96, 128),
        max_steps: int = 400,
        actions_per_step: int = 1,
        terminate_on_success: bool = True,
        shift=None,
        seed: int | None = None,
        video_camera: str | None = None,
        video_size: tuple[int, int] = (240, 320),
        video_episodes: Sequence[int] | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        try:
            spec = get_task(task)
            spec.check_action_mode(action_mode)
        except ValueError as err:
            raise ValueError(f"AlohaBimanualEnv: {err}") from None
        bad = [c for c in cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"AlohaBimanualEnv: unknown cameras {bad}; valid cameras are {list(CAMERAS)}.")
        if max_steps < 1 or actions_per_step < 1:
            raise ValueError("AlohaBimanualEnv: max_steps and actions_per_step must be >= 1.")
        if len(image_size) != 2 or min(image_size) < 8:
            raise ValueError(f"AlohaBimanualEnv: image_size must be (H, W) >= 8, got {image_size!r}.")
        if video_camera is not None and video_camera not in CAMERAS:
            raise ValueError(f"AlohaBimanualEnv: unknown video_camera {video_camera!r}; valid "
                             f"cameras are {list(CAMERAS)}.")
        if len(video_size) != 2 or min(video_size) < 8:
            raise ValueError(f"AlohaBimanualEnv: video_size must be (H, W) >= 8, got {video_size!r}.")
        if video_episodes is not None and any(int(k) < 0 for k in video_episodes):
            raise ValueError(f"AlohaBimanualEnv: video_episodes are episode ordinals >= 0, got "
                             f"{list(video_episodes)!r}; resolve negative indices first.")
        super().__init__(device=device, batch_size=torch.Size([]))
        require_aloha()
        self.spec = spec
        self.task_name = task
        self.action_mode = action_mode
        self.num_stages = spec.num_stages
        self.cameras = tuple(cameras)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.max_steps = int(max_steps)
        self.actions_per_step = int(actions_per_step)
        self.terminate_on_success = bool(terminate_on_success)
        if isinstance(shift, str):
            shift = resolve_shift(task, shift)
        self.shifts: tuple[DeploymentShift, ...] = parse_shifts(shift)
        self.instruction = spec.instruction
        self.video_camera = video_camera
        self.video_size = (int(video_size[0]), int(video_size[1]))
        self.video_episodes = None if video_episodes is None else frozenset(map(int, video_episodes))
        self._episode = -1  # ordinal of the running episode since the last set_seed
        self._video_on = False
        self._build_physics()
        self._make_specs()
        self._rng = np.random.RandomState(seed)
        self._step_count = 0

    # ----------------------------------------------------------------- set-up
    def _build_physics(self) -> None:
        cls = self.spec.task_class(self.action_mode)  # imports gym-aloha (headless GL first)
        from dm_control import mujoco
        from gym_aloha.constants import DT
        from gym_aloha.tasks import sim

        physics = mujoco.Physics.from_xml_path(str(self.spec.model_path(self.action_mode)))
        self._sim_module = sim
        self._task = cls(random=np.random.RandomState(0))
        self._physics = physics
        self._n_sub_steps = int(round(DT / physics.timestep()))
        self.control_hz = 1.0 / DT  #: control steps per second
        model = physics.model
        # Shadows and reflections off: about 4x cheaper frames on software EGL.
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0
        self._apply_model_shifts()
        self._cams = {}
        self._video_cam = None
        self._bias = np.zeros(14)
        for s in self.shifts:
            if s.name == "actuation_bias":
                if self.action_mode == "joint":
                    arm = s.bias(12)
                    self._bias = np.concatenate([arm[:6], [0.0], arm[6:], [0.0]])
                else:
                    pos = s.bias(6)
                    self._bias = np.concatenate([pos[:3], np.zeros(4), pos[3:], np.zeros(4)])
        self._layout = {}
        for joint, (low, high) in self.spec.layout.items():
            low, high = np.array(low), np.array(high)
            for s in self.shifts:
                if s.name == "layout":
                    low, high = s.region(low, high)
            self._layout[joint] = (low, high)

    def _apply_model_shifts(self) -> None:
        model = self._physics.model
        for s in self.shifts:
            if s.name == "camera":
                cam = model.name2id("top", "camera")
                translation, quat = s.camera_offset()
                model.cam_pos[cam] += translation
                model.cam_quat[cam] = quat_mul(torch.as_tensor(quat, dtype=torch.float64),
                                               torch.as_tensor(model.cam_quat[cam], dtype=torch.float64)).numpy()
            elif s.name == "lighting":
                model.light_diffuse[:] = np.clip(model.light_diffuse * s.light_scale(), 0, 1)
                names = [model.id2name(i, "geom") for i in range(model.ngeom)]
                ids = [i for i, n in enumerate(names) if n and (n == "table" or n.startswith(("red_", "blue_", "socket")))]
                if ids:
                    model.geom_rgba[ids] = s.colour_blend(model.geom_rgba[ids])

    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.action_mode == "ee":
            return np.tile(_EE_LOW, 2), np.tile(_EE_HIGH, 2)
        model = self._physics.model
        lows, highs = [], []
        for arm in ("left", "right"):
            for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"):
                lo, hi = model.jnt_range[model.name2id(f"vx300s_{arm}/{joint}", "joint")]
                lows.append(lo)
                highs.append(hi)
            lows.append(0.0)
            highs.append(1.0)
        return np.array(lows, dtype=np.float32), np.array(highs, dtype=np.float32)

    def _make_specs(self) -> None:
        low, high = self._action_bounds()
        self._low, self._high = low, high
        n = self.actions_per_step
        shape = (14,) if n == 1 else (n, 14)
        low_t = torch.as_tensor(low).expand(shape).clone()
        high_t = torch.as_tensor(high).expand(shape).clone()
        self.action_spec = Bounded(low_t, high_t, shape=shape, device=self.device)
        h, w = self.image_size
        images = Composite(
            {c: Bounded(0, 255, shape=(3, h, w), dtype=torch.uint8, device=self.device)
             for c in self.cameras},
            shape=(),
        )
        n_objects = self.spec.num_objects
        self.observation_spec = Composite(
            observation=Composite(
                image=images,
                state=Unbounded(shape=(14,), device=self.device),
                env_state=Unbounded(shape=(7 * n_objects,), device=self.device),
                shape=(),
            ),
            language_instruction=NonTensor(shape=(), example_data=self.instruction, device=self.device),
            success=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            stage=Bounded(0, self.num_stages, shape=(1,), dtype=torch.int64, device=self.device),
            executed_actions=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
        )
        if self.video_camera is not None:
            vh, vw = self.video_size
            self.observation_spec["video_frames"] = Bounded(
                0, 255, shape=(n, 3, vh, vw), dtype=torch.uint8, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )

    # ---------------------------------------------------------------- helpers
    def _render(self) -> dict[str, torch.Tensor]:
        from dm_control import mujoco

        h, w = self.image_size
        frames = {}
        for cam in self.cameras:
            if cam not in self._cams:
                self._cams[cam] = mujoco.Camera(self._physics, height=h, width=w, camera_id=cam)
            img = self._cams[cam].render()
            frames[cam] = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
        return frames

    def _video_frame(self) -> torch.Tensor:
        """One ``[3, H, W]`` frame of the video camera."""
        from dm_control import mujoco

        if self._video_cam is None:
            vh, vw = self.video_size
            self._video_cam = mujoco.Camera(self._physics, height=vh, width=vw,
                                            camera_id=self.video_camera)
        img = self._video_cam.render()
        return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))

    def _video_frames(self, frames: list[torch.Tensor]) -> torch.Tensor:
        """The ``"video_frames"`` entry: ``frames`` padded with the last one to ``n``, or
        zeros outside the recorded episodes."""
        n = self.actions_per_step
        if not self._video_on or not frames:
            return torch.zeros(n, 3, *self.video_size, dtype=torch.uint8)
        return torch.stack(frames + [frames[-1]] * (n - len(frames)))

    def _object_state(self) -> np.ndarray:
        qpos = self._physics.named.data.qpos
        return np.concatenate([qpos[j] for j in self.spec.layout])

    def _observation(self, stage: int, executed: int = 0) -> TensorDict:
        qpos = self._task.get_qpos(self._physics)
        return TensorDict(
            {
                "observation": {
                    "image": TensorDict(self._render(), batch_size=[]),
                    "state": torch.as_tensor(qpos, dtype=torch.float32),
                    "env_state": torch.as_tensor(self._object_state(), dtype=torch.float32),
                },
                "language_instruction": self.instruction,
                "success": torch.tensor([stage >= self.num_stages]),
                "stage": torch.tensor([stage], dtype=torch.int64),
                "executed_actions": torch.tensor([executed], dtype=torch.int64),
            },
            batch_size=[],
            device=self.device,
        )

    def sample_layout(self) -> dict[str, np.ndarray]:
        """Object poses for the next episode from the env's seeded stream (and layout shift)."""
        poses = {}
        for joint, (low, high) in self._layout.items():
            pos = self._rng.uniform(low, high)
            poses[joint] = np.concatenate([pos, [1.0, 0.0, 0.0, 0.0]])
        return poses

    def _to_task_action(self, action: np.ndarray) -> np.ndarray:
        action = action + self._bias
        if self.action_mode == "joint":
            return action
        arms = action.reshape(2, 7)
        quats = quat_from_rotvec(torch.as_tensor(arms[:, 3:6], dtype=torch.float64)).numpy()
        return np.concatenate([arms[:, :3], quats, arms[:, 6:7]], axis=1).reshape(-1)

    # ------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        poses = self.sample_layout()
        physics = self._physics
        if self.action_mode == "joint":
            self._sim_module.BOX_POSE[0] = np.concatenate(list(poses.values()))
        physics.reset()
        with physics.reset_context():
            self._task.initialize_episode(physics)
            for joint, pose in poses.items():
                physics.named.data.qpos[joint] = pose
        self._step_count = 0
        self._episode += 1
        self._video_on = self.video_camera is not None and (
            self.video_episodes is None or self._episode in self.video_episodes)
        out = self._observation(int(self._task.get_reward(physics)))
        out.update(self.full_done_spec.zero())
        if self.video_camera is not None:
            out.set("video_frames", self._video_frames([self._video_frame()] if self._video_on else []))
        return out

    def _check_action(self, action: torch.Tensor) -> np.ndarray:
        expected = tuple(self.action_spec.shape)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"AlohaBimanualEnv: action must have shape {expected}, got {tuple(action.shape)}."
            )
        arr = action.detach().cpu().double().numpy()
        if not np.isfinite(arr).all():
            raise ValueError("AlohaBimanualEnv: action contains NaN or Inf; the step was not taken.")
        # Out-of-bounds actions are clipped to the action spec (documented behaviour).
        return np.clip(arr, self._low, self._high).reshape(-1, 14)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        from dm_control.rl.control import PhysicsError

        actions = self._check_action(tensordict.get("action"))
        physics = self._physics
        best = 0
        unstable = False
        start = self._step_count
        frames: list[torch.Tensor] = []
        for action in actions:
            self._task.before_step(self._to_task_action(action), physics)
            try:
                physics.step(self._n_sub_steps)
            except PhysicsError as err:
                # An unstable simulation ends the episode (truncated) instead of the
                # deployment; the next reset restores a valid state.
                warnings.warn(f"AlohaBimanualEnv: {err}; the episode is truncated.", RuntimeWarning,
                              stacklevel=2)
                unstable = True
                break
            self._step_count += 1
            if self._video_on:
                frames.append(self._video_frame())
            best = max(best, int(self._task.get_reward(physics)))
            if (best >= self.num_stages and self.terminate_on_success) or self._step_count >= self.max_steps:
                break
        terminated = best >= self.num_stages and self.terminate_on_success
        truncated = (unstable or self._step_count >= self.max_steps) and not terminated
        out = self._observation(best, self._step_count - start)
        out.set("reward", torch.tensor([float(best)]))
        out.set("terminated", torch.tensor([terminated]))
        out.set("truncated", torch.tensor([truncated]))
        out.set("done", torch.tensor([terminated or truncated]))
        if self.video_camera is not None:
            if self._video_on and not frames:  # nothing ran (an unstable first action)
                frames = [self._video_frame()]
            out.set("video_frames", self._video_frames(frames))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.RandomState(seed)
        self._episode = -1  # the next reset starts episode 0 of this seed
