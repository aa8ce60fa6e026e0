"""SE(3) augmentation: one world-frame rigid transform for the cloud and the target pose."""
import numpy as np
import pytest
import torch

from peract_data.augmentation import AugmentConfig, augment_sample, yaw_quaternion
from peract_data.geometry import quat_angle_between, quat_from_axis_angle, quat_multiply, quat_to_matrix, top_down_quat
from peract_data.scene import SCENE_BOUNDS

LO, HI = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
MARKERS = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]])   # target frame triad


def _tilted_quat():
    """A tilted, non-top-down grasp orientation: 40 deg about x, 30 about y, 20 about z."""
    q = quat_from_axis_angle([1, 0, 0], np.radians(40))
    q = quat_multiply(quat_from_axis_angle([0, 1, 0], np.radians(30)), q)
    return quat_multiply(quat_from_axis_angle([0, 0, 1], np.radians(20)), q)


def _cloud_with_markers(pos, quat, rng, n=2000):
    """Random scene points plus a triad marking the target frame (last 4 points)."""
    scene = rng.uniform(LO, HI, (n, 3))
    markers = pos + MARKERS @ quat_to_matrix(quat).T
    return np.concatenate([scene, markers])


def test_determinism_per_seed():
    pos, quat = np.array([0.5, 0.1, 0.2]), _tilted_quat()
    pts = _cloud_with_markers(pos, quat, np.random.default_rng(0))
    a = augment_sample(pts, pos, quat, np.random.default_rng(7))
    b = augment_sample(pts, pos, quat, np.random.default_rng(7))
    c = augment_sample(pts, pos, quat, np.random.default_rng(8))
    for x, y in zip(a[:3], b[:3]):
        assert np.array_equal(x, y)
    assert a[3].yaw_degrees == b[3].yaw_degrees and a[3].tries == b[3].tries
    assert not np.array_equal(a[1], c[1])


@pytest.mark.parametrize("center", ["scene", "target"])
def test_target_stays_attached_to_the_cloud(center):
    """The marker triad (target position + its gripper axes, as points of the cloud) moves exactly
    with the augmented target pose: position and orientation are consistent with the scene."""
    rng = np.random.default_rng(1)
    cfg = AugmentConfig(rotation_center=center)
    for _ in range(50):
        pos = rng.uniform(LO + 0.2, HI - 0.2)
        quat = _tilted_quat() if rng.random() < 0.5 else quat_multiply(yaw_quaternion(rng.uniform(-3, 3)), _tilted_quat())
        pts = _cloud_with_markers(pos, quat, rng)
        pts2, pos2, quat2, info = augment_sample(pts, pos, quat, rng, cfg)
        assert not info.gave_up
        expect = pos2 + MARKERS @ quat_to_matrix(quat2).T
        np.testing.assert_allclose(pts2[-4:], expect, atol=1e-9)
        # the whole cloud moved rigidly, by the transform that info reports
        M = info.matrix
        np.testing.assert_allclose(pts2, pts @ M[:3, :3].T + M[:3, 3], atol=1e-9)
        if center == "target":
            np.testing.assert_allclose(pos2, pos + info.translation, atol=1e-12)


def test_buggy_gripper_frame_composition_fails_the_attachment_test():
    """The reference rotated the label in the gripper frame (q * q_yaw). For a tilted grasp that
    is a different orientation from the world-frame q_yaw * q, and the marker test would catch it."""
    q = _tilted_quat()
    qy = yaw_quaternion(np.radians(30))
    world, gripper = quat_multiply(qy, q), quat_multiply(q, qy)
    assert quat_angle_between(world, gripper) > np.radians(10)
    pos = np.array([0.45, 0.0, 0.3])
    pts = _cloud_with_markers(pos, q, np.random.default_rng(2))
    cfg = AugmentConfig(translation=0.0)
    rng = np.random.default_rng(3)
    while True:                                                       # find a draw with non-zero yaw
        pts2, pos2, quat2, info = augment_sample(pts, pos, q, rng, cfg)
        if info.yaw_degrees != 0:
            break
    buggy = quat_multiply(q, yaw_quaternion(np.radians(info.yaw_degrees)))
    buggy_markers = pos2 + MARKERS @ quat_to_matrix(buggy).T
    assert np.abs(pts2[-4:] - buggy_markers).max() > 0.005
    # For a straight-down gripper (gripper z = -world z), q * q_yaw(a) = q_yaw(-a) * q: the
    # reference's label matched its points, which it rotated by -yaw (p @ R = R^T p).
    qd = top_down_quat(0.3)
    assert quat_angle_between(quat_multiply(qd, qy), quat_multiply(yaw_quaternion(np.radians(-30)), qd)) < 1e-9


