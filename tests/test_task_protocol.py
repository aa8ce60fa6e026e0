"""The task protocol (peract_data/tasks/base.py), checked on every registered task: a task added
to ``TASKS`` gets these tests without writing any. The task's own behaviour (its physics, what
counts as success, what its variations mean, its oracle's waypoint structure) is tested in its
``test_tasks_*.py`` file.

- the variation range: ``num_variations >= 1``; a variation outside ``0..num_variations - 1`` is
  refused with ValueError by ``check_variation``, ``goal`` and ``reset``;
- the goal strings: every variation has a non-empty instruction, the template filled in (its
  fixed words, in order, and no blank left), distinct across variations when the template has a
  blank;
- reset is deterministic: the same (variation, seed) rebuilds the same scene (object poses, joints,
  appearance) and the same first recorded frame; another seed builds another scene; no scene is
  solved right after reset;
- the oracle succeeds on one seed: the demo passes the success check, its waypoints lie in the
  workspace, it ends on a motion, and the keyframe heuristic finds its waypoints again.
"""
from __future__ import annotations

import re

import numpy as np
import pybullet as p
import pytest

from peract_data.keyframes import discover_keyframes
from peract_data.episodes import record_demo, seeded_episode, variation_for_seed
from peract_data.sim.recorder import FrameRecorder
from peract_data.scene import SCENE_BOUNDS
from peract_data.sim.world import SimConfig, World
from peract_data.tasks import TASKS
from peract_data.tasks.base import Task, fill_template

NAMES = sorted(TASKS)

# The seed whose oracle demo test_oracle_succeeds records: 0 unless a task's seed 0 is a known
# failure (the generate stage retries failed seeds; this test wants one that succeeds).
ORACLE_SEED: dict[str, int] = {}


def test_tasks_are_registered():
    assert NAMES, "no task discovered under peract_data/tasks/"
    for name, cls in TASKS.items():
        assert cls.name == name


class _NoWorld:
    """Stands in for the world where a task must not touch it."""

    def __getattr__(self, attr):
        raise AssertionError(f"reset used world.{attr} before refusing the variation")


@pytest.mark.parametrize("name", NAMES)
def test_variation_range(name):
    cls = TASKS[name]
    n = cls.num_variations
    assert isinstance(n, int) and n >= 1
    for v in (0, n - 1):
        cls.check_variation(v)
    task = cls()
    for bad in (-1, n, n + 7):
        with pytest.raises(ValueError):
            cls.check_variation(bad)
        with pytest.raises(ValueError):
            task.goal(bad)
    for bad in (-1, n):  # refused before anything is built
        with pytest.raises(ValueError):
            task.reset(_NoWorld(), bad, np.random.default_rng(0))
    # The seed picks the variation of a demo (and of an evaluation episode): always in range.
    assert all(0 <= variation_for_seed(cls, s)[0] < n for s in range(100))


def test_variation_words_give_the_goal_and_the_variation_count():
    class TwoBlanks(Task):
        name = "two_blanks"
        template = "put the ___ on the ___"
        variation_words = (("cup", "plate"), ("fork", "tray"))

    assert TwoBlanks.num_variations == 2 and TwoBlanks().goal(1) == "put the fork on the tray"
    with pytest.raises(ValueError):
        TwoBlanks().goal(2)
    with pytest.raises(TypeError, match="3 variations but 2 variation_words"):
        type("Miscounted", (Task,), {"name": "miscounted", "template": "a ___", "num_variations": 3,
                                     "variation_words": ("x", "y")})
    with pytest.raises(ValueError, match="2 blanks"):
        fill_template("a ___ and a ___", "x")


def _fixed_words(template: str) -> list[str]:
    """The template's words outside its blanks (``___``) and outside its optional ``[...]`` parts."""
    return [w for w in re.sub(r"\[[^\]]*\]", " ", template).replace(",", " ").split() if w != "___"]


