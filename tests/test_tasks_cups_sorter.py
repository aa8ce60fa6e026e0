"""stack_cups, place_cups and place_shape_in_shape_sorter: goals, variation semantics, the assets'
geometry (cups nest, mugs hang, shapes fit their own holes only when aligned), the success checks
rejecting wrong outcomes, and one oracle demo per task whose keyframes are its waypoints."""
from __future__ import annotations

import numpy as np
import pytest

from peract_data.geometry import quat_from_axis_angle, quat_to_matrix
from peract_data.keyframes import discover_keyframes
from peract_data.episodes import record_demo
from peract_data.sim.world import World
from peract_data.tasks import TASKS
from peract_data.tasks.assets import cups
from peract_data.tasks.assets import shape_sorter as ss
from peract_data.tasks.base import COLOR_NAMES
from peract_data.tasks.place_cups import HANG_AT, PlaceCups
from peract_data.tasks.place_shape_in_shape_sorter import PlaceShapeInShapeSorter
from peract_data.tasks.stack_cups import StackCups

from task_helpers import task_scene, teleport


def _place_cup(world: World, name: str, base, yaw: float, com, settle: int = 0) -> None:
    """Put a cup's underside centre at ``base`` with yaw ``yaw`` (upright)."""
    quat = quat_from_axis_angle([0, 0, 1], yaw)
    teleport(world, name, np.asarray(base) + quat_to_matrix(quat) @ com, quat, settle)


def test_registered_and_goals():
    assert TASKS["stack_cups"] is StackCups and StackCups.num_variations == 20
    assert TASKS["place_cups"] is PlaceCups and PlaceCups.num_variations == 3
    assert TASKS["place_shape_in_shape_sorter"] is PlaceShapeInShapeSorter
    assert PlaceShapeInShapeSorter.num_variations == 5
    assert StackCups.template == "stack the other cups on top of the ___ cup"
    assert PlaceCups.template == "place ___ cups on the cup holder"
    assert PlaceShapeInShapeSorter.template == "put the ___ in the shape sorter"
    s, c, t = StackCups(), PlaceCups(), PlaceShapeInShapeSorter()
    assert [s.goal(v) for v in range(20)] == [f"stack the other cups on top of the {n} cup" for n in COLOR_NAMES]
    assert [c.goal(v) for v in range(3)] == [f"place {n} cups on the cup holder" for n in (1, 2, 3)]
    assert [t.goal(v) for v in range(5)] == [f"put the {n} in the shape sorter"
                                             for n in ("cube", "cylinder", "triangle", "star", "moon")]
    for task, n in ((s, 20), (c, 3), (t, 5)):
        with pytest.raises(ValueError):
            task.goal(n)


# ---- stack_cups ---------------------------------------------------------------------------------------
def test_stack_cups_variation_names_the_base_cup():
    for v in (0, 13, 19):
        with task_scene(StackCups, v, seed=v) as (task, world):
            assert task.base == f"{COLOR_NAMES[v]}_cup"
            assert len(set(task.colors)) == 3 and task.colors[0] == COLOR_NAMES[v]
            assert set(task.others) == {f"{c}_cup" for c in task.colors[1:]}
            assert not task.success(world)


def test_stack_cups_nest_and_success_rejects_wrong_stacks():
    with task_scene(StackCups, COLOR_NAMES.index("teal"), seed=4) as (task, world):
        a, b = task.others
        base_xy = task._frame(world, task.base)[0][:2]
        spot = base_xy + np.array([0.0, 0.2 if base_xy[1] < 0 else -0.2])

        def stack(order, xy):
            for k, name in enumerate(order):
                _place_cup(world, name, [*xy, k * (cups.NEST_RISE + 0.004) + 0.001], 0.3 * k, task.com, settle=40)
            world.step(120)

        # Both others set into the named cup: they rest on the lugs, one NEST_RISE above the other.
        stack([task.base, a, b], base_xy)
        z = [task._frame(world, n)[0][2] for n in (task.base, a, b)]
        assert np.allclose(np.diff(z), cups.NEST_RISE, atol=0.004), z
        assert task.success(world)
        # Only one of them inside the named cup.
        _place_cup(world, b, [*spot, 0.001], 0.0, task.com, settle=60)
        assert not task.success(world)
        # The named cup set into another cup (the wrong base).
        stack([a, task.base, b], base_xy)
        assert not task.success(world)