def test_yaw_multiples_of_step_and_ranges():
    rng = np.random.default_rng(4)
    pos, quat = np.array([0.45, 0.0, 0.45]), np.array([0, 0, 0, 1.0])
    yaws, ts = [], []
    for _ in range(400):
        _, pos2, quat2, info = augment_sample(np.zeros((1, 3)), pos, quat, rng)
        yaws.append(info.yaw_degrees)
        ts.append(info.translation)
        # identity orientation -> pure yaw about world z by exactly info.yaw_degrees
        assert quat_angle_between(quat2, yaw_quaternion(np.radians(info.yaw_degrees))) < 1e-9
        assert np.all(pos2 >= LO) and np.all(pos2 <= HI)
    yaws = np.array(yaws)
    assert np.all(np.abs(yaws / 5.0 - np.round(yaws / 5.0)) < 1e-12)
    assert yaws.min() == -45 and yaws.max() == 45 and len(set(yaws)) == 19
    assert np.abs(np.array(ts)).max() <= 0.125


def test_target_stays_inside_bounds_and_retries():
    rng = np.random.default_rng(5)
    pos = HI - 0.01                                                   # near a corner: many rejections
    tries = []
    for _ in range(200):
        _, pos2, _, info = augment_sample(np.zeros((1, 3)), pos, [0, 0, 0, 1.0], rng)
        assert not info.gave_up
        assert np.all(pos2 >= LO) and np.all(pos2 <= HI)
        tries.append(info.tries)
    assert max(tries) > 1


def test_gives_up_and_returns_unaugmented():
    rng = np.random.default_rng(6)
    pos = HI + 0.5                                                    # cannot be brought inside
    pts = np.random.default_rng(0).uniform(LO, HI, (10, 3))
    pts2, pos2, quat2, info = augment_sample(pts, pos, [0, 0, 0, 1.0], rng, AugmentConfig(max_tries=7))
    assert info.gave_up and info.tries == 7 and info.yaw_degrees == 0
    assert np.array_equal(pts2, pts) and np.array_equal(pos2, pos) and np.allclose(quat2, [0, 0, 0, 1])
    assert pts2 is not pts


def test_torch_points_keep_type_dtype_device():
    rng = np.random.default_rng(7)
    pos, quat = np.array([0.5, 0.0, 0.3]), _tilted_quat()
    pts_np = _cloud_with_markers(pos, quat, np.random.default_rng(1)).astype(np.float32)
    out_t = augment_sample(torch.from_numpy(pts_np), pos, quat, np.random.default_rng(9))
    out_n = augment_sample(pts_np, pos, quat, np.random.default_rng(9))
    assert isinstance(out_t[0], torch.Tensor) and out_t[0].dtype == torch.float32
    assert out_n[0].dtype == np.float32
    np.testing.assert_allclose(out_t[0].numpy(), out_n[0], atol=1e-5)
    assert np.array_equal(out_t[1], out_n[1])
    # (B, N, 3)-shaped clouds work too
    out = augment_sample(torch.from_numpy(pts_np).view(1, -1, 3), pos, quat, rng)
    assert out[0].shape == (1, len(pts_np), 3)


def test_config_validation():
    with pytest.raises(ValueError):
        AugmentConfig(rotation_center="gripper")
    with pytest.raises(ValueError):
        AugmentConfig(max_tries=0)
    cfg = AugmentConfig(yaw_degrees=0.0, translation=0.0)
    pts = np.ones((3, 3)) * 0.3
    pts2, pos2, quat2, info = augment_sample(pts, [0.3, 0.3, 0.3], [0, 0, 0, 1.0], np.random.default_rng(0), cfg)
    assert info.tries == 1 and info.yaw_degrees == 0 and np.allclose(pts2, pts)
