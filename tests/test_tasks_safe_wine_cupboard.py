"""put_money_in_safe, place_wine_at_rack_location and put_groceries_in_cupboard: goals, scenes,
the success checks against right and wrong outcomes (objects teleported there), one oracle demo
each, and the oracles' motion prediction."""
from __future__ import annotations

import numpy as np
import pytest

from peract_data.geometry import quat_from_axis_angle, quat_multiply
from peract_data.episodes import record_demo
from peract_data.sim.world import World
from peract_data.tasks import TASKS, _motion
from peract_data.tasks.assets import cupboard as cb
from peract_data.tasks.assets import safe as safe_asset
from peract_data.tasks.assets import wine_rack as rack
from peract_data.tasks.place_wine_at_rack_location import PlaceWineAtRackLocation
from peract_data.tasks.put_groceries_in_cupboard import PutGroceriesInCupboard
from peract_data.tasks.put_money_in_safe import MONEY_HALF, PutMoneyInSafe

from task_helpers import task_scene, teleport

TASK_CLASSES = (PutMoneyInSafe, PlaceWineAtRackLocation, PutGroceriesInCupboard)


def _move(world: World, name: str, xyz, quat=(0.0, 0.0, 0.0, 1.0), settle: int = 60) -> None:
    teleport(world, name, xyz, quat, settle)


def test_registered_names_variations_templates():
    assert TASKS["put_money_in_safe"] is PutMoneyInSafe
    assert TASKS["place_wine_at_rack_location"] is PlaceWineAtRackLocation
    assert TASKS["put_groceries_in_cupboard"] is PutGroceriesInCupboard
    assert [c.num_variations for c in TASK_CLASSES] == [3, 3, 9]
    assert PutMoneyInSafe.template == "put the money away in the safe on the ___ shelf"
    assert PlaceWineAtRackLocation.template == "stack the wine bottle to the ___ of the rack"
    assert PutGroceriesInCupboard.template == "put the ___ in the cupboard"


def test_goals():
    assert [PutMoneyInSafe().goal(v) for v in range(3)] == [
        f"put the money away in the safe on the {s} shelf" for s in ("top", "middle", "bottom")]
    assert [PlaceWineAtRackLocation().goal(v) for v in range(3)] == [
        f"stack the wine bottle to the {s} of the rack" for s in ("left", "middle", "right")]
    names = ["crackers", "chocolate jello", "strawberry jello", "soup", "tuna", "spam", "coffee", "mustard", "sugar"]
    assert [PutGroceriesInCupboard().goal(v) for v in range(9)] == [f"put the {n} in the cupboard" for n in names]
    for cls in TASK_CLASSES:
        with pytest.raises(ValueError):
            cls().goal(cls.num_variations)


@pytest.mark.parametrize("task_cls", TASK_CLASSES)
def test_every_variation_builds_unsolved(task_cls):
    for v in range(task_cls.num_variations):
        with task_scene(task_cls, v, seed=10 + v) as (task, world):
            assert not task.success(world), f"variation {v} solved right after reset"


# ---- put_money_in_safe ---------------------------------------------------------------------

def _money_on_shelf(task: PutMoneyInSafe, world: World, shelf: str, depth: float = 0.1) -> None:
    s = task.safe
    z = safe_asset.floor_z(shelf) + MONEY_HALF[2] + 0.002
    _move(world, "money", s.to_world([safe_asset.FRONT_X + depth, 0.0, z]),
          quat_from_axis_angle([0, 0, 1], s.pose.yaw))


def test_money_success_needs_the_named_shelf():
    with task_scene(PutMoneyInSafe, 1, seed=3) as (task, world):  # middle shelf
        assert task.shelf == "middle"
        _money_on_shelf(task, world, "middle")
        assert task.success(world)
        for other in ("top", "bottom"):
            _money_on_shelf(task, world, other)
            assert not task.success(world), other
        # On the named shelf but only its front edge inside: not in the safe.
        _money_on_shelf(task, world, "middle", depth=0.005)
        assert not task.success(world)
        # Standing on its edge in the compartment: not lying on the shelf.
        z = safe_asset.floor_z("middle") + MONEY_HALF[1] + 0.002
        _move(world, "money", task.safe.to_world([safe_asset.FRONT_X + 0.1, 0.0, z]),
              quat_from_axis_angle([1, 0, 0], np.pi / 2))
        assert not task.success(world)


def test_safe_compartments_are_disjoint():
    with task_scene(PutMoneyInSafe, 0, seed=5) as (task, world):
        s = task.safe
        for shelf in safe_asset.SHELVES:
            centre = s.to_world([0.0, 0.0, safe_asset.floor_z(shelf) + safe_asset.COMPARTMENT_HEIGHT / 2])
            assert [s.compartment_contains(o, centre) for o in safe_asset.SHELVES] == \
                [o == shelf for o in safe_asset.SHELVES]
        assert not s.compartment_contains("bottom", s.to_world([safe_asset.FRONT_X - 0.05, 0.0, 0.1]))


# ---- place_wine_at_rack_location -------------------------------------------------------------

