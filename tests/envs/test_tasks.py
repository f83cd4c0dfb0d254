"""The task registry and the one place where shifts are resolved."""

import os
import subprocess
import sys

import pytest
import torch

from rts_torchrl.envs import (
    ACTION_MODES,
    TASKS,
    AlohaBimanualEnv,
    DeploymentShift,
    TaskSpec,
    get_task,
    make_shifts,
    register_task,
    resolve_shift,
)
from rts_torchrl.envs.scripted import ScriptedInsertion, ScriptedTransferCube
from rts_torchrl.envs.shifts import shift_arguments


def test_registry_holds_the_facts_of_each_task():
    assert sorted(TASKS) == ["insertion", "transfer_cube"]
    cube, peg = get_task("transfer_cube"), get_task("insertion")
    assert cube.num_stages == peg.num_stages == 4
    assert dict(cube.default_shift) == dict(peg.default_shift) == {"layout": 0.3}
    assert cube.demonstrator is ScriptedTransferCube and peg.demonstrator is ScriptedInsertion
    assert cube.num_objects == 1 and peg.num_objects == 2
    assert dict(cube.layout) == {"red_box_joint": ((0.0, 0.4, 0.05), (0.2, 0.6, 0.05))}
    assert cube.action_modes == ACTION_MODES == ("joint", "ee")
    assert cube.action_layout("ee") == {"action_dim": 14, "rotations": [3, 10], "grippers": [6, 13],
                                        "gripper_mode": "continuous", "gripper_low": 0.0,
                                        "gripper_high": 1.0}
    assert cube.action_layout("joint")["rotations"] == [] and cube.action_layout("joint")["grippers"] == [6, 13]
    assert cube.task_class("ee").__name__ == "TransferCubeEndEffectorTask"
    assert peg.task_class("joint").__name__ == "InsertionTask"
    with pytest.raises(ValueError, match=r"valid tasks are \['insertion', 'transfer_cube'\]"):
        get_task("stack")
    with pytest.raises(ValueError, match="action_mode must be one of"):
        cube.action_layout("torque")
    with pytest.raises(TypeError):  # frozen
        cube.layout["red_box_joint"] = ((0, 0, 0), (1, 1, 1))


def test_action_layouts_build_the_aggregator_layouts():
    from rts_torchrl.modules import ActionLayout

    ee = ActionLayout(**get_task("transfer_cube").action_layout("ee"))
    assert ee.euclidean == [0, 1, 2, 7, 8, 9]
    joint = ActionLayout(**get_task("insertion").action_layout("joint"))
    assert joint.euclidean == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]


def test_env_reads_its_facts_from_the_registry():
    env = AlohaBimanualEnv("insertion", cameras=(), seed=0)
    spec = get_task("insertion")
    assert env.spec is spec and env.num_stages == 4 and env.instruction == spec.instruction
    stage = env.observation_spec["stage"]
    assert stage.space.low.item() == 0 and stage.space.high.item() == 4
    td = env.reset()
    assert td["observation", "env_state"].shape == (14,)
    assert list(spec.layout) == ["red_peg_joint", "blue_socket_joint"]
    peg = td["observation", "env_state"][:3]
    low, high = spec.layout["red_peg_joint"]
    assert bool(((peg >= torch.tensor(low) - 1e-6) & (peg <= torch.tensor(high) + 1e-6)).all())
    shifted = AlohaBimanualEnv("insertion", cameras=(), shift="default")
    assert shifted.shifts == (DeploymentShift("layout", 0.3),)


def test_task_spec_validation_and_registration():
    spec = get_task("transfer_cube")
    fields = dict(name="cube2", instruction="x", layout=dict(spec.layout), models=dict(spec.models),
                  task_classes=dict(spec.task_classes), demonstrator=ScriptedTransferCube)
    with pytest.raises(ValueError, match="num_stages must be >= 1"):
        TaskSpec(**fields, num_stages=0)
    with pytest.raises(ValueError, match="unknown deployment shift 'fog'"):
        TaskSpec(**fields, default_shift={"fog": 0.1})
    with pytest.raises(ValueError, match="models must name the action modes"):
        TaskSpec(**{**fields, "models": {"ee": "x.xml"}})
    with pytest.raises(ValueError, match="demonstrator must be a ScriptedEEPolicy"):
        TaskSpec(**{**fields, "demonstrator": object})
    with pytest.raises(ValueError, match="is registered"):
        register_task(spec)
    two = TaskSpec(**fields, num_stages=2)
    try:
        register_task(two)
        assert get_task("cube2").num_stages == 2
        env = AlohaBimanualEnv("cube2", cameras=())
        assert env.observation_spec["stage"].space.high.item() == 2
    finally:
        TASKS.pop("cube2", None)


def test_resolve_shift_is_the_one_interpreter_of_shift_settings():
    assert resolve_shift("transfer_cube", "default") == {"layout": 0.3}
    for nominal in (None, "none", "nominal", "None", {}):
        assert resolve_shift("transfer_cube", nominal) is None
    assert resolve_shift("insertion", {"camera": 0.1, "layout": "0.2"}) == {"camera": 0.1, "layout": 0.2}
    assert resolve_shift("insertion", "layout=0.2, lighting=0.5") == {"layout": 0.2, "lighting": 0.5}
    with pytest.raises(ValueError, match="got 'fog'"):
        resolve_shift("insertion", "fog")
    with pytest.raises(ValueError, match="unknown deployment shift 'fog'"):
        resolve_shift("insertion", {"fog": 0.1})
    with pytest.raises(ValueError, match="magnitude in"):
        resolve_shift("insertion", {"layout": 3.0})
    with pytest.raises(ValueError, match="must be a number"):
        resolve_shift("insertion", {"layout": "wide"})
    with pytest.raises(ValueError, match="valid tasks"):
        resolve_shift("stack", "default")
    with pytest.raises(TypeError, match="mapping"):
        resolve_shift("insertion", 0.3)
    assert make_shifts("insertion", "default", seed=7) == (DeploymentShift("layout", 0.3, 7),)
    assert make_shifts("insertion", None) == ()
    with pytest.raises(ValueError, match="NAME=MAGNITUDE"):
        shift_arguments(["layout"])
    with pytest.raises(ValueError, match="NAME=MAGNITUDE"):
        shift_arguments(["layout=wide"])


_SUBPROCESS = """
import os, sys
import rts_torchrl.envs
print("after_import", os.environ.get("MUJOCO_GL"))
from rts_torchrl.envs import AlohaBimanualEnv
env = AlohaBimanualEnv("transfer_cube", cameras=("top",), image_size=(24, 32), seed=0)
print("after_build", os.environ.get("MUJOCO_GL"))
frame = env.reset()["observation", "image", "top"]
print("frame", tuple(frame.shape), int(frame.float().std() > 1.0))
"""


def test_importing_envs_leaves_mujoco_gl_alone_and_rendering_works():
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    out = subprocess.run([sys.executable, "-c", _SUBPROCESS], env=environ, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    assert lines["after_import"] == "None"  # importing sets nothing
    assert lines["after_build"] == "egl"  # building an env headless picks EGL
    assert lines["frame"] == "(3, 24, 32) 1"  # and it renders a real (non-uniform) frame
    # a backend the user chose is left alone
    environ["MUJOCO_GL"] = "egl"
    out = subprocess.run([sys.executable, "-c", "import os, rts_torchrl.envs; print(os.environ['MUJOCO_GL'])"],
                         env=environ, capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "egl"