# ---- place_cups -----------------------------------------------------------------------------------
def test_place_cups_a_mug_hangs_by_its_handle():
    with task_scene(PlaceCups, 1, seed=2) as (task, world):  # place 2 cups
        assert task.count == 2 and not task.success(world)
        spokes = task._spokes(world)
        first, second, third = task.mugs
        base, yaw = task._goal_pose(spokes[0], 1, HANG_AT)
        _place_cup(world, first, base, yaw, task.com, settle=480)
        # Let go there, the mug drops onto the spoke by its handle and swings below it.
        base_now, rot = task._mug(world, first)
        assert base_now[2] > 0.05 and np.degrees(np.arccos(rot[2, 2])) > 20
        assert task._spoke_of(world, first) == 0 and task._spoke_of(world, second) is None
        assert not task.success(world)  # one mug of two
        # Two mugs on one spoke count once ("each on a separate spoke").
        spoke_of = task._spoke_of
        task._spoke_of = lambda w, n: {first: 0, second: 0}.get(n)
        assert not task.success(world)
        task._spoke_of = lambda w, n: {first: 0, second: 1}.get(n)
        assert task.success(world)
        task._spoke_of = spoke_of
        # Hung properly on another spoke: two mugs on two spokes.
        base, yaw = task._goal_pose(spokes[2], -1, HANG_AT)
        _place_cup(world, third, base, yaw, task.com, settle=480)
        assert task._spoke_of(world, third) == 2 and task.success(world)


# ---- place_shape_in_shape_sorter ------------------------------------------------------------------
def _over_hole(task, world, hole_shape: str, extra_yaw: float = 0.0, height: float = 0.01):
    pos, rot = task._sorter(world)
    centre = pos + rot @ np.array([*ss.HOLES[hole_shape], ss.HEIGHT + height + ss.SHAPE_HEIGHT / 2])
    yaw = float(np.arctan2(rot[1, 0], rot[0, 0])) + extra_yaw
    return centre, quat_from_axis_angle([0, 0, 1], yaw)


def test_sorter_holes_take_their_shape_only_aligned():
    with task_scene(PlaceShapeInShapeSorter, 0, seed=1) as (task, world):  # the cube
        assert not task.success(world)
        # Turned 45 degrees, the cube (3.1 cm half-diagonal) does not go through its 2.6 cm hole.
        teleport(world, "cube", *_over_hole(task, world, "cube", np.pi / 4), settle=240)
        assert world.body_pose("cube")[0][2] > ss.HEIGHT and not task.success(world)
        # Aligned (up to its symmetry), it drops in.
        teleport(world, "cube", *_over_hole(task, world, "cube", np.pi / 2), settle=240)
        assert task.success(world)
    for v, shape in ((3, "star"), (4, "moon")):
        with task_scene(PlaceShapeInShapeSorter, v, seed=v) as (task, world):
            # The star is wider than the triangle's hole; the moon fits its own hole.
            other = "triangle" if shape == "star" else None
            if other:
                teleport(world, shape, *_over_hole(task, world, other), settle=240)
                assert not task.success(world)
            teleport(world, shape, *_over_hole(task, world, shape), settle=240)
            assert task.success(world)


def test_sorter_distractor_inside_does_not_count():
    with task_scene(PlaceShapeInShapeSorter, 2, seed=6) as (task, world):  # the triangle
        pos, rot = task._sorter(world)
        inside = pos + rot @ np.array([0.0, 0.0, ss.FLOOR + ss.SHAPE_HEIGHT / 2 + 0.002])
        teleport(world, "cylinder", inside, settle=60)
        assert task._in_sorter(world, "cylinder") and not task.success(world)
        # The triangle lying on the top plate (between holes) is not inside either.
        on_plate = pos + rot @ np.array([0.0, ss.HALF_Y - 0.012, ss.HEIGHT + ss.SHAPE_HEIGHT / 2 + 0.002])
        teleport(world, "triangle", on_plate, settle=60)
        assert not task.success(world)


def test_sorter_outlines():
    for shape in ss.SHAPES:
        pieces = ss.outline(shape)
        assert len(pieces) >= 1
        _, centre, width = ss.grasp(shape)
        assert 0.015 < width < 0.06  # within the open gripper's 7.8 cm
    # Every grown hole lies inside the plate, clear of the walls.
    for shape, (hx, hy) in ss.HOLES.items():
        pts = np.concatenate(ss.outline(shape))
        reach = np.abs(pts).max(axis=0) + ss.HOLE_CLEARANCE
        assert abs(hx) + reach[0] < ss.HALF_X - ss.WALL and abs(hy) + reach[1] < ss.HALF_Y - ss.WALL


# ---- one oracle demo each ---------------------------------------------------------------------------
@pytest.mark.parametrize("task,seed", [("stack_cups", 3), ("place_cups", 5), ("place_shape_in_shape_sorter", 2)])
def test_oracle_succeeds_with_keyframes_at_waypoints(task, seed):
    ep = record_demo(task, seed, render=False)  # raises DemoFailure when the success check fails
    f = ep.frames
    kf = discover_keyframes(f["joint_velocities"], f["gripper_open"])
    wp = np.array([w.position for w in ep.waypoints])
    assert len(kf) == len(wp)
    assert np.all(np.linalg.norm(f["gripper_pose"][kf, :3] - wp, axis=1) <= 0.01)
