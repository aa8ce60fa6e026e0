"""turn_tap and push_buttons: goals, scene construction, the oracle's waypoints and the success
checks rejecting wrong outcomes. The task protocol (variation range, goals, determinism, oracle
success) is in test_task_protocol.py."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.episodes import record_demo, variation_for_seed
from peract_data.scene import SCENE_BOUNDS
from peract_data.tasks import TASKS
from peract_data.tasks.assets import buttons, tap
from peract_data.tasks.push_buttons import PushButtons, sequence
from peract_data.tasks.turn_tap import TurnTap

from task_helpers import make_scene, task_scene

TASK_NAMES = ("turn_tap", "push_buttons")


def _seed_for_variation(task_cls, variation: int) -> int:
    return next(s for s in range(1000) if variation_for_seed(task_cls, s)[0] == variation)


def test_registered():
    assert TASKS["turn_tap"] is TurnTap and TASKS["push_buttons"] is PushButtons
    assert TurnTap.num_variations == 2 and PushButtons.num_variations == 50


def test_goals():
    t = TurnTap()
    assert [t.goal(v) for v in range(2)] == ["turn left tap", "turn right tap"]
    b = PushButtons()
    assert b.goal(0) == "push the red button"
    assert b.goal(1) == "push the maroon button, then the magenta button"
    assert b.goal(2) == "push the lime button, then the silver button, then the violet button"


def test_button_sequences_are_distinct_and_mixed():
    seqs = [tuple(sequence(v)) for v in range(PushButtons.num_variations)]
    assert len(set(seqs)) == 50
    assert all(len(set(s)) == len(s) for s in seqs)
    assert {len(s) for s in seqs} == {1, 2, 3}
    assert len({s[0] for s in seqs}) == 20


@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_variation_builds_in_bounds(name):
    cls = TASKS[name]
    lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
    for v in range(cls.num_variations):
        with task_scene(cls, v, seed=v) as (task, world):
            assert not task.success(world)
            for n, info in world.bodies.items():
                if n in ("table", "robot"):
                    continue
                a, b = p.getAABB(info.body_id, -1, physicsClientId=world.client)
                assert np.all(np.array(a)[:2] >= lo[:2]) and np.all(np.array(b) <= hi), n
            if name == "push_buttons":
                colors = list(task.button_names)
                assert len(colors) == 3 and len(set(colors)) == 3
                assert set(sequence(v)) <= set(colors)


# Seed 0 of each is test_task_protocol.py's oracle demo (success, waypoints in the workspace,
# keyframes found again); here seed 1 and its waypoint count.
@pytest.mark.parametrize("name", TASK_NAMES)
def test_oracle_waypoints(name):
    # turn_tap: close on the handle, turn it; push_buttons: above each button, press it.
    ep = record_demo(name, 1, render=False)  # raises DemoFailure unless success() holds
    assert len(ep.waypoints) == (2 if name == "turn_tap" else 2 * len(sequence(ep.variation)))


def test_turn_tap_rejects_the_wrong_handle():
    for v, side in enumerate(("left", "right")):
        task, world = make_scene(TurnTap, v, seed=3)
        body = world.bodies["faucet"].body_id
        other = "right" if side == "left" else "left"
        p.resetJointState(body, tap.JOINT_INDEX[other], np.deg2rad(120), physicsClientId=world.client)
        world.step(10)
        assert not task.success(world), "turning the other handle must not count"
        p.resetJointState(body, tap.JOINT_INDEX[side], np.deg2rad(-80), physicsClientId=world.client)
        world.step(10)
        assert not task.success(world), "80 degrees is not enough"
        p.resetJointState(body, tap.JOINT_INDEX[side], np.deg2rad(-95), physicsClientId=world.client)
        world.step(10)
        assert task.success(world)
        world.close()


def test_left_is_the_faucets_left():
    # At any faucet yaw the left handle lies on the faucet's +y side (its left seen from the front).
    task, world = make_scene(TurnTap, 0, seed=5)
    pos, quat = world.body_pose("faucet")
    rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    faucet_y = rot[:, 1]
    assert (task.handle_axis(world, "left") - pos) @ faucet_y > 0.1
    assert (task.handle_axis(world, "right") - pos) @ faucet_y < -0.1
    world.close()


def _press_by_hand(task, world, color):
    body = world.bodies[task.button_names[color]].body_id
    p.resetJointState(body, buttons.CAP_JOINT, -buttons.CAP_TRAVEL * 0.8, physicsClientId=world.client)
    world.step(1)
    world.step(120)  # the spring motor brings the cap back up
    assert world.joint_position(task.button_names[color], buttons.CAP_JOINT) > -buttons.RELEASE_THRESHOLD


def test_push_buttons_order_and_distractors():
    v = 2  # three buttons: lime, silver, violet
    target = sequence(v)
    task, world = make_scene(PushButtons, v, seed=4)
    assert task.presses == []
    for c in (target[1], target[0], target[2]):
        _press_by_hand(task, world, c)
    assert not task.success(world), "wrong order"
    world.close()

    v = 0  # one button (red) and two distractors
    task, world = make_scene(PushButtons, v, seed=4)
    distractor = next(c for c in task.button_names if c not in sequence(v))
    _press_by_hand(task, world, distractor)
    _press_by_hand(task, world, "red")
    assert not task.success(world), "a distractor pressed first"
    world.close()

    task, world = make_scene(PushButtons, 1, seed=4)
    for c in sequence(1):
        _press_by_hand(task, world, c)
    _press_by_hand(task, world, sequence(1)[0])  # pressing again later is harmless
    assert task.success(world)
    world.close()


def test_push_buttons_partial_sequence_fails():
    task, world = make_scene(PushButtons, 5, seed=9)  # three buttons
    for c in sequence(5)[:2]:
        _press_by_hand(task, world, c)
    assert not task.success(world)
    world.close()