def _is_subsequence(words: list[str], of: list[str]) -> bool:
    it = iter(of)
    return all(w in it for w in words)


@pytest.mark.parametrize("name", NAMES)
def test_goal_for_every_variation(name):
    cls = TASKS[name]
    assert isinstance(cls.template, str) and cls.template.strip()
    fixed = _fixed_words(cls.template)
    task = cls()
    goals = [task.goal(v) for v in range(cls.num_variations)]
    for v, g in enumerate(goals):
        assert isinstance(g, str) and g.strip() == g and g, f"variation {v}: empty goal {g!r}"
        assert "___" not in g and "[" not in g, f"variation {v}: blank left in {g!r}"
        assert _is_subsequence(fixed, g.replace(",", " ").split()), \
            f"variation {v}: {g!r} does not follow the template {cls.template!r}"
    if "___" in cls.template:
        assert len(set(goals)) == len(goals), "every variation has its own instruction"


def _scene_state(world: World) -> dict:
    """Every body's base pose, joint positions and velocities (the drawers' slides, the tap's
    handles, the buttons' caps, the robot's joints) and appearance (the colours, sizes and meshes
    the cameras see): the whole scene."""
    state = {}
    for name, info in world.bodies.items():
        b, c = info.body_id, world.client
        pos, quat = p.getBasePositionAndOrientation(b, physicsClientId=c)
        joints = [p.getJointState(b, j, physicsClientId=c)[:2] for j in range(p.getNumJoints(b, physicsClientId=c))]
        state[name] = (tuple(pos), tuple(quat), tuple(joints), tuple(p.getVisualShapeData(b, physicsClientId=c)))
    return state


def _start(name: str, seed: int, variation: int) -> tuple[dict, dict[str, np.ndarray], bool]:
    """The settled scene of (variation, seed) as a demo starts it: its state, its first recorded
    frame without the images (the robot's state; what the cameras draw follows from the scene's
    state) and whether it already counts as solved."""
    with seeded_episode(name, seed, SimConfig(), variation) as (task, _, world, executor):
        recorder = FrameRecorder(world, executor, cameras=None)
        recorder.capture()
        return _scene_state(world), recorder.arrays(), bool(task.success(world))


@pytest.mark.parametrize("name", NAMES)
def test_reset_is_deterministic(name):
    variation = min(1, TASKS[name].num_variations - 1)
    state, frame, solved = _start(name, 7, variation)
    assert not solved, "the scene counts as solved right after reset"
    state_again, frame_again, _ = _start(name, 7, variation)
    assert state_again == state
    assert frame_again.keys() == frame.keys()
    for k in frame:
        assert np.array_equal(frame_again[k], frame[k]), k
    other, _, _ = _start(name, 8, variation)
    assert other != state, "another seed builds the same scene"


@pytest.mark.parametrize("name", NAMES)
def test_oracle_succeeds(name):
    seed = ORACLE_SEED.get(name, 0)
    task = TASKS[name]()
    ep = record_demo(name, seed, render=False)  # raises DemoFailure unless the success check passes
    assert ep.success and ep.task == name and ep.seed == seed
    assert ep.variation == variation_for_seed(type(task), seed)[0]
    assert ep.goal == task.goal(ep.variation)
    assert len(ep.waypoints) >= 1
    wp = np.array([w.position for w in ep.waypoints])
    lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
    assert np.all(wp >= lo) and np.all(wp <= hi), wp
    assert np.allclose([np.linalg.norm(w.quaternion) for w in ep.waypoints], 1.0, atol=1e-6)
    if len(ep.waypoints) >= 2:  # ends on a motion, not on a gripper change
        assert ep.waypoints[-1].gripper_open == ep.waypoints[-2].gripper_open
    kf = discover_keyframes(ep.frames["joint_velocities"], ep.frames["gripper_open"])
    assert len(kf) == len(wp)
    assert np.all(np.linalg.norm(ep.frames["gripper_pose"][kf, :3] - wp, axis=1) <= 0.01)
