"""OMPL joint-space planning around a PyBullet wall, and straight Cartesian motions."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pybullet as p
import pybullet_data
import pytest

from peract_data.sim.kinematics import PandaKinematics, quat_to_matrix, rotation_angle
from peract_data.sim.planning import (
    PlanningError,
    cartesian_path,
    interpolate_joint_path,
    plan_joint_path,
)

DOWN = [1.0, 0.0, 0.0, 0.0]  # gripper pointing at the floor
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics()


class WallScene:
    """Panda at the origin and a 40 x 2 x 70 cm wall in the plane y = 0 in front of it."""

    def __init__(self):
        self.cid = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        self.robot = p.loadURDF("franka_panda/panda.urdf", [0, 0, 0], [0, 0, 0, 1],
                                useFixedBase=True, physicsClientId=self.cid)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.2, 0.01, 0.35], physicsClientId=self.cid)
        self.wall = p.createMultiBody(0, shape, basePosition=[0.55, 0.0, 0.35], physicsClientId=self.cid)

    def is_valid(self, q: np.ndarray) -> bool:
        for j in range(7):
            p.resetJointState(self.robot, j, float(q[j]), physicsClientId=self.cid)
        return len(p.getClosestPoints(self.robot, self.wall, distance=0.0, physicsClientId=self.cid)) == 0


@pytest.fixture(scope="module")
def scene():
    s = WallScene()
    yield s
    p.disconnect(s.cid)


@pytest.fixture(scope="module")
def wall_problem(kin, scene):
    q_start = kin.ik([0.5, -0.25, 0.2], DOWN, HOME)
    q_goal = kin.ik([0.5, 0.25, 0.2], DOWN, HOME)
    assert scene.is_valid(q_start) and scene.is_valid(q_goal)
    return q_start, q_goal


def test_plan_around_wall_is_collision_free(kin, scene, wall_problem):
    q_start, q_goal = wall_problem
    # The wall really is in the way of the straight joint-space motion.
    straight = interpolate_joint_path([q_start, q_goal], 0.005)
    assert not all(scene.is_valid(q) for q in straight)

    for seed in (0, 1):
        path = plan_joint_path(q_start, q_goal, scene.is_valid, kin.lower, kin.upper, seed=seed)
        assert len(path) >= 3
        assert np.array_equal(path[0], q_start) and np.array_equal(path[-1], q_goal)
        for q in path:
            assert q.shape == (7,) and np.all(q >= kin.lower) and np.all(q <= kin.upper)
        dense = interpolate_joint_path(path, 0.005)
        bad = [i for i, q in enumerate(dense) if not scene.is_valid(q)]
        assert not bad, f"seed {seed}: {len(bad)} of {len(dense)} interpolated configs collide"


def test_straight_line_fast_path(kin):
    calls = []

    def free(q):
        calls.append(q)
        return True

    q_goal = HOME + np.array([0.3, 0.2, -0.1, 0.3, 0.2, -0.2, 0.5])
    path = plan_joint_path(HOME, q_goal, free, kin.lower, kin.upper, seed=0)
    assert len(path) == 2
    assert np.array_equal(path[0], HOME) and np.array_equal(path[1], q_goal)
    # The fast path still checked the segment at the planning resolution (~0.013 rad).
    assert len(calls) > np.linalg.norm(q_goal - HOME) / (0.001 * np.linalg.norm(kin.upper - kin.lower))


def test_plan_deterministic(kin, scene, wall_problem):
    q_start, q_goal = wall_problem
    a = plan_joint_path(q_start, q_goal, scene.is_valid, kin.lower, kin.upper, seed=5)
    b = plan_joint_path(q_start, q_goal, scene.is_valid, kin.lower, kin.upper, seed=5)
    assert len(a) == len(b)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_plan_deterministic_across_processes():
    # A fresh interpreter has OMPL's seed generator untouched; the path must not care.
    code = textwrap.dedent("""
        import numpy as np
        from peract_data.sim.planning import plan_joint_path
        lo, hi = -np.ones(3), np.ones(3)
        ok = lambda q: not (abs(q[0]) < 0.1 and q[1] < 0.8)
        path = plan_joint_path([-0.5, 0, 0], [0.5, 0, 0], ok, lo, hi, seed=42)
        print(repr(np.array(path).tolist()))
    """)
    outs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]
    assert outs[0] == outs[1] and len(eval(outs[0])) >= 3


def test_invalid_goal_and_start_raise(kin, scene, wall_problem):
    q_start, _ = wall_problem
    q_in_wall = kin.ik([0.55, 0.0, 0.3], DOWN, HOME)
    assert not scene.is_valid(q_in_wall)
    with pytest.raises(PlanningError, match="goal configuration is invalid"):
        plan_joint_path(q_start, q_in_wall, scene.is_valid, kin.lower, kin.upper, seed=0)
    with pytest.raises(PlanningError, match="start configuration is invalid"):
        plan_joint_path(q_in_wall, q_start, scene.is_valid, kin.lower, kin.upper, seed=0)
    with pytest.raises(PlanningError, match="outside the joint limits"):
        plan_joint_path(q_start, kin.upper + 0.1, scene.is_valid, kin.lower, kin.upper, seed=0)


def test_no_path_within_budget_raises(kin):
    # Joint 1 may never cross 0: start and goal lie in disconnected halves of the space.
    def barrier(q):
        return not (-0.05 < q[0] < 0.05)

    with pytest.raises(PlanningError, match="no path within 30 iterations"):
        plan_joint_path(HOME - [0.5, 0, 0, 0, 0, 0, 0], HOME + [0.5, 0, 0, 0, 0, 0, 0], barrier,
                        kin.lower, kin.upper, seed=0, max_iterations=30)


def test_checker_exception_propagates(kin):
    def broken(q):
        if q[0] > 0.1:
            raise KeyError("boom")
        return True

    with pytest.raises(KeyError, match="boom"):
        plan_joint_path(HOME, HOME + [0.5, 0, 0, 0, 0, 0, 0], broken, kin.lower, kin.upper, seed=0)


def test_interpolate_joint_path():
    path = [np.zeros(3), np.array([0.1, -0.25, 0.0]), np.array([0.1, -0.25, 0.0]), np.array([1.0, 0.0, 0.0])]
    dense = interpolate_joint_path(path, 0.04)
    assert np.array_equal(dense[0], path[0]) and np.array_equal(dense[-1], path[-1])
    steps = np.abs(np.diff(np.array(dense), axis=0))
    assert steps.max() <= 0.04 + 1e-12
    for q in path:  # original waypoints kept
        assert any(np.array_equal(q, d) for d in dense)
    assert interpolate_joint_path([], 0.1) == []


def _distance_to_segment(x, a, b):
    ab = b - a
    t = np.clip(np.dot(x - a, ab) / np.dot(ab, ab), 0.0, 1.0)
    return np.linalg.norm(x - (a + t * ab))


def test_cartesian_path_follows_line(kin):
    q_start = kin.ik([0.45, -0.2, 0.25], DOWN, HOME)
    p_start, _ = kin.fk(q_start)
    p_goal = np.array([0.55, 0.15, 0.45])
    quat_goal = np.array(p.getQuaternionFromEuler([np.pi, 0.3, 0.6]))
    path = cartesian_path(kin, q_start, p_goal, quat_goal)
    assert len(path) > 10 and np.array_equal(path[0], q_start)
    for q in path:
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        assert _distance_to_segment(kin.fk(q)[0], p_start, p_goal) < 2e-3
    assert max(np.max(np.abs(b - a)) for a, b in zip(path[:-1], path[1:])) <= 0.3
    pos_err, rot_err = kin.pose_error(path[-1], p_goal, quat_goal)
    assert pos_err <= 1e-3 and rot_err <= 1e-2
    # Orientation is interpolated too: halfway in time is roughly halfway in angle.
    r0, r1 = quat_to_matrix(kin.fk(path[0])[1]), quat_to_matrix(quat_goal)
    r_mid = quat_to_matrix(kin.fk(path[len(path) // 2])[1])
    total = rotation_angle(r0, r1)
    assert abs(rotation_angle(r0, r_mid) - total / 2) < 0.1 * total + 0.02


def test_cartesian_path_unreachable_raises(kin):
    with pytest.raises(PlanningError, match="no IK"):
        cartesian_path(kin, HOME, [1.5, 0.0, 0.4], DOWN)
