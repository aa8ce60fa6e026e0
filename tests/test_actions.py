"""Action discretisation: voxel translation, 5-degree Euler bins, flags; round-trip error bounds."""
import numpy as np
import pytest

from peract_data.actions import (
    ActionSpace, DiscreteAction, continuous, discretize, euler_xyz_to_quat, quat_to_euler_xyz,
    quaternion_to_rotation_bins, rotation_bins_to_quaternion,
)
from peract_data.geometry import quat_angle_between, quat_from_axis_angle, quat_multiply, quat_to_matrix, top_down_quat
from peract_data.scene import SCENE_BOUNDS

SPACE = ActionSpace(voxel_size=100)
HALF_BIN = 2.5
# Geodesic bound: sqrt(3)*2.5 = 4.33 deg away from gimbal lock; near pitch +-90 deg roll and yaw
# errors add: sqrt(2.5^2 + (2*2.5)^2) = 5.59 deg (see peract_data/actions.py).
GEODESIC_BOUND = np.hypot(2.5, 5.0) + 1e-6


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _geodesic_deg(a, b):
    d = np.abs(np.sum(a * b, axis=-1)) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(2 * np.arccos(np.clip(d, -1, 1)))


def _angle_diff(a, b):
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def test_space_defaults():
    assert SPACE.bounds == SCENE_BOUNDS and SPACE.voxel_size == 100 and SPACE.rotation_bins == 72
    assert SPACE.rotation_resolution == 5.0
    np.testing.assert_allclose(SPACE.voxel_metres, [0.01, 0.01, 0.01])
    rotations_only = ActionSpace()                  # no grid: the data's or the model's must be given
    assert rotations_only.voxel_size is None and rotations_only.rotation_resolution == 5.0
    with pytest.raises(ValueError, match="no translation grid"):
        discretize([0.4, 0.0, 0.2], [0, 0, 0, 1], 1, 0, rotations_only)