def _bottle_in_slot(task: PlaceWineAtRackLocation, world: World, slot: str, standing: bool = False) -> None:
    if standing:
        middle = task.to_world([0.0, rack.SLOT_Y[slot], rack.BAR_TOP + rack.BODY_LENGTH / 2 + 0.002])
        _move(world, "bottle", middle - rack.BODY_OFFSET * np.array([0, 0, 1.0]))
        return
    middle = task.to_world([0.0, rack.SLOT_Y[slot], rack.BAR_TOP + rack.BOTTLE_RADIUS + 0.002])
    # Lying, the neck (the link's +z) out of the rack's front.
    quat = quat_multiply(quat_from_axis_angle([0, 0, 1], task.rack_yaw + np.pi),
                         quat_from_axis_angle([0, 1, 0], np.pi / 2))
    _move(world, "bottle", middle + rack.BODY_OFFSET * task.rack_x, quat)


def test_wine_success_needs_the_named_slot_and_a_lying_bottle():
    with task_scene(PlaceWineAtRackLocation, 2, seed=4) as (task, world):  # right
        assert task.slot == "right"
        _bottle_in_slot(task, world, "right")
        assert task.success(world)
        for other in ("left", "middle"):
            _bottle_in_slot(task, world, other)
            assert not task.success(world), other
        _bottle_in_slot(task, world, "right", standing=True)
        assert not task.success(world)


def test_wine_left_is_the_racks_left_seen_from_its_front():
    # The rack faces the robot (+x away from it, within 23 degrees), so its left saddle is on the
    # robot's left (+y) and its right saddle on the robot's right.
    for seed in range(5):
        with task_scene(PlaceWineAtRackLocation, 0, seed=seed) as (task, world):
            assert float(np.dot(task.rack_x[:2], task.rack_pos[:2])) > 0.9 * np.linalg.norm(task.rack_pos[:2])
            y = {s: task.to_world([0.0, rack.SLOT_Y[s], 0.0])[1] for s in rack.SLOTS}
            assert y["left"] > y["middle"] > y["right"]


# ---- put_groceries_in_cupboard ---------------------------------------------------------------

def _into_cupboard(task: PutGroceriesInCupboard, world: World, item) -> None:
    local = [cb.FRONT_X + 0.12, 0.0, cb.FLOOR_Z + item.size[2] + 0.002]
    _move(world, task.body_name(item), task.cupboard.to_world(local),
          quat_from_axis_angle([0, 0, 1], task.cupboard.pose.yaw))


def test_groceries_only_the_named_item_counts():
    with task_scene(PutGroceriesInCupboard, 6, seed=2) as (task, world):  # coffee
        assert task.item.name == "coffee"
        others = [g for g in cb.GROCERIES if g.name != "coffee"]
        for other in others[:3]:
            _into_cupboard(task, world, other)
        assert not task.success(world)  # three distractors inside, not the coffee
        _into_cupboard(task, world, task.item)
        assert task.success(world)


def test_groceries_layout():
    for seed in range(3):
        with task_scene(PutGroceriesInCupboard, seed, seed=seed) as (task, world):
            names = [task.body_name(g) for g in cb.GROCERIES]
            assert all(n in world.bodies for n in names)
            xy = np.array([world.body_pose(n)[0][:2] for n in names])
            radii = np.array([g.footprint_radius for g in cb.GROCERIES])
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
            assert np.all(d >= radii[:, None] + radii[None] + 0.02)  # none overlaps another
            for n, g in zip(names, cb.GROCERIES):  # standing on the table, none inside the cupboard
                pos, _ = world.body_pose(n)
                assert abs(pos[2] - g.size[2]) < 0.005 and not task.cupboard.contains(pos)
            # The cupboard hangs above the tallest item.
            assert cb.FLOOR_Z > max(g.height for g in cb.GROCERIES)


# ---- the oracles -------------------------------------------------------------------------------

@pytest.mark.parametrize("task,seed,variation", [("put_money_in_safe", 7, 0), ("place_wine_at_rack_location", 1, 0),
                                                 ("put_groceries_in_cupboard", 5, 0)])
def test_oracle_succeeds(task, seed, variation):
    ep = record_demo(task, seed, render=False, variation=variation)  # raises DemoFailure if not solved
    assert ep.success
    assert ep.waypoints[-1].gripper_open  # ends with the hand open, having let go
    assert len(ep.waypoints) in (5, 6)


def test_prediction_matches_the_executor_and_leaves_the_scene_alone():
    from peract_data.sim.executor import MotionExecutor

    with task_scene(PlaceWineAtRackLocation, 1, seed=1) as (task, world):
        poses = {n: tuple(np.concatenate(world.body_pose(n))) for n in world.bodies if n not in ("table", "robot")}
        q_now, _ = world.arm_state()
        waypoints = [next(iter(task.oracle(world)))]  # the planned pre-grasp
        (q_pred,) = _motion.predict(world, waypoints, q_now)
        assert {n: tuple(np.concatenate(world.body_pose(n))) for n in poses} == poses
        assert np.allclose(world.arm_state()[0], q_now)
        MotionExecutor(world).execute(waypoints[0])
        assert np.max(np.abs(world.arm_state()[0] - q_pred)) < 0.02
