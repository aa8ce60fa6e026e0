"""SE(3) training augmentation (paper Appendix E): a random translation and a yaw about world z,
applied identically to the point cloud and to the target keyframe pose.

The transform (world frame, metres)::

    p' = R_yaw @ (p - c) + c + t          for every point and for the target position
    q' = q_yaw (x) q                      target orientation, rotated in the WORLD frame

with ``t ~ U(-translation, +translation)^3`` (0.125 m per axis by default), ``yaw = k * yaw_step``
for an integer ``k`` uniform in ``[-yaw/step, +yaw/step]`` (+-45 deg in 5 deg steps: 19 values),
and the rotation centre ``c`` the centre of ``bounds`` (``rotation_center="scene"``, default) or the
target position (``"target"``, which is what the reference does). Because one rigid transform is
applied to everything, the target stays attached to the same physical point of the scene, and its
gripper axes turn with the scene (tests/test_augmentation.py checks a marker triad in the cloud).

A draw whose perturbed target position leaves ``bounds`` (closed box) is rejected and redrawn, up
to ``max_tries`` times; if every draw fails the sample is returned unaugmented (identity) and
``info.gave_up`` is True. Deterministic for a given ``np.random.Generator`` state.

What the reference does (peract ``voxel/augmentation.py``, checked against its source)
    * It rotates about the *target (keyframe gripper) position*, not the scene centre: the points are
      shifted so the target is the origin, rotated, then shifted back plus ``t``. The target position
      therefore only moves by ``t``. Our default rotates about the scene centre, so the target also
      moves on a circle; both are rigid motions of the whole scene.
    * The translation range is ``trans_aug_range * (bounds extent)``; 0.125 with 1 m bounds gives
      the same +-0.125 m as here.
    * It rotates the points as row vectors ``p @ R`` = ``R^T p`` (by -yaw) but the label as
      ``T_gripper @ R`` (by +yaw about the *gripper's own* z axis). For a straight-down gripper
      (gripper z = -world z) these coincide (both -yaw about world z), which is why the bug is
      mostly harmless for top-down tasks; for any tilted or sideways grasp the label and the scene
      disagree. Here the label is ``q_yaw (x) q`` (world frame).
    * It clamps the perturbed translation to the bounds and raises after 100 failed tries; here the
      sample is returned unaugmented and the caller is told via ``info``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from peract_data.geometry import quat_multiply, quat_normalize
from peract_data.scene import SCENE_BOUNDS


@dataclass(frozen=True)
class AugmentConfig:
    translation: float = 0.125
    """Uniform +- translation per axis, metres."""
    yaw_degrees: float = 45.0
    """Uniform +- yaw about world z, degrees, drawn on a grid of ``yaw_step_degrees``."""
    yaw_step_degrees: float = 5.0
    """Grid of the yaw draws, degrees (the rotation bins' 5 degrees)."""
    max_tries: int = 100
    """Draws before giving up and returning the sample unaugmented."""
    rotation_center: str = "scene"
    """"scene": rotate about the vertical axis through the bounds centre; "target": through the
    target position (the reference's choice)."""

    def __post_init__(self):
        if self.rotation_center not in ("scene", "target"):
            raise ValueError(f"rotation_center must be 'scene' or 'target', got {self.rotation_center!r}")
        ranges = (self.translation, self.yaw_degrees, self.yaw_step_degrees)
        if not all(math.isfinite(x) for x in ranges) or self.translation < 0 or self.yaw_degrees < 0 \
                or self.yaw_step_degrees <= 0 or self.max_tries < 1:
            raise ValueError(f"invalid augmentation config {self}")


@dataclass
class AugmentInfo:
    tries: int
    """Draws made (1 = the first was accepted)."""
    gave_up: bool
    """True if no draw kept the target inside the bounds: the sample was returned unaugmented."""
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Applied translation t (metres; zeros when gave_up)."""
    yaw_degrees: float = 0.0
    """Applied yaw (a multiple of yaw_step_degrees; 0 when gave_up)."""
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Rotation centre c."""

    @property
    def matrix(self) -> np.ndarray:
        """The applied 4x4 world-frame transform: p' = M @ [p, 1]."""
        R = yaw_matrix(np.radians(self.yaw_degrees))
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = self.center + self.translation - R @ self.center
        return M


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quaternion(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw / 2.0), np.cos(yaw / 2.0)])


def transform_points(points, R: np.ndarray, center: np.ndarray, t: np.ndarray):
    """``R @ (p - c) + c + t`` for (..., 3) numpy or torch points (type, dtype, device kept)."""
    if isinstance(points, torch.Tensor):
        dt = points.dtype if points.is_floating_point() else torch.float32
        Rt = torch.as_tensor(R, dtype=dt, device=points.device)
        c = torch.as_tensor(center, dtype=dt, device=points.device)
        off = torch.as_tensor(center + t, dtype=dt, device=points.device)
        return (points.to(dt) - c) @ Rt.T + off
    p = np.asarray(points)
    dt = p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64
    return ((p.astype(np.float64) - center) @ R.T + (center + t)).astype(dt)


def augment_sample(points, target_position, target_quaternion, rng: np.random.Generator,
                   config: AugmentConfig = AugmentConfig(), bounds=SCENE_BOUNDS):
    """Apply one random translation + yaw to ``points`` (..., 3; numpy or torch) and the target pose.

    Returns ``(points', position' (3,), quaternion' xyzw (4,), info: AugmentInfo)``. ``points'`` has
    the type, dtype and device of ``points``. See the module docstring for the transform.
    """
    b = np.asarray(bounds, np.float64).reshape(6)
    lo, hi = b[:3], b[3:]
    pos = np.asarray(target_position, np.float64).reshape(3)
    quat = quat_normalize(np.asarray(target_quaternion, np.float64).reshape(4))
    center = (lo + hi) / 2.0 if config.rotation_center == "scene" else pos.copy()
    steps = int(np.floor(config.yaw_degrees / config.yaw_step_degrees + 1e-9))  # 45 / 5 -> k in [-9, 9]

    for attempt in range(1, config.max_tries + 1):
        t = rng.uniform(-config.translation, config.translation, size=3)
        k = int(rng.integers(-steps, steps, endpoint=True)) if steps > 0 else 0
        yaw_deg = k * config.yaw_step_degrees
        R = yaw_matrix(np.radians(yaw_deg))
        new_pos = R @ (pos - center) + center + t
        if np.all(new_pos >= lo) and np.all(new_pos <= hi):
            new_quat = quat_multiply(yaw_quaternion(np.radians(yaw_deg)), quat)
            new_quat = new_quat / np.linalg.norm(new_quat)
            if new_quat[3] < 0:
                new_quat = -new_quat
            new_points = transform_points(points, R, center, t)
            info = AugmentInfo(tries=attempt, gave_up=False, translation=t, yaw_degrees=float(yaw_deg),
                               center=center)
            return new_points, new_pos, new_quat, info

    info = AugmentInfo(tries=config.max_tries, gave_up=True, center=center)
    same = points.clone() if isinstance(points, torch.Tensor) else np.array(points, copy=True)
    return same, pos.copy(), quat.copy(), info
