"""In-memory demonstration episodes: what the simulator records and what storage writes.

Frames are recorded at a fixed rate (``SimConfig.record_every`` physics steps); every array in
``EpisodeRecord.frames`` is time-major with the same length T.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CAMERA_NAMES = ("front", "left_shoulder", "right_shoulder", "wrist")


@dataclass
class Waypoint:
    """One oracle target: the gripper pose to reach, then the gripper state to set there.

    ``position`` is the tool point (``panda_grasptarget``, between the fingers) in the world frame,
    metres; ``quaternion`` is xyzw (PyBullet's order), unit norm. ``ignore_collisions`` describes the
    motion that *reaches* this waypoint: True = straight Cartesian line, False = collision-free plan.
    """

    position: np.ndarray
    quaternion: np.ndarray
    gripper_open: bool
    ignore_collisions: bool = False

    def as_array(self) -> np.ndarray:
        """(9,) float64: xyz, qxyzw, gripper_open, ignore_collisions."""
        return np.concatenate([
            np.asarray(self.position, np.float64), np.asarray(self.quaternion, np.float64),
            [float(self.gripper_open), float(self.ignore_collisions)],
        ])

    @classmethod
    def from_array(cls, a: np.ndarray) -> "Waypoint":
        return cls(np.asarray(a[:3]), np.asarray(a[3:7]), bool(a[7] > 0.5), bool(a[8] > 0.5))


# Per-frame arrays every episode carries, with dtype and per-frame shape. Camera arrays are stored
# once per camera under "<camera>_<name>". Units and frames are documented in docs/data-format.md.
FRAME_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "joint_positions": ("float64", (7,)),
    "joint_velocities": ("float64", (7,)),
    "gripper_open": ("uint8", ()),
    "finger_positions": ("float64", (2,)),
    "gripper_pose": ("float64", (7,)),
    "ignore_collisions": ("uint8", ()),
    "timestep": ("int32", ()),
}


def camera_arrays(image_size: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    h = w = image_size
    return {
        "rgb": ("uint8", (h, w, 3)),
        "depth": ("float32", (h, w)),
        "mask": ("int32", (h, w)),
        "intrinsics": ("float64", (3, 3)),
        "extrinsics": ("float64", (4, 4)),
    }


@dataclass
class EpisodeRecord:
    task: str
    variation: int
    goal: str
    seed: int
    success: bool
    waypoints: list[Waypoint]
    # name -> (T, ...) array; names are FRAME_ARRAYS keys plus "<camera>_<camera array>".
    frames: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(len(self.frames["timestep"]))
