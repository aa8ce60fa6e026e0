"""open_drawer and put_item_in_drawer: goals, the cabinet asset, scene construction, reachability
over the placement range, the oracle's waypoints and the success checks rejecting wrong outcomes.
The task protocol (variation range, goals, determinism, oracle success) is in test_task_protocol.py."""
from __future__ import annotations

import itertools

import numpy as np
import pybullet as p
import pytest

from peract_data.sim.kinematics import PandaKinematics
from peract_data.sim.planning import cartesian_path
from peract_data.episodes import record_demo
from peract_data.scene import SCENE_BOUNDS
from peract_data.sim.world import HOME_JOINTS, World
from peract_data.tasks import TASKS
from peract_data.tasks.assets import drawer as D
from peract_data.tasks.open_drawer import PRE_GRASP, OpenDrawer
from peract_data.tasks.put_item_in_drawer import BLOCK_HALF, PutItemInDrawer

from task_helpers import make_scene, task_scene

TASK_NAMES = ("open_drawer", "put_item_in_drawer")


def test_registered_and_goals():
    assert TASKS["open_drawer"] is OpenDrawer and TASKS["put_item_in_drawer"] is PutItemInDrawer
    assert OpenDrawer.num_variations == PutItemInDrawer.num_variations == 3
    assert [OpenDrawer().goal(v) for v in range(3)] == [
        "open the top drawer", "open the middle drawer", "open the bottom drawer"]
    assert PutItemInDrawer().goal(2) == "put the item in the bottom drawer"


def test_cabinet_geometry():
    # Drawers stack top > middle > bottom, inside the frame; the drawer box fits its slot.
    zs = [D.slot_center_z(d) for d in D.DRAWERS]
    assert zs[0] > zs[1] > zs[2] > 0 and zs[0] + D.SLOT_HEIGHT / 2 < D.HEIGHT
    lo, hi = D.interior_bounds()
    assert np.all(hi - lo > 2 * BLOCK_HALF + 0.02)
    assert D.FLOOR_TOP > -D.SLOT_HEIGHT / 2 and D.RIM_TOP < D.SLOT_HEIGHT / 2
    # Content-addressed: one file for every task and episode.
    assert D.cabinet_urdf() == D.cabinet_urdf()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_variation_builds_in_bounds(name):
    cls = TASKS[name]
    lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
    for v in range(cls.num_variations):
        with task_scene(cls, v, seed=10 + v) as (task, world):
            assert not task.success(world)
            cab = task.cabinet
            assert all(abs(cab.opening(d)) < 1e-3 for d in D.DRAWERS), "drawers start closed and stay put"
            for d in D.DRAWERS:  # every drawer fully out is still inside the workspace
                cab.set_opening(d, D.TRAVEL)
            for link in range(-1, 3):
                a, b = p.getAABB(cab.body, link, physicsClientId=world.client)
                assert np.all(np.array(a)[:2] >= lo[:2]) and np.all(np.array(b) <= hi), link
            if name == "put_item_in_drawer":
                a, b = p.getAABB(world.bodies["block"].body_id, -1, physicsClientId=world.client)
                assert np.all(np.array(a)[:2] >= lo[:2]) and np.all(np.array(b) <= hi)
                assert world.body_pose("block")[0][2] < 0.03, "the block rests on the table"