def test_euler_convention_is_extrinsic_xyz():
    """R = Rz(yaw) Ry(pitch) Rx(roll): world-frame x, then y, then z."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        q = euler_xyz_to_quat([r, p, y])
        qx, qy, qz = (quat_from_axis_angle(ax, a) for ax, a in (([1, 0, 0], r), ([0, 1, 0], p), ([0, 0, 1], y)))
        expect = quat_multiply(qz, quat_multiply(qy, qx))
        assert quat_angle_between(q, expect) < 1e-9
        np.testing.assert_allclose(quat_to_euler_xyz(q), [r, p, y], atol=1e-9)


def test_euler_matches_scipy_when_installed():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    q = _random_quats(np.random.default_rng(1), 5000)
    np.testing.assert_allclose(np.degrees(quat_to_euler_xyz(q)), Rotation.from_quat(q).as_euler("xyz", degrees=True),
                               atol=1e-8)
    e = np.random.default_rng(2).uniform(-180, 180, (1000, 3))
    np.testing.assert_allclose(np.abs(np.sum(euler_xyz_to_quat(np.radians(e)) *
                                             Rotation.from_euler("xyz", e, degrees=True).as_quat(), 1)), 1, atol=1e-12)


def test_bins_formula_and_wrap():
    # identity -> (0, 0, 0) deg -> bin 36 on every axis, whose centre is exactly 0 deg
    assert quaternion_to_rotation_bins([0, 0, 0, 1]).tolist() == [36, 36, 36]
    assert np.allclose(rotation_bins_to_quaternion([36, 36, 36]), [0, 0, 0, 1])
    # 180 deg roll: (180 + 180) / 5 = 72 wraps to 0, whose centre is -180 deg = the same rotation
    b = quaternion_to_rotation_bins([1, 0, 0, 0])
    assert b.tolist() == [0, 36, 36]
    assert np.allclose(np.abs(rotation_bins_to_quaternion(b)), [1, 0, 0, 0], atol=1e-12)
    # bins are centred on multiples of 5 deg: angles a little either side of 0 / +-180 / 90 share a
    # bin (with floored bins 0 deg and 180 deg sit on edges and the label flips with noise)
    for roll, pitch, yaw, want in [(179.6, 0.4, 89.7, [0, 36, 54]), (-179.6, -0.4, 90.3, [0, 36, 54]),
                                   (2.4, -2.4, 7.6, [36, 36, 38]), (2.5, 0, -2.5, [37, 36, 36])]:
        q = euler_xyz_to_quat(np.radians([roll, pitch, yaw]))
        assert quaternion_to_rotation_bins(q).tolist() == want, (roll, pitch, yaw)
    # q and -q, and unnormalised q, give the same bins (normalise, w >= 0)
    q = _random_quats(np.random.default_rng(3), 100)
    assert np.array_equal(quaternion_to_rotation_bins(q), quaternion_to_rotation_bins(-3.0 * q))
    assert quaternion_to_rotation_bins(q).min() >= 0 and quaternion_to_rotation_bins(q).max() <= 71
    assert (rotation_bins_to_quaternion([[0, 0, 0]])[..., 3] >= 0).all()


def test_round_trip_translation_and_flags():
    rng = np.random.default_rng(4)
    lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
    for _ in range(500):
        pos = rng.uniform(lo, hi)
        q = _random_quats(rng, 1)[0]
        a = discretize(pos, q, gripper_open=rng.random() > 0.5, ignore_collisions=rng.random() > 0.5, space=SPACE)
        assert all(0 <= t < 100 for t in a.translation) and all(0 <= r < 72 for r in a.rotation)
        p2, q2 = continuous(a, SPACE)
        assert np.all(np.abs(p2 - pos) <= 0.005 + 1e-12)          # half a voxel per coordinate
        assert abs(np.linalg.norm(q2) - 1) < 1e-12 and q2[3] >= 0
        assert DiscreteAction.from_array(a.as_array()) == a
    a = discretize(hi, [0, 0, 0, 1], 1.0, 0.0, SPACE)
    assert a.translation == (99, 99, 99) and a.gripper_open == 1 and a.ignore_collisions == 0
    assert discretize(lo, [0, 0, 0, 1], 0.0, True, SPACE).ignore_collisions == 1
    assert discretize(hi + 1.0, [0, 0, 0, 1], 0, 0, SPACE).translation == (99, 99, 99)    # clipped
    with pytest.raises(ValueError):
        discretize(hi + 0.01, [0, 0, 0, 1], 0, 0, SPACE, clip=False)


def test_rotation_error_random_rotations():
    """Per Euler axis within 2.5 deg of the bin centre; geodesic within 5.59 deg. Prints the maxima."""
    q = _random_quats(np.random.default_rng(5), 100_000)
    bins = quaternion_to_rotation_bins(q, SPACE)
    q2 = rotation_bins_to_quaternion(bins, SPACE)
    e = np.degrees(quat_to_euler_xyz(q))
    centres = bins * 5.0 - 180.0
    assert _angle_diff(e, centres).max() <= HALF_BIN + 1e-9
    geo = _geodesic_deg(q, q2)
    print(f"random rotations: geodesic max {geo.max():.3f} deg, mean {geo.mean():.3f} deg")
    assert geo.max() <= GEODESIC_BOUND
    assert 2.0 < geo.mean() < 2.8


@pytest.mark.parametrize("pitch_sign", [1.0, -1.0])
def test_rotation_error_near_gimbal_lock(pitch_sign):
    """Near pitch = +-90 deg the Euler angles recomputed from the reconstruction can be far from
    the original ones, but the rotation itself stays within the geodesic bound."""
    rng = np.random.default_rng(6)
    n = 20_000
    eul = np.column_stack([rng.uniform(-180, 180, n), pitch_sign * rng.uniform(85, 90, n), rng.uniform(-180, 180, n)])
    eul[:100, 1] = pitch_sign * 90.0                                # exactly locked
    q = euler_xyz_to_quat(np.radians(eul))
    bins = quaternion_to_rotation_bins(q, SPACE)
    q2 = rotation_bins_to_quaternion(bins, SPACE)
    geo = _geodesic_deg(q, q2)
    print(f"pitch {pitch_sign * 90:+.0f}: geodesic max {geo.max():.3f} deg, mean {geo.mean():.3f} deg")
    assert geo.max() <= GEODESIC_BOUND
    assert geo.max() > 4.4                                           # the bound is approached here
    # re-extracting Euler angles from the reconstruction is ill-conditioned near the lock
    per_axis = _angle_diff(np.degrees(quat_to_euler_xyz(q2)), np.degrees(quat_to_euler_xyz(q)))
    assert per_axis.max() > 2.5


def test_top_down_grasps():
    """The common case: straight-down gripper with yaw; pitch 0, roll 180 -> bins (0, 36, yaw bin)."""
    for yaw_deg in range(-180, 180, 7):
        q = top_down_quat(np.radians(yaw_deg))
        a = discretize([0.4, 0.0, 0.2], q, 1, 0, SPACE)
        _, q2 = continuous(a, SPACE)
        assert quat_angle_between(q, q2) <= np.radians(GEODESIC_BOUND)
        R = quat_to_matrix(q2)
        assert R[2, 2] < -0.99                                        # still pointing down


def test_half_turn_is_the_same_grasp_with_the_fingers_swapped():
    from peract_data.actions import half_turn, half_turn_rotation_bins

    rng = np.random.default_rng(3)
    qs = rng.normal(size=(50, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    turned = half_turn(qs)
    for q, t in zip(qs, turned):
        assert quat_angle_between(q, t) == pytest.approx(np.pi)                       # a half turn ...
        # ... about the hand's own z axis: that axis stays where it was, x and y flip
        r, rt = quat_to_matrix(q), quat_to_matrix(t)
        np.testing.assert_allclose(rt[:, 2], r[:, 2], atol=1e-12)
        np.testing.assert_allclose(rt[:, :2], -r[:, :2], atol=1e-12)
        assert quat_angle_between(half_turn(t), q) == pytest.approx(0.0, abs=1e-6)
    # a top-down grasp's half turn is its yaw + 180 deg: yaw bin + 36, roll and pitch kept
    bins = quaternion_to_rotation_bins(top_down_quat(np.radians(20.0)))
    np.testing.assert_array_equal(half_turn_rotation_bins(bins), [bins[0], bins[1], (bins[2] + 36) % 72])
    assert quat_angle_between(half_turn(top_down_quat(0.3)), top_down_quat(0.3 + np.pi)) < 1e-9
