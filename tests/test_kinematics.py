"""Pinocchio kinematics against PyBullet, and IK properties."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.sim.kinematics import (
    IKError,
    PandaKinematics,
    joint_distance,
    panda_urdf_path,
    quat_to_matrix,
    rotation_angle,
)

GRASPTARGET_LINK = 11


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics()


@pytest.fixture(scope="module")
def bullet_panda():
    cid = p.connect(p.DIRECT)
    robot = p.loadURDF(panda_urdf_path(), [0, 0, 0], [0, 0, 0, 1], useFixedBase=True, physicsClientId=cid)
    yield cid, robot
    p.disconnect(cid)


def test_urdf_and_limits(kin):
    assert panda_urdf_path().endswith("franka_panda/panda.urdf")
    assert kin.lower.shape == kin.upper.shape == (7,)
    assert np.all(kin.upper > kin.lower)
    # Joint 4 is always bent and joint 6 nearly one-sided: catches a limit/joint mix-up.
    assert kin.upper[3] <= 0.0 and kin.lower[5] > -0.1


def test_link_11_is_grasptarget(bullet_panda):
    cid, robot = bullet_panda
    assert p.getJointInfo(robot, GRASPTARGET_LINK, physicsClientId=cid)[12].decode() == "panda_grasptarget"


def test_fk_matches_pybullet(kin, bullet_panda):
    cid, robot = bullet_panda
    rng = np.random.default_rng(123)
    for _ in range(30):
        q = rng.uniform(kin.lower, kin.upper)
        for j in range(7):
            p.resetJointState(robot, j, q[j], physicsClientId=cid)
        # [4:6] is the URDF link frame; [0:2] would be the centre of mass.
        state = p.getLinkState(robot, GRASPTARGET_LINK, computeForwardKinematics=True, physicsClientId=cid)
        pos, quat = kin.fk(q)
        assert pos.shape == (3,) and quat.shape == (4,)
        assert np.isclose(np.linalg.norm(quat), 1.0)
        assert np.linalg.norm(pos - np.asarray(state[4])) < 1e-3
        assert np.degrees(rotation_angle(quat_to_matrix(quat), quat_to_matrix(state[5]))) < 0.1


def test_fingers_do_not_move_tool_frame(kin):
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.1, 1.6, 0.7])
    full = kin._full_q(q)
    a = kin._tool_pose(full.copy()).copy()
    full[-2:] = 0.0
    b = kin._tool_pose(full).copy()
    assert np.allclose(a.homogeneous, b.homogeneous, atol=1e-12)


def test_ik_round_trip(kin):
    rng = np.random.default_rng(7)
    for _ in range(25):
        q_true = rng.uniform(kin.lower, kin.upper)
        pos, quat = kin.fk(q_true)
        seed = rng.uniform(kin.lower, kin.upper)
        q = kin.ik(pos, quat, seed)
        assert q.shape == (7,)
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        pos_err, rot_err = kin.pose_error(q, pos, quat)
        assert pos_err <= 1e-3 and rot_err <= 1e-2


def test_ik_near_seed_stays_near(kin):
    rng = np.random.default_rng(11)
    q_true = np.array([0.2, 0.1, -0.3, -2.0, 0.2, 2.0, 0.5])
    pos, quat = kin.fk(q_true)
    seed = q_true + rng.normal(0.0, 0.05, 7)
    q = kin.ik(pos, quat, seed)
    assert joint_distance(q, q_true) < 0.2


def test_ik_accepts_either_quaternion_sign(kin):
    q_true = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8])
    pos, quat = kin.fk(q_true)
    q = kin.ik(pos, -quat, q_true + 0.05)
    assert kin.pose_error(q, pos, quat)[1] <= 1e-2


def test_ik_unreachable_raises(kin):
    with pytest.raises(IKError, match="position error") as info:
        kin.ik([2.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0], np.zeros(7), restarts=5)
    assert info.value.pos_err > 0.5


def test_ik_deterministic(kin):
    q_true = np.array([-1.0, 0.8, 0.5, -1.2, -0.7, 2.5, -1.5])
    pos, quat = kin.fk(q_true)
    seed = np.array([1.5, -1.0, -1.0, -0.3, 1.5, 0.5, 2.0])  # far: needs the restarts
    a = kin.ik(pos, quat, seed)
    b = kin.ik(pos, quat, seed)
    c = PandaKinematics().ik(pos, quat, seed)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    d = kin.ik(pos, quat, seed, rng=np.random.default_rng(0))
    assert np.array_equal(a, d)


def test_ik_rejects_bad_input(kin):
    with pytest.raises(ValueError):
        kin.ik([0.5, 0, 0.5], [0, 0, 0, 0], np.zeros(7))
    with pytest.raises(ValueError):
        kin.fk(np.zeros(6))
