"""meat_off_grill and stack_blocks: goals, scenes, the meat oracle on either meat, and the success
checks rejecting wrong outcomes. The task protocol (variation range, goals, determinism, oracle
success) is in test_task_protocol.py."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.episodes import record_demo, variation_for_seed
from peract_data.sim.world import World
from peract_data.tasks import TASKS
from peract_data.tasks.assets import grill
from peract_data.tasks.base import COLOR_NAMES
from peract_data.tasks.meat_off_grill import CHICKEN_RADIUS, MEATS, STEAK_HALF, MeatOffGrill
from peract_data.tasks.stack_blocks import BLOCK_HALF, PLATFORM_TOP, StackBlocks, variation_params

from task_helpers import make_scene, task_scene, teleport


def _move(world: World, name: str, xyz, euler=(0.0, 0.0, 0.0), settle: int = 60) -> None:
    teleport(world, name, xyz, p.getQuaternionFromEuler(list(euler)), settle)


def test_registered():
    assert TASKS["meat_off_grill"] is MeatOffGrill
    assert TASKS["stack_blocks"] is StackBlocks
    assert MeatOffGrill.num_variations == 2 and StackBlocks.num_variations == 60


def test_goals():
    t = MeatOffGrill()
    assert t.goal(0) == "take the chicken off the grill"
    assert t.goal(1) == "take the steak off the grill"
    s = StackBlocks()
    assert s.goal(0) == "stack 2 red blocks"
    assert s.goal(1) == "stack 3 red blocks"
    assert s.goal(2) == "stack 4 red blocks"
    assert s.goal(3 * COLOR_NAMES.index("purple") + 2) == "stack 4 purple blocks"
    assert s.goal(59) == "stack 4 white blocks"
    assert {variation_params(v) for v in range(60)} == {(c, n) for c in COLOR_NAMES for n in (2, 3, 4)}


@pytest.mark.parametrize("task_cls", [MeatOffGrill, StackBlocks])
def test_every_variation_builds_unsolved(task_cls):
    for v in range(task_cls.num_variations):
        with task_scene(task_cls, v, seed=v) as (task, world):
            assert not task.success(world), f"variation {v} solved right after reset"
            if task_cls is StackBlocks:
                color, _ = variation_params(v)
                assert task.color == color and task.distractor != color
                assert len(task.target_blocks) == 4 and len(task.distractor_blocks) == 4


def test_stack_layout_spacing():
    for seed in range(20):
        with task_scene(StackBlocks, 2, seed) as (task, world):
            xy = np.array([world.body_pose(n)[0][:2] for n in task.target_blocks + task.distractor_blocks])
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
            assert d.min() >= 0.105
            plat = world.body_pose("platform")[0][:2]
            assert np.linalg.norm(xy - plat, axis=1).min() >= 0.155


def test_meat_oracle_takes_either_meat():
    # Seed 0 (the steak) is test_task_protocol.py's oracle demo (success, waypoints in the
    # workspace, ending on a motion, keyframes found again); seed 1 is the chicken.
    assert {variation_for_seed(MeatOffGrill, s)[0] for s in (0, 1)} == {0, 1}
    ep = record_demo("meat_off_grill", 1, render=False)  # raises DemoFailure when the success check fails
    assert MEATS[ep.variation] == "chicken"
    assert len(ep.waypoints) == 5  # above it, down and close, lift, down and open, up


def _grill_side(world: World, distance: float) -> tuple[np.ndarray, float]:
    """A point ``distance`` from the grill's long axis along its y, and the grill's yaw."""
    pos, quat = world.body_pose("grill")
    yaw = p.getEulerFromQuaternion(quat)[2]
    return pos[:2] + distance * np.array([-np.sin(yaw), np.cos(yaw)]), yaw


# Resting heights and orientations (lying drumstick: its axis along the grill's x).
MEAT_Z = {"chicken": CHICKEN_RADIUS + 0.001, "steak": STEAK_HALF[2] + 0.001}
MEAT_PITCH = {"chicken": np.pi / 2, "steak": 0.0}


def _put_meat(world: World, meat: str, distance: float, z: float | None = None, settle: int = 60) -> None:
    xy, yaw = _grill_side(world, distance)
    _move(world, meat, [*xy, MEAT_Z[meat] if z is None else z], (0.0, MEAT_PITCH[meat], yaw), settle)


def test_meat_success_rejects_wrong_outcomes():
    for variation, meat in enumerate(MEATS):
        other = MEATS[1 - variation]
        with task_scene(MeatOffGrill, variation, seed=3) as (task, world):
            # The other meat off the grill, the named one still on it.
            _put_meat(world, other, grill.HALF_Y + 0.12)
            assert not task.success(world)
            # The named meat on the table but pressed against the grill's side.
            _put_meat(world, meat, -(grill.HALF_Y + 0.035))
            assert not task.success(world)
            # Moved, but still lying on the grill.
            _put_meat(world, meat, -0.03, z=grill.BAR_TOP + MEAT_Z[meat] + 0.002)
            assert world.body_pose(meat)[0][2] > grill.BAR_TOP
            assert not task.success(world)
            # Hanging in the air beside the grill (made static so it stays there): not on the table.
            body = world.bodies[meat].body_id
            mass = p.getDynamicsInfo(body, -1, physicsClientId=world.client)[0]
            p.changeDynamics(body, -1, mass=0, physicsClientId=world.client)
            _put_meat(world, meat, -(grill.HALF_Y + 0.12), z=0.2, settle=1)
            assert not task.success(world)
            p.changeDynamics(body, -1, mass=mass, physicsClientId=world.client)
            # On the table, clear of the grill: success.
            _put_meat(world, meat, -(grill.HALF_Y + 0.12))
            assert task.success(world)


def _park(world: World, names: list[str]) -> None:
    """Move blocks out of the way: a row on the far side of the table."""
    for i, name in enumerate(names):
        _move(world, name, [0.85, -0.35 + 0.1 * i, BLOCK_HALF + 0.001], settle=0)
    world.step(30)


def _tower(world: World, names: list[str], xy) -> None:
    for k, name in enumerate(names):
        _move(world, name, [xy[0], xy[1], PLATFORM_TOP + BLOCK_HALF + 2 * k * BLOCK_HALF + 0.002], settle=30)
    world.step(60)


def test_stack_success_rejects_wrong_outcomes():
    variation = 3 * COLOR_NAMES.index("blue") + 1  # stack 3 blue blocks
    task, world = make_scene(StackBlocks, variation, seed=5)
    blocks = task.target_blocks + task.distractor_blocks
    try:
        plat = world.body_pose("platform")[0][:2]
        # Three distractors on the platform.
        _park(world, blocks)
        _tower(world, task.distractor_blocks[:3], plat)
        assert not task.success(world)
        # Two targets on a distractor: only 2 target blocks in the platform's stack.
        _park(world, blocks)
        _tower(world, [task.distractor_blocks[0], *task.target_blocks[:2]], plat)
        assert not task.success(world)
        # Three targets stacked on the table, off the platform (a tower's base is 1 cm lower).
        _park(world, blocks)
        off = plat + np.array([0.0, 0.2 if plat[1] < 0 else -0.2])
        for k, name in enumerate(task.target_blocks[:3]):
            _move(world, name, [*off, BLOCK_HALF + 2 * k * BLOCK_HALF + 0.002], settle=30)
        assert not task.success(world)
        # Three targets on the platform: success; also with a distractor under them.
        _park(world, blocks)
        _tower(world, task.target_blocks[:3], plat)
        assert task.success(world)
        _park(world, blocks)
        _tower(world, [task.distractor_blocks[0], *task.target_blocks[:3]], plat)
        assert task.success(world)
        # The top one lifted off (made static, floating above the stack): no longer stacked.
        top = task.target_blocks[2]
        p.changeDynamics(world.bodies[top].body_id, -1, mass=0, physicsClientId=world.client)
        _move(world, top, [plat[0], plat[1], PLATFORM_TOP + 10 * BLOCK_HALF], settle=1)
        assert not task.success(world)
    finally:
        world.close()
