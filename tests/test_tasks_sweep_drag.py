"""sweep_to_dustpan_of_size and reach_and_drag: goals, scenes, the oracle's outcome, and the success
checks rejecting wrong outcomes (the distractor dustpan or target, a particle or the cube touched
by the robot itself)."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.episodes import seeded_episode
from peract_data.sim.world import SimConfig, World
from peract_data.tasks import TASKS
from peract_data.tasks.assets import dustpan as dp
from peract_data.tasks.base import COLOR_NAMES
from peract_data.tasks.reach_and_drag import CUBE_HALF, ReachAndDrag
from peract_data.tasks.sweep_to_dustpan_of_size import DIRT_HALF, SweepToDustpanOfSize

from task_helpers import task_scene, teleport


def _run_oracle(task, world, executor) -> None:
    for wp in task.oracle(world):
        executor.execute(wp)


def _in_dustpan(task: SweepToDustpanOfSize, size: str, x: float, y: float) -> np.ndarray:
    lip, angle = task.frames[size]
    c, s = np.cos(angle), np.sin(angle)
    return np.array([lip[0] + c * x - s * y, lip[1] + s * x + c * y, dp.floor_top(x) + DIRT_HALF + 0.001])


def _fill(task: SweepToDustpanOfSize, world: World, size: str) -> None:
    """Put the 5 particles in a row across the middle of dustpan ``size`` and let them settle."""
    for k, name in enumerate(task.dirt):
        teleport(world, name, _in_dustpan(task, size, 0.07, (k - 2) * 0.025))
    world.step(120)


# ---- sweep_to_dustpan_of_size ---------------------------------------------------------------------
def test_sweep_registered_and_goals():
    assert TASKS["sweep_to_dustpan_of_size"] is SweepToDustpanOfSize
    t = SweepToDustpanOfSize()
    assert [t.goal(v) for v in range(SweepToDustpanOfSize.num_variations)] == [
        "sweep dirt to the short dustpan", "sweep dirt to the tall dustpan"]
    with pytest.raises(ValueError):
        t.goal(2)


def test_sweep_scene_two_sizes_and_dirt_outside():
    with task_scene(SweepToDustpanOfSize, 0, seed=3) as (task, world):
        tops = {s: p.getAABB(world.bodies[task.dustpans[s]].body_id, physicsClientId=world.client)[1][2]
                for s in dp.SIZES}
        assert tops["tall"] > tops["short"] + 0.1
        assert len(task.dirt) == 5
        assert not any(task.inside(world, s, n) for s in dp.SIZES for n in task.dirt)
        assert not task.success(world)
        # The broom stands on the table, clear of both dustpans.
        broom, _ = world.body_pose("broom")
        assert abs(broom[2] - dp.HEAD_HALF_HEIGHT) < 0.003
        assert all(task._footprint_distance(s, broom) >= 0.08 for s in dp.SIZES)


def test_sweep_success_names_one_dustpan():
    # Same seed, both variations: the same scene, but the success metric names another dustpan.
    for variation, size in enumerate(dp.SIZES):
        other = dp.SIZES[1 - variation]
        with task_scene(SweepToDustpanOfSize, variation, seed=5) as (task, world):
            _fill(task, world, other)
            assert all(task.inside(world, other, n) for n in task.dirt)
            assert not task.success(world), "particles in the distractor dustpan must not count"
            _fill(task, world, size)
            assert task.success(world)
            # Four of five is not enough.
            teleport(world, task.dirt[0], [0.3, 0.0, DIRT_HALF + 0.001], settle=30)
            assert not task.success(world)


def test_sweep_robot_touch_fails():
    with task_scene(SweepToDustpanOfSize, 1, seed=5) as (task, world):
        # A particle pressed against a fingertip counts as moved by the robot, wherever it ends.
        tip = np.asarray(p.getLinkState(world.robot, 9, physicsClientId=world.client)[0])
        teleport(world, task.dirt[2], tip, settle=2)
        assert task.touched == {task.dirt[2]}
        _fill(task, world, "tall")
        assert all(task.inside(world, "tall", n) for n in task.dirt)
        assert not task.success(world)


def test_sweep_oracle_moves_dirt_with_the_broom_only():
    with seeded_episode("sweep_to_dustpan_of_size", 0, SimConfig()) as (task, variation, world, ex):
        size = dp.SIZES[variation]
        start = {n: world.body_pose(n)[0] for n in task.dirt}
        _run_oracle(task, world, ex)
        assert world.is_grasping("broom")
        assert not task.touched
        assert all(np.linalg.norm(world.body_pose(n)[0][:2] - start[n][:2]) > 0.1 for n in task.dirt)
        assert all(task.inside(world, size, n) for n in task.dirt)
        assert not any(task.inside(world, dp.SIZES[1 - variation], n) for n in task.dirt)
        assert task.success(world)


# ---- reach_and_drag -------------------------------------------------------------------------------
def test_drag_registered_and_goals():
    assert TASKS["reach_and_drag"] is ReachAndDrag
    t = ReachAndDrag()
    assert ReachAndDrag.num_variations == 20
    goals = [t.goal(v) for v in range(20)]
    assert goals[0] == "use the stick to drag the cube onto the red target"
    assert goals == [f"use the stick to drag the cube onto the {c} target" for c in COLOR_NAMES]
    with pytest.raises(ValueError):
        t.goal(20)


@pytest.mark.parametrize("variation", [0, 19])
def test_drag_scene_targets(variation):
    with task_scene(ReachAndDrag, variation, seed=11) as (task, world):
        colors = list(task.targets)
        assert len(colors) == 4 == len(set(colors))
        assert task.color == COLOR_NAMES[variation] and task.color in colors
        assert not task.success(world)
        cube, _ = world.body_pose("cube")
        # The cube starts out of every target and further from the robot than all of them.
        assert all(np.linalg.norm(cube[:2] - xy) > 0.15 for xy, _ in task.targets.values())
        assert all(cube[0] > xy[0] for xy, _ in task.targets.values())
        stick, _ = world.body_pose("stick")
        assert stick[2] < 0.02  # lying on the table


def test_drag_success_only_on_named_target_and_untouched():
    with task_scene(ReachAndDrag, 4, seed=2) as (task, world):
        for color, (xy, _) in task.targets.items():
            teleport(world, "cube", [*xy, CUBE_HALF + 0.001], settle=30)
            assert task.success(world) == (color == task.color), color
        # Partly inside (centre 5 cm off, the footprint still overlapping) still counts.
        xy, yaw = task.targets[task.color]
        teleport(world, "cube", [xy[0] + 0.05 * np.cos(yaw), xy[1] + 0.05 * np.sin(yaw), CUBE_HALF + 0.001], settle=30)
        assert task.success(world)
        teleport(world, "cube", [xy[0] + 0.09 * np.cos(yaw), xy[1] + 0.09 * np.sin(yaw), CUBE_HALF + 0.001], settle=30)
        assert not task.success(world)
        # Touched by the fingers themselves: no longer a drag with the stick.
        tip = np.asarray(p.getLinkState(world.robot, 10, physicsClientId=world.client)[0])
        teleport(world, "cube", tip, settle=2)
        assert task.cube_touched
        teleport(world, "cube", [*xy, CUBE_HALF + 0.001], settle=30)
        assert not task.success(world)


def test_drag_oracle_uses_the_stick():
    with seeded_episode("reach_and_drag", 0, SimConfig()) as (task, variation, world, ex):
        target, _ = task.targets[task.color]
        before = np.linalg.norm(world.body_pose("cube")[0][:2] - target)
        _run_oracle(task, world, ex)
        assert world.is_grasping("stick")
        assert not task.cube_touched
        assert np.linalg.norm(world.body_pose("cube")[0][:2] - target) < min(0.03, before)
        assert task.success(world)
