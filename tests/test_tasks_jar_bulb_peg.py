"""close_jar, light_bulb_in and insert_onto_square_peg: colour variations (named object and
distractors), the success checks on hand-made outcomes (the twist-to-seat condition of the two
screwing tasks, the distractor not counting, a held bulb not counting), and one oracle demo each
ending in the named state."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.geometry import quat_from_axis_angle, quat_multiply
from peract_data.episodes import seeded_episode
from peract_data.sim.world import SimConfig, World
from peract_data.tasks import TASKS
from peract_data.tasks.assets import jar, lamp, spokes
from peract_data.tasks.base import COLOR_NAMES, COLORS
from peract_data.tasks.close_jar import CloseJar
from peract_data.tasks.insert_onto_square_peg import InsertOntoSquarePeg
from peract_data.tasks.light_bulb_in import LightBulbIn

from task_helpers import task_scene, teleport

NAMES = ("close_jar", "light_bulb_in", "insert_onto_square_peg")


def _rgba(world: World, name: str) -> tuple:
    return tuple(np.round(p.getVisualShapeData(world.bodies[name].body_id, physicsClientId=world.client)[0][7], 3))


def _place(world: World, name: str, xyz, yaw: float = 0.0, settle: int = 30) -> None:
    teleport(world, name, xyz, quat_from_axis_angle([0, 0, 1], yaw).tolist(), settle)


def _turn(world: World, name: str, angle: float, steps: int = 60) -> None:
    """Turn a body about the vertical through its origin by ``angle`` (positive = anticlockwise
    seen from above), a little per physics step, so that the step hooks see the motion."""
    body = world.bodies[name].body_id
    for _ in range(steps):
        pos, quat = world.body_pose(name)
        quat = quat_multiply(quat_from_axis_angle([0, 0, 1], angle / steps), quat)
        p.resetBasePositionAndOrientation(body, pos.tolist(), quat.tolist(), physicsClientId=world.client)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=world.client)
        world.step(1)
    world.step(30)


def test_registered_with_paper_names_variations_and_templates():
    assert TASKS["close_jar"] is CloseJar and TASKS["light_bulb_in"] is LightBulbIn
    assert TASKS["insert_onto_square_peg"] is InsertOntoSquarePeg
    templates = {"close_jar": "close the ___ jar", "light_bulb_in": "screw in the ___ light bulb",
                 "insert_onto_square_peg": "put the ring on the ___ spoke"}
    for name in NAMES:
        cls = TASKS[name]
        assert cls.num_variations == 20 and cls.template == templates[name]
        goals = [cls().goal(v) for v in range(20)]
        assert goals == [templates[name].replace("___", c) for c in COLOR_NAMES]
        with pytest.raises(ValueError):
            cls().goal(20)


@pytest.mark.parametrize("variation,seed", [(0, 3), (11, 4)])
def test_variation_colours_the_named_object_and_distractors_differ(variation, seed):
    color = COLOR_NAMES[variation]
    with task_scene(CloseJar, variation, seed) as (t, w):
        assert t.color == color and t.distractor != color
        assert _rgba(w, t.target_jar) == COLORS[color]
        assert _rgba(w, t.distractor_jar) == COLORS[t.distractor]
        assert not t.success(w)
    with task_scene(LightBulbIn, variation, seed) as (t, w):
        assert t.distractor != color
        assert _rgba(w, f"{color}_holder") == COLORS[color]
        assert _rgba(w, f"{t.distractor}_holder") == COLORS[t.distractor]
        # Each bulb stands in its own holder.
        for c, bulb in t.bulbs.items():
            assert np.linalg.norm(w.body_pose(bulb)[0][:2] - w.body_pose(f"{c}_holder")[0][:2]) < 0.004
            assert abs(w.body_pose(bulb)[0][2] - lamp.BULB_IN_HOLDER_Z) < 0.004
        assert not t.success(w)
    with task_scene(InsertOntoSquarePeg, variation, seed) as (t, w):
        assert sorted(t.spoke_colors) == sorted({color, *t.distractors}) and len(set(t.spoke_colors)) == 3
        for c in t.spoke_colors:
            assert _rgba(w, f"{c}_spoke") == COLORS[c]
        assert t.target_spoke == f"{color}_spoke"
        assert not t.success(w)


def test_close_jar_needs_the_lid_screwed_on_the_named_jar():
    with task_scene(CloseJar, 5, seed=1) as (t, w):
        target = w.body_pose(t.target_jar)[0]
        start = w.body_pose("lid")[0]
        _place(w, "lid", [target[0], target[1], jar.LID_SEATED_Z + 0.0005])
        assert t.lid_seated_on(w, t.target_jar)
        assert not t.success(w), "a lid put on without a turn is not screwed"
        _turn(w, "lid", np.deg2rad(120.0))       # anticlockwise: unscrewing
        assert t.screwed(t.target_jar) < 0 and not t.success(w)
        _place(w, "lid", [target[0], target[1], jar.LID_SEATED_Z + 0.0005])
        _turn(w, "lid", -np.deg2rad(60.0))
        assert not t.success(w)
        _turn(w, "lid", -np.deg2rad(45.0))        # 105 degrees clockwise in all
        assert t.screwed(t.target_jar) == pytest.approx(np.deg2rad(105.0), abs=0.05)
        assert t.success(w)
        # Lifted off, the thread disengages and the count starts again.
        _place(w, "lid", [target[0], target[1], 0.2], settle=1)
        assert t.screwed(t.target_jar) == 0.0
        # Screwed onto the distractor: closed, but the wrong jar.
        other = w.body_pose(t.distractor_jar)[0]
        _place(w, "lid", [other[0], other[1], jar.LID_SEATED_Z + 0.0005])
        _turn(w, "lid", -np.deg2rad(120.0))
        assert t.closed(w, t.distractor_jar) and not t.success(w)
        # Turned on the table where it started: not on the jar.
        _place(w, "lid", [start[0], start[1], jar.LID_ON_TABLE_Z + 0.0005])
        _turn(w, "lid", -np.deg2rad(120.0))
        assert t.screwed(t.target_jar) == 0.0 and not t.success(w)


def test_light_bulb_needs_the_named_bulb_screwed_into_the_dock():
    with task_scene(LightBulbIn, 8, seed=2) as (t, w):
        dock = w.body_pose("lamp_stand")[0]
        seat = [dock[0], dock[1], lamp.BULB_SEATED_Z + 0.0005]
        _place(w, t.distractor_bulb, seat)
        _turn(w, t.distractor_bulb, -np.deg2rad(120.0))
        assert t.screwed_in(w, t.distractor_bulb) and not t.success(w), "the distractor's bulb does not count"
        _place(w, t.distractor_bulb, [dock[0] + 0.2, dock[1], 0.3], settle=1)
        _place(w, t.target_bulb, seat)
        assert t.seated(w, t.target_bulb) and not t.success(w), "seated without a turn is not screwed in"
        _turn(w, t.target_bulb, -np.deg2rad(100.0))
        assert t.success(w)
        # Lifted out of the dock: no longer in, and the turn is forgotten.
        _place(w, t.target_bulb, [dock[0], dock[1], lamp.DOCK_RIM + lamp.CAP_BELOW_ORIGIN + 0.01], settle=1)
        assert t.screwed(t.target_bulb) == 0.0 and not t.success(w)


def test_square_ring_counts_only_around_the_named_spoke():
    with task_scene(InsertOntoSquarePeg, 2, seed=5) as (t, w):
        low = spokes.BASE_TOP + spokes.RING_HEIGHT / 2 + 0.001
        for c in t.spoke_colors:
            xy = w.body_pose(f"{c}_spoke")[0]
            _place(w, "square_ring", [xy[0], xy[1], low], yaw=t.platform_yaw)
            assert t.ring_on(w, f"{c}_spoke")
            assert t.success(w) == (c == t.color)
        named = w.body_pose(t.target_spoke)[0]
        # Resting on top of the spoke (not over it), or on the table beside it: not on it.
        _place(w, "square_ring", [named[0], named[1], spokes.SPOKE_TOP + spokes.RING_HEIGHT / 2 + 0.001],
               yaw=t.platform_yaw + np.pi / 4)
        assert not t.success(w)
        _place(w, "square_ring", [0.35, 0.3, spokes.RING_HEIGHT / 2 + 0.001])
        assert not t.success(w)


def _run_oracle(name: str, seed: int, hold_at_end: bool = False):
    """Run the oracle of ``seed`` in its seeded episode and yield (task, world, waypoints) at the
    end, the world still open (close the generator to close it). ``hold_at_end``: execute the
    release waypoint with the gripper kept closed, yield, then open it and yield again."""
    with seeded_episode(name, seed, SimConfig()) as (task, variation, world, executor):
        wps = []
        for wp in task.oracle(world):
            wps.append(wp)
            if hold_at_end and wp.gripper_open and len(wps) > 2 and not wps[-2].gripper_open:
                # The release waypoint, executed with the gripper kept closed.
                executor.move_to(wp.position, wp.quaternion, False, wp.ignore_collisions)
                yield task, world, wps
                executor.set_gripper(True)
                yield task, world, wps
                return
            executor.execute(wp)
        yield task, world, wps


def test_close_jar_oracle_screws_the_lid_on():
    run = _run_oracle("close_jar", 4)
    try:
        task, world, wps = next(run)
        assert len(wps) == 6
        assert task.lid_seated_on(world, task.target_jar) and task.screwed(task.target_jar) >= np.deg2rad(90)
        assert not world.grasped_bodies() and task.success(world)
    finally:
        run.close()


def test_light_bulb_oracle_counts_only_after_letting_go():
    run = _run_oracle("light_bulb_in", 6, hold_at_end=True)
    try:
        task, world, wps = next(run)
        assert task.screwed_in(world, task.target_bulb) and world.is_grasping(task.target_bulb)
        assert not task.success(world), "a bulb still held is not screwed in"
        task, world, wps = next(run)
        assert task.success(world)
        distractor = world.body_pose(task.distractor_bulb)[0]
        holder = world.body_pose(f"{task.distractor}_holder")[0]
        assert np.linalg.norm(distractor[:2] - holder[:2]) < 0.004, "the other bulb stays in its holder"
    finally:
        run.close()


def test_peg_oracle_drops_the_ring_down_the_named_spoke():
    run = _run_oracle("insert_onto_square_peg", 7)
    try:
        task, world, wps = next(run)
        ring = world.body_pose("square_ring")[0]
        assert task.success(world)
        assert ring[2] == pytest.approx(spokes.BASE_TOP + spokes.RING_HEIGHT / 2, abs=0.004), "down on the base"
    finally:
        run.close()