def test_handles_reachable_over_the_placement_range():
    # The corners of the placement range (x, y, yaw offset) for every drawer: the pre-grasp has an
    # IK solution from home, and the straight approach and the full pull stay on one IK branch.
    kin = PandaKinematics()
    world = World()
    try:
        cab = D.Cabinet(world, D.CabinetPose(np.array([0.7, 0.0, 0.0]), 0.0))
        for x, y, dyaw in itertools.product(D.X_RANGE, D.Y_RANGE, (-D.YAW_NOISE, D.YAW_NOISE)):
            yaw = float(np.arctan2(y, x) + dyaw)
            c, s = np.cos(yaw), np.sin(yaw)
            inward, lateral = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
            cab.pose = D.CabinetPose(np.array([x, y, 0.0]), yaw)  # frames only; no need to move the body
            assert np.allclose(cab.inward, inward) and np.allclose(cab.lateral, lateral)
            for d in D.DRAWERS:
                handle = np.array([x, y, D.slot_center_z(d)]) - (D.DEPTH / 2 + D.HANDLE_STANDOFF) * inward
                quat = cab.handle_grasp_quat()
                q = kin.ik(handle - PRE_GRASP * cab.handle_approach(), quat, np.array(HOME_JOINTS),
                           rng=np.random.default_rng(0))
                q = cartesian_path(kin, q, handle, quat)[-1]
                cartesian_path(kin, q, handle - D.PULL_FRACTION * D.TRAVEL * inward,
                               cab.handle_grasp_quat(D.PULL_PITCH))
    finally:
        world.close()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_oracle_waypoints(name):
    # open_drawer: pre-grasp, grasp, pull; put_item_in_drawer: the drawer pulled open and let go,
    # then the block picked and placed in it. Seed 1 here; seed 0's demo (success, waypoints in the
    # workspace, keyframes found again) is test_task_protocol.py's.
    ep = record_demo(name, 1, render=False)  # raises DemoFailure unless success() holds
    assert len(ep.waypoints) == (3 if name == "open_drawer" else 10)


def test_open_drawer_rejects_wrong_outcomes():
    for v, name in enumerate(D.DRAWERS):
        task, world = make_scene(OpenDrawer, v, seed=3)
        cab = task.cabinet
        try:
            for other in D.DRAWERS:
                if other != name:
                    cab.set_opening(other, D.TRAVEL)
            world.step(5)
            assert not task.success(world), "opening the other drawers must not count"
            cab.set_opening(name, D.OPEN_DISTANCE - 0.01)
            world.step(5)
            assert not task.success(world), "1 cm short of RLBench's 15 cm is not open"
            cab.set_opening(name, D.OPEN_DISTANCE + 0.005)
            world.step(5)
            assert task.success(world)
        finally:
            world.close()


def test_drawer_stays_where_it_is_left():
    with task_scene(OpenDrawer, 0, seed=4) as (task, world):
        task.cabinet.set_opening("top", 0.1)
        world.step(240)
        assert abs(task.cabinet.opening("top") - 0.1) < 2e-3


def test_put_item_rejects_wrong_outcomes():
    task, world = make_scene(PutItemInDrawer, 1, seed=5)  # the middle drawer
    cab = task.cabinet
    block = world.bodies["block"].body_id
    quat = world.body_pose("block")[1]

    def place(drawer: str) -> None:
        point = cab.open_floor_point(drawer, 0.08) + [0, 0, BLOCK_HALF + 0.002]
        p.resetBasePositionAndOrientation(block, point.tolist(), quat.tolist(), physicsClientId=world.client)
        world.step(60)

    try:
        for d in D.DRAWERS:
            cab.set_opening(d, 0.95 * D.TRAVEL)
        place("top")
        assert cab.interior_contains("top", world.body_pose("block")[0])
        assert not task.success(world), "the block in the top drawer is not in the middle one"
        place("bottom")
        assert not task.success(world)
        # On top of the cabinet, right above the middle drawer's box: not inside.
        top = cab.to_world([0.0, 0.0, D.HEIGHT + BLOCK_HALF + 0.002])
        p.resetBasePositionAndOrientation(block, top.tolist(), quat.tolist(), physicsClientId=world.client)
        world.step(60)
        assert not task.success(world)
        place("middle")
        assert task.success(world)
        # The check follows the drawer: pushed shut with the block inside, it still counts.
        cab.set_opening("middle", 0.1)
        p.resetBasePositionAndOrientation(block, (cab.open_floor_point("middle", 0.05) + [0, 0, BLOCK_HALF + 0.002])
                                          .tolist(), quat.tolist(), physicsClientId=world.client)
        world.step(30)
        assert task.success(world)
    finally:
        world.close()
