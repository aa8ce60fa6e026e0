"""The safe of ``put_money_in_safe``: a steel box with three shelves (compartments) open at the
front and its door standing open, generated as a fixed-base URDF.

Geometry (metres; the safe frame has its origin at the centre of its footprint on the table, +x
pointing *into* the safe, so the opening faces -x, i.e. the robot):
- an outer box ``DEPTH`` deep, ``WIDTH`` wide, ``HEIGHT`` tall: a 4 cm base, 2 cm side walls, back
  and top, and two 1.5 cm shelves between three compartments ``COMPARTMENT_HEIGHT`` tall
  (floors at 4, 23.5 and 43 cm above the table: ``bottom``, ``middle``, ``top``);
- the door (a second link on a fixed joint) hinged at the front edge of the side away from the
  middle of the table and standing open ``DOOR_OPEN`` past closed; it is scenery (it never moves).

Why compartments 18 cm tall: the money goes in with the hand pitched 60 degrees down (see
``put_money_in_safe``), so the fingers, the hand and the last link trail up and back from the
tool point; with the tool point 3 cm inside the front plane they cross it up to ~17 cm above the
shelf.

Placement: centre 0.77-0.81 m from the robot base, 17-24 degrees to the left or right of its
forward axis (straight ahead, its back would fill the front camera's view), the opening facing the
base +/-8 degrees: the money can then lie in front of the safe where the pitched grasp at table
height has IK (>= 0.52 m out), every shelf is reachable with the pitched hand along the whole
insertion, and the safe stays inside ``SCENE_BOUNDS`` (the open door's outer edge can reach up
to ~10 cm past its side, y = +/-0.5).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peract_data.sim.urdf import Box, Cylinder, Joint, Link, write_urdf
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import FixedBody

SHELVES = ("top", "middle", "bottom")
"""Shelf names in variation order (top, middle, bottom, as the drawers'; RLBench's task file
numbers them from the bottom)."""

DEPTH = 0.20
WIDTH = 0.28
BASE = 0.04
WALL = 0.02
SHELF = 0.015
COMPARTMENT_HEIGHT = 0.18
HEIGHT = BASE + 3 * COMPARTMENT_HEIGHT + 2 * SHELF + WALL  # 0.63
INNER_HALF_WIDTH = WIDTH / 2 - WALL
FRONT_X = -DEPTH / 2
BACK_INNER_X = DEPTH / 2 - WALL
DOOR_THICKNESS = 0.02
DOOR_OPEN = np.radians(140.0)
"""How far the door stands open past closed (it is hinged at a front edge and swings outwards)."""
MASS = 30.0

BODY_RGBA = (0.32, 0.34, 0.37, 1.0)
INSIDE_RGBA = (0.62, 0.6, 0.55, 1.0)
DOOR_RGBA = (0.28, 0.3, 0.33, 1.0)
DIAL_RGBA = (0.8, 0.78, 0.7, 1.0)

DISTANCE = (0.77, 0.81)
"""Distance of the safe's centre from the robot base, metres."""
BEARING = (0.30, 0.42)
"""rad: the safe's centre lies this far to the left or right of the robot's forward axis (+x):
straight ahead, its back (63 cm tall, 25 cm from the front camera) would fill that camera's view."""
YAW_NOISE = np.radians(8.0)


def floor_z(shelf: str) -> float:
    """Height of a compartment's floor (the shelf's top) above the table."""
    level = {"bottom": 0, "middle": 1, "top": 2}[shelf]
    return BASE + level * (COMPARTMENT_HEIGHT + SHELF)


def _body_link() -> Link:
    inner_h = HEIGHT - BASE - WALL
    shapes = [
        Box((DEPTH, WIDTH, BASE), (0, 0, BASE / 2), BODY_RGBA),
        Box((DEPTH, WIDTH, WALL), (0, 0, HEIGHT - WALL / 2), BODY_RGBA),
        Box((DEPTH, WALL, inner_h), (0, WIDTH / 2 - WALL / 2, BASE + inner_h / 2), BODY_RGBA),
        Box((DEPTH, WALL, inner_h), (0, -(WIDTH / 2 - WALL / 2), BASE + inner_h / 2), BODY_RGBA),
        Box((WALL, WIDTH - 2 * WALL, inner_h), (DEPTH / 2 - WALL / 2, 0, BASE + inner_h / 2), INSIDE_RGBA),
    ]
    for shelf in ("middle", "top"):
        z = floor_z(shelf) - SHELF / 2
        shapes.append(Box((DEPTH - WALL, WIDTH - 2 * WALL, SHELF), (-WALL / 2, 0, z), INSIDE_RGBA))
    return Link("safe_body", shapes, mass=MASS)


def _door_link(side: float) -> Link:
    """The door in its hinge frame: closed, it would run from the hinge (at y = 0) across the
    opening towards -side * y, in front of the front plane."""
    h = HEIGHT - 0.01
    centre_y = -side * WIDTH / 2
    shapes = [
        Box((DOOR_THICKNESS, WIDTH, h), (-DOOR_THICKNESS / 2, centre_y, h / 2 + 0.005), DOOR_RGBA),
        # The combination dial on the outside of the door (outside = -x when closed).
        Cylinder(0.03, 0.015, (-DOOR_THICKNESS - 0.0075, centre_y, 0.62 * h), (0.0, np.pi / 2, 0.0), DIAL_RGBA),
        Box((0.02, 0.06, 0.015), (-DOOR_THICKNESS - 0.01, centre_y, 0.45 * h), DIAL_RGBA),
    ]
    return Link("safe_door", shapes, mass=3.0)


def safe_urdf(door_side: float) -> str:
    """Path of the safe's URDF with the door hinged on the +y (``door_side`` = 1) or -y side."""
    side = 1.0 if door_side > 0 else -1.0
    # Opening swings the closed door's direction (-side * y) towards -x (the robot).
    joint = Joint("door_hinge", "fixed", "safe_body", "safe_door",
                  xyz=(FRONT_X, side * WIDTH / 2, 0.0), rpy=(0.0, 0.0, -side * DOOR_OPEN))
    return write_urdf("safe", [_body_link(), _door_link(side)], [joint])


@dataclass
class SafePose:
    position: np.ndarray  # footprint centre on the table, world frame
    yaw: float
    door_side: float      # +1: door hinged on the safe's +y side, -1: on its -y side

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "SafePose":
        side, position, yaw = _motion.beside_the_robot(rng, DISTANCE, BEARING, YAW_NOISE)
        # The door on the outer side, away from the middle of the table.
        return cls(position, yaw, door_side=side)


class Safe(FixedBody):
    """The safe loaded into a world, with the geometric queries the oracle and the check need."""

    def __init__(self, world: World, pose: SafePose, name: str = "safe"):
        super().__init__(world, pose, name, safe_urdf(pose.door_side))

    def compartment_contains(self, shelf: str, point, front_margin: float = 0.0) -> bool:
        """Whether a world point lies inside the shelf's compartment (between the side walls, in
        front of the back wall, between its floor and ceiling), at least ``front_margin`` behind
        the front plane."""
        x, y, z = self.to_local(point)
        f = floor_z(shelf)
        return bool(FRONT_X + front_margin <= x <= BACK_INNER_X and abs(y) <= INNER_HALF_WIDTH
                    and f <= z <= f + COMPARTMENT_HEIGHT)
