"""PerAct's discrete action space: voxel translation, 3 x 72 Euler bins, gripper open, ignore-collisions.

Translation
    The voxel that contains the tool point (``peract_data.voxels.point_to_voxel_index``: floor of the
    normalised position times V, clipped to the grid); back to metres as the voxel centre, so each
    coordinate comes back within half a voxel (5 mm at 100^3 over 1 m).

Rotation (same convention as the reference, ``utils.quaternion_to_discrete_euler``)
    The xyzw quaternion is normalised and flipped to w >= 0 (q and -q are the same rotation), then
    converted to **extrinsic 'xyz' Euler angles in degrees** - scipy's ``as_euler('xyz')``:
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, i.e. rotate about world x by ``roll``, then world y by
    ``pitch``, then world z by ``yaw``; ``roll, yaw`` in (-180, 180], ``pitch`` in [-90, 90].
    Implemented here without scipy (tests cross-check against scipy where it is installed). At
    gimbal lock (|pitch| = 90 deg) yaw is set to 0 and roll carries the whole remaining angle.
    Bin per axis: ``round((deg + 180) / 5) % 72``, so bins are *centred* on multiples of 5 deg
    (bin 36 = 0 deg, bin 0 = +-180 deg) and back to angles as ``bin * 5 - 180``. The reference
    rounds too. Flooring instead (bins from k*5 to (k+1)*5 deg) puts the angles that oracles and
    people pick most - 0, 90, 180 deg, e.g. a top-down grasp has roll 180 and pitch 0 - on bin
    edges, where sub-degree noise flips the label between neighbours (71 <-> 0, 35 <-> 36) and
    the rotation head is trained on noise. Ties (exactly k*5 + 2.5) round up.

    Error (tests/test_actions.py): every Euler angle is within 2.5 deg of its bin centre (by
    construction). The rotation itself - the geodesic angle between the original and reconstructed
    orientation - is within ``sqrt(3) * 2.5 = 4.33`` deg away from gimbal lock and at most
    ``sqrt(2.5^2 + 5^2) = 5.59`` deg near pitch = +-90 deg, where the roll and yaw errors add up
    (to first order the error rate is ``|w|^2 = dr^2 + dp^2 + dy^2 - 2 sin(pitch) dr dy``). So
    "<= 2.5 deg" holds per Euler axis, not for the rotation as a whole. Recomputing Euler angles
    *from the reconstructed rotation* near gimbal lock can differ from the bin centres by far more
    than 2.5 deg (roll and yaw trade off), but the rotation stays within the geodesic bound:
    compare rotations, not angles.

Gripper and collision flags
    ``gripper_open``: 1 = open. ``ignore_collisions``: 1 = the motion planner ignores collisions
    when moving to this pose (contact moves such as pulling a drawer), 0 = plan around everything
    in the scene. This is the paper's ``a_collide`` / ``Q_collide`` variable; take it from the
    *target* keyframe's action, not from the current frame (a known bug of the reference).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peract_data.errors import ArtifactError
from peract_data.scene import SCENE_BOUNDS
from peract_data.voxels import point_to_voxel_index, voxel_center


ROTATION_CONVENTION = "euler-xyz-centred"
"""Names the rotation-bin convention above; stored in voxels stores and checkpoint contracts so
labels made under another convention (``euler-xyz-floor``: the floored bins of peract <= 0.1.0
before this change) are refused instead of silently decoded 2.5 deg off."""


ROTATION_BINS = 72
"""Bins per Euler axis of the data (72 -> 5 degrees): what the stages discretise with and record."""


LEGACY_ROTATION_CONVENTION = "euler-xyz-floor"
"""What a voxels store or checkpoint without a ``rotation_convention`` field was made with."""


def check_rotation_convention(found: str | None, what: str, fix: str) -> None:
    """Raise ArtifactError (a ValueError) naming ``fix`` when ``found`` (None = legacy) is not this
    code's :data:`ROTATION_CONVENTION`."""
    found = found or LEGACY_ROTATION_CONVENTION
    if found != ROTATION_CONVENTION:
        raise ArtifactError(f"{what} uses rotation bins {found!r}, this peract uses {ROTATION_CONVENTION!r}: {fix}")


