"""Small rigid-body helpers. Quaternions are xyzw (PyBullet's order) throughout peract."""
from __future__ import annotations

import numpy as np


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return q / np.linalg.norm(q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of xyzw quaternions (apply b first, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    s = np.sin(angle / 2.0)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, np.cos(angle / 2.0)])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = quat_normalize(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quat_angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (rad) taking orientation a to b; q and -q are the same rotation."""
    d = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * float(np.arccos(min(1.0, d)))


def top_down_quat(yaw: float = 0.0) -> np.ndarray:
    """Gripper pointing straight down (hand z = world -z), rotated by ``yaw`` about world z.

    yaw = 0 puts the finger-closing axis (hand y) along world -y... i.e. fingers close along y.
    """
    down = np.array([1.0, 0.0, 0.0, 0.0])  # pi about x: z -> -z
    return quat_multiply(quat_from_axis_angle([0, 0, 1], yaw), down)


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class YawFrame:
    """Mixin for a body standing at ``self.pose.position`` turned by ``self.pose.yaw`` about world
    z: its frame's axes in the world and points given in that frame."""

    @property
    def inward(self) -> np.ndarray:
        """Unit vector (world) along the body's +x (into an opening that faces -x)."""
        return np.array([np.cos(self.pose.yaw), np.sin(self.pose.yaw), 0.0])

    @property
    def lateral(self) -> np.ndarray:
        """Unit vector (world) along the body's width (its +y)."""
        return np.array([-np.sin(self.pose.yaw), np.cos(self.pose.yaw), 0.0])

    def to_world(self, local) -> np.ndarray:
        """A point given in the body's frame (origin at ``pose.position``), in the world."""
        local = np.asarray(local, np.float64)
        return self.pose.position + local[0] * self.inward + local[1] * self.lateral + np.array([0, 0, local[2]])


def depth_to_points(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Back-project a (H, W) metric depth image to (H*W, 3) world-frame points (row-major order).

    ``K`` and ``T_world_cam`` are the stored intrinsics and camera-to-world extrinsics (OpenCV frame).
    Works on numpy arrays; a leading batch dimension is not supported (``peract_data.voxels.points_from_cameras``
    is the batched torch version). The cameras' conventions: ``peract_data.sim.cameras``.
    """
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    z = depth.astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    cam = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    return cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
