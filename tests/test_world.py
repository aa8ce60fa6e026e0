"""Simulator basics: the friction gripper, the grasp-assist flag, determinism across processes."""
import subprocess
import sys

import numpy as np
import pytest

from peract_data.geometry import top_down_quat
from peract_data.sim.executor import MotionExecutor
from peract_data.sim.world import SimConfig, World


def _pick_and_lift(config: SimConfig):
    world = World(config)
    world.add_box("cube", [0.025] * 3, [0.5, 0.1, 0.025], mass=0.1)
    world.step(60)
    ex = MotionExecutor(world, seed=0)
    quat = top_down_quat(0.2)
    ex.move_to(np.array([0.5, 0.1, 0.12]), quat, True, False)
    ex.move_to(np.array([0.5, 0.1, 0.025]), quat, False, True)
    ex.move_to(np.array([0.5, 0.1, 0.25]), quat, False, True)
    ex.move_to(np.array([0.35, -0.15, 0.30]), quat, False, False)
    cube, _ = world.body_pose("cube")
    tool, _ = world.tool_pose()
    grasping = world.is_grasping("cube")
    constraints = world._assist_constraint
    world.close()
    return cube, tool, grasping, constraints


def test_friction_grasp_holds_without_assist():
    cube, tool, grasping, constraint = _pick_and_lift(SimConfig())
    assert constraint is None
    assert grasping
    assert cube[2] > 0.2, "the cube should have been lifted with the hand"
    assert np.linalg.norm(cube - tool) < 0.02, "the cube should sit between the fingers"


def test_grasp_assist_is_an_explicit_flag():
    assert SimConfig().grasp_assist is False
    cube, tool, grasping, constraint = _pick_and_lift(SimConfig(grasp_assist=True))
    assert constraint is not None
    assert cube[2] > 0.2


def test_open_gripper_does_not_lift():
    world = World()
    world.add_box("cube", [0.025] * 3, [0.5, 0.1, 0.025], mass=0.1)
    world.step(60)
    ex = MotionExecutor(world, seed=0)
    quat = top_down_quat(0.0)
    ex.move_to(np.array([0.5, 0.1, 0.025]), quat, True, False)
    ex.move_to(np.array([0.5, 0.1, 0.25]), quat, True, True)
    assert world.body_pose("cube")[0][2] < 0.03
    world.close()


def test_motion_error_names_unreachable_target():
    from peract_data.errors import MotionError

    world = World()
    ex = MotionExecutor(world, seed=0)
    with pytest.raises(MotionError) as e:
        ex.move_to(np.array([1.6, 0.0, 0.2]), top_down_quat(0.0), True, False)
    assert e.value.reason == "ik_unreachable"
    world.close()


_REPLAY = """
import hashlib, sys
from peract_data.episodes import record_demo
ep = record_demo("slide_block_to_color_target", 5, image_size=32)
h = hashlib.sha256()
for k in sorted(ep.frames):
    h.update(k.encode()); h.update(ep.frames[k].tobytes())
print(h.hexdigest(), ep.num_frames)
"""


@pytest.mark.slow
def test_same_seed_replays_bit_for_bit_in_fresh_processes():
    runs = [subprocess.run([sys.executable, "-c", _REPLAY], capture_output=True, text=True, check=True)
            .stdout.split()[-2:] for _ in range(2)]
    assert runs[0] == runs[1]
    assert int(runs[0][1]) > 10