@dataclass(frozen=True)
class ActionSpace:
    """Discretisation of PerAct's actions: ``voxel_size``^3 translations over ``bounds`` (metres,
    xyz min then xyz max) and ``rotation_bins`` bins per Euler axis (72 -> 5 degrees)."""

    bounds: tuple[float, float, float, float, float, float] = SCENE_BOUNDS
    voxel_size: int | None = None
    """Voxels per axis of the translation grid: the data's or the model's (None: rotations only)."""
    rotation_bins: int = ROTATION_BINS

    def __post_init__(self):
        if (self.voxel_size is not None and self.voxel_size < 1) or self.rotation_bins < 1:
            raise ValueError("voxel_size and rotation_bins must be positive")

    def require_voxel_size(self) -> int:
        """``voxel_size``; ValueError for a rotations-only space (translations need the grid)."""
        if self.voxel_size is None:
            raise ValueError("this ActionSpace has no translation grid: pass voxel_size (the data's or the model's)")
        return self.voxel_size

    @property
    def rotation_resolution(self) -> float:
        """Degrees per rotation bin."""
        return 360.0 / self.rotation_bins

    @property
    def voxel_metres(self) -> np.ndarray:
        b = np.asarray(self.bounds, np.float64)
        return (b[3:] - b[:3]) / self.require_voxel_size()


@dataclass(frozen=True)
class DiscreteAction:
    """One keyframe action as class indices.

    ``translation``: voxel (i, j, k), x first. ``rotation``: Euler bins (roll, pitch, yaw) of the
    extrinsic 'xyz' convention. ``gripper_open``: 1 = open. ``ignore_collisions``: 1 = move without
    collision avoidance (the paper's "collide" variable).
    """

    translation: tuple[int, int, int]
    rotation: tuple[int, int, int]
    gripper_open: int
    ignore_collisions: int

    def as_array(self) -> np.ndarray:
        """(8,) int64: translation (3), rotation (3), gripper_open, ignore_collisions."""
        return np.array([*self.translation, *self.rotation, self.gripper_open, self.ignore_collisions], np.int64)

    @classmethod
    def from_array(cls, a) -> "DiscreteAction":
        a = [int(x) for x in np.asarray(a).reshape(8)]
        return cls(tuple(a[0:3]), tuple(a[3:6]), a[6], a[7])


# ----------------------------------------------------------------------------------------------
# Quaternion <-> extrinsic xyz Euler (vectorised over leading dims)
# ----------------------------------------------------------------------------------------------

def _canonical(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("zero quaternion")
    q = q / n
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_euler_xyz(q) -> np.ndarray:
    """xyzw quaternion(s) (..., 4) -> extrinsic 'xyz' Euler angles (..., 3) in radians
    (roll, pitch, yaw) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; matches scipy's ``as_euler('xyz')``."""
    x, y, z, w = np.moveaxis(_canonical(q), -1, 0)
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + z * w)
    r20 = 2 * (x * z - y * w)
    r21 = 2 * (y * z + x * w)
    r22 = 1 - 2 * (x * x + y * y)
    r01 = 2 * (x * y - z * w)
    r11 = 1 - 2 * (x * x + z * z)
    cp = np.hypot(r00, r10)
    pitch = np.arctan2(-r20, cp)
    locked = cp < 1e-9
    roll = np.where(locked, np.where(-r20 > 0, np.arctan2(r01, r11), np.arctan2(-r01, r11)),
                    np.arctan2(r21, r22))
    yaw = np.where(locked, 0.0, np.arctan2(r10, r00))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_xyz_to_quat(euler) -> np.ndarray:
    """Extrinsic 'xyz' Euler angles (..., 3) radians -> xyzw quaternion(s) (..., 4) with w >= 0."""
    e = np.asarray(euler, np.float64)
    hr, hp, hy = e[..., 0] / 2, e[..., 1] / 2, e[..., 2] / 2
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    # q = qz(yaw) * qy(pitch) * qx(roll)
    q = np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_rotation_bins(q, space: ActionSpace = ActionSpace()) -> np.ndarray:
    """xyzw quaternion(s) (..., 4) -> int64 Euler bins (..., 3): ``round((deg + 180) / res) % bins``
    (half up, not numpy's half-to-even, so a tie does not depend on the bin's parity)."""
    deg = np.degrees(quat_to_euler_xyz(q))
    res = space.rotation_resolution
    return (np.floor((deg + 180.0) / res + 0.5).astype(np.int64)) % space.rotation_bins


