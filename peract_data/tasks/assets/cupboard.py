"""The hovering cupboard and the nine groceries of ``put_groceries_in_cupboard``.

Cupboard (fixed base, generated URDF; the cupboard frame has its origin on the table under the
centre of its footprint, +x pointing into it, so the opening faces -x, i.e. the robot): an open
box hanging in the air, as RLBench's does, its floor ``FLOOR_Z`` above the table (3 cm above the
tallest item, so that an item carried at the floor's height clears the others), one compartment
``INNER_HEIGHT`` tall, ``INNER_DEPTH`` deep and ``INNER_WIDTH`` wide. Why so tall: the groceries
go in held from above, so the hand, the wrist and the forearm (up to ~30 cm above the tool
point) pass the opening above the tallest item. It hangs 16-21 degrees to the robot's left or
right (straight ahead it would hide the table from the front camera).

Groceries: RLBench's nine YCB items as boxes and upright cylinders of distinct sizes and colours,
scaled so that every one fits between the open fingers (8 cm) across its narrow side.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peract_data.geometry import quat_from_axis_angle, quat_to_matrix
from peract_data.sim.urdf import Box, Link, write_urdf
from peract_data.sim.world import World
from peract_data.tasks import _motion


@dataclass(frozen=True)
class Grocery:
    name: str
    shape: str                     # "box" or "cylinder"
    size: tuple[float, float, float]
    """box: half extents (x: the long side, y: the narrow side the fingers close across, z);
    cylinder: (radius, radius, half height)."""
    rgba: tuple[float, float, float, float]
    mass: float

    @property
    def height(self) -> float:
        return 2 * self.size[2]

    @property
    def footprint_radius(self) -> float:
        """Radius of the circle around the item's footprint, metres."""
        return float(np.hypot(self.size[0], self.size[1])) if self.shape == "box" else self.size[0]


GROCERIES: tuple[Grocery, ...] = (
    Grocery("crackers", "box", (0.06, 0.025, 0.08), (0.85, 0.15, 0.1, 1.0), 0.12),
    Grocery("chocolate jello", "box", (0.044, 0.018, 0.04), (0.4, 0.22, 0.1, 1.0), 0.1),
    Grocery("strawberry jello", "box", (0.043, 0.016, 0.036), (1.0, 0.5, 0.7, 1.0), 0.08),
    Grocery("soup", "cylinder", (0.033, 0.033, 0.05), (0.95, 0.95, 0.92, 1.0), 0.25),
    Grocery("tuna", "cylinder", (0.035, 0.035, 0.0165), (0.2, 0.4, 0.8, 1.0), 0.15),
    Grocery("spam", "box", (0.05, 0.026, 0.041), (0.1, 0.15, 0.45, 1.0), 0.2),
    Grocery("coffee", "cylinder", (0.034, 0.034, 0.06), (0.15, 0.5, 0.3, 1.0), 0.25),
    Grocery("mustard", "box", (0.04, 0.025, 0.075), (0.95, 0.85, 0.1, 1.0), 0.2),
    Grocery("sugar", "box", (0.045, 0.02, 0.07), (0.95, 0.55, 0.1, 1.0), 0.25),
)
"""In RLBench's variation order (``GROCERY_NAMES`` of its task file)."""

PANEL = 0.015
INNER_WIDTH = 0.36
INNER_DEPTH = 0.24
INNER_HEIGHT = 0.47
FLOOR_Z = 0.19
"""Height of the cupboard's floor (its inside) above the table."""
DEPTH = INNER_DEPTH + PANEL
WIDTH = INNER_WIDTH + 2 * PANEL
FRONT_X = -DEPTH / 2
BACK_INNER_X = DEPTH / 2 - PANEL
TOP_Z = FLOOR_Z + INNER_HEIGHT + PANEL
RGBA = (0.72, 0.72, 0.7, 1.0)
INSIDE_RGBA = (0.82, 0.8, 0.76, 1.0)

DISTANCE = (0.74, 0.78)
"""Distance of the cupboard's centre from the robot base, metres."""
BEARING = (0.28, 0.36)
"""rad: the cupboard's centre lies this far to the left or right of the robot's forward axis, so
that it does not hide the table from the front camera."""
YAW_NOISE = np.radians(8.0)


def cupboard_urdf() -> str:
    h = INNER_HEIGHT + 2 * PANEL
    zc = FLOOR_Z - PANEL + h / 2
    shapes = [
        Box((DEPTH, WIDTH, PANEL), (0, 0, FLOOR_Z - PANEL / 2), INSIDE_RGBA),
        Box((DEPTH, WIDTH, PANEL), (0, 0, TOP_Z - PANEL / 2), RGBA),
        Box((DEPTH, PANEL, h), (0, WIDTH / 2 - PANEL / 2, zc), RGBA),
        Box((DEPTH, PANEL, h), (0, -(WIDTH / 2 - PANEL / 2), zc), RGBA),
        Box((PANEL, INNER_WIDTH, INNER_HEIGHT), (DEPTH / 2 - PANEL / 2, 0, FLOOR_Z + INNER_HEIGHT / 2), INSIDE_RGBA),
    ]
    return write_urdf("cupboard", [Link("cupboard", shapes, mass=10.0)], [])


@dataclass
class CupboardPose:
    position: np.ndarray  # on the table under the footprint's centre, world frame
    yaw: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "CupboardPose":
        _, position, yaw = _motion.beside_the_robot(rng, DISTANCE, BEARING, YAW_NOISE)
        return cls(position, yaw)


class Cupboard:
    def __init__(self, world: World, pose: CupboardPose, name: str = "cupboard"):
        self.world = world
        self.name = name
        self.pose = pose
        world.load_urdf(name, cupboard_urdf(), pose.position, quat_from_axis_angle([0, 0, 1], pose.yaw), fixed=True)

    @property
    def inward(self) -> np.ndarray:
        return np.array([np.cos(self.pose.yaw), np.sin(self.pose.yaw), 0.0])

    def to_world(self, local) -> np.ndarray:
        c, s = np.cos(self.pose.yaw), np.sin(self.pose.yaw)
        return self.pose.position + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])

    def to_local(self, point) -> np.ndarray:
        pos, quat = self.world.body_pose(self.name)
        return quat_to_matrix(quat).T @ (np.asarray(point, np.float64) - pos)

    def contains(self, point, front_margin: float = 0.0) -> bool:
        """Whether a world point is inside the cupboard (between its walls, floor and ceiling), at
        least ``front_margin`` behind its front plane."""
        x, y, z = self.to_local(point)
        return bool(FRONT_X + front_margin <= x <= BACK_INNER_X and abs(y) <= INNER_WIDTH / 2
                    and FLOOR_Z <= z <= FLOOR_Z + INNER_HEIGHT)