def rotation_bins_to_quaternion(bins, space: ActionSpace = ActionSpace()) -> np.ndarray:
    """Euler bins (..., 3) -> xyzw quaternion(s) (..., 4) of the bin centres, w >= 0."""
    res = space.rotation_resolution
    deg = np.asarray(bins, np.float64) * res - 180.0
    return euler_xyz_to_quat(np.radians(deg))


def half_turn(q) -> np.ndarray:
    """xyzw quaternion(s) (..., 4) turned a half turn about the hand's own z (approach) axis,
    ``q * (0, 0, 1, 0)``, w >= 0: the same grasp for a parallel-jaw gripper, whose fingers swap."""
    x, y, z, w = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return _canonical(np.stack([y, -x, w, -z], axis=-1))


def half_turn_rotation_bins(bins, space: ActionSpace = ActionSpace()) -> np.ndarray:
    """Euler bins (..., 3) of the bin centres' :func:`half_turn` (a top-down grasp's yaw + 180 deg)."""
    return quaternion_to_rotation_bins(half_turn(rotation_bins_to_quaternion(bins, space)), space)


# ----------------------------------------------------------------------------------------------
# Whole actions
# ----------------------------------------------------------------------------------------------

def discretize(position, quaternion_xyzw, gripper_open, ignore_collisions,
               space: ActionSpace, clip: bool = True) -> DiscreteAction:
    """Continuous keyframe action -> :class:`DiscreteAction`.

    ``position`` (3,) metres (the tool point), ``quaternion_xyzw`` (4,), ``gripper_open`` truthy or a
    float (>= 0.5 = open), ``ignore_collisions`` truthy / float (>= 0.5 = ignore). A position outside
    ``space.bounds`` is clipped to the nearest face voxel, or raises ValueError with ``clip=False``.
    """
    pos = np.asarray(position, np.float64).reshape(3)
    b = np.asarray(space.bounds, np.float64)
    if not clip and not (np.all(pos >= b[:3]) and np.all(pos <= b[3:])):
        raise ValueError(f"position {pos.tolist()} is outside the bounds {space.bounds}")
    t = point_to_voxel_index(pos, space.bounds, space.require_voxel_size())
    r = quaternion_to_rotation_bins(np.asarray(quaternion_xyzw, np.float64).reshape(4), space)
    return DiscreteAction(
        translation=tuple(int(v) for v in t),
        rotation=tuple(int(v) for v in r),
        gripper_open=int(float(gripper_open) >= 0.5),
        ignore_collisions=int(float(ignore_collisions) >= 0.5),
    )


def continuous(action: DiscreteAction, space: ActionSpace) -> tuple[np.ndarray, np.ndarray]:
    """:class:`DiscreteAction` -> (position (3,) = voxel centre, quaternion xyzw (4,) of the bin
    centres, w >= 0). The flags are in ``action.gripper_open`` / ``action.ignore_collisions``."""
    pos = voxel_center(np.asarray(action.translation), space.bounds, space.require_voxel_size())
    quat = rotation_bins_to_quaternion(np.asarray(action.rotation), space)
    return pos, quat
