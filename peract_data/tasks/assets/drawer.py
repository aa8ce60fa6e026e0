"""A three-drawer cabinet (RLBench's ``drawer_frame``), generated as URDF and shared by
``open_drawer`` and ``put_item_in_drawer``.

Geometry (metres; the cabinet frame has its origin at the centre of its footprint on the table,
+x pointing *into* the cabinet, so the drawer fronts face -x, i.e. the robot):
- a fixed frame 0.28 deep, 0.36 wide, 0.45 tall: floor, top, two sides, back and two dividers,
  1.5 cm panels, three 13 cm slots (drawer centres at 8, 22.5 and 37 cm);
- three drawers (``top``, ``middle``, ``bottom``), each a prismatic joint along -x with 18 cm of
  travel (joint value 0 = closed, ``TRAVEL`` = fully out), a flush front panel and an open box
  behind it (24 x 30.6 cm floor, 7.5 cm walls);
- one handle per drawer, all identical (the paper's point: only their height tells them apart): a
  vertical bar 6 cm long standing 4 cm proud of the front on two posts.

Why a vertical bar: a horizontal forward grasp has no IK below ~0.45 m (joint-6 limit) and a
gripper closing vertically on a horizontal bar would put its 20 cm wide hand into the table at the
bottom drawer. The oracle approaches the bar from above-front, pitched 60 degrees down from
horizontal, with the fingers closing sideways on it, and steepens to 70 degrees during the straight
pull along the drawer axis; that stays on one IK branch for all three heights over the whole
placement range (Monte-Carlo checked, and in the tests).

Placement: centre x in [0.68, 0.74], y in [-0.12, 0.12], yaw facing the robot base +/-10 degrees.
Nearer than x = 0.68 the pulled-out handle is too close to the base (the elbow, joint 4, folds to
its limit); the far back corner stays inside ``SCENE_BOUNDS`` (x <= 0.95).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from peract_data.sim.kinematics import matrix_to_quat
from peract_data.sim.urdf import Box, Joint, Link, write_urdf
from peract_data.sim.world import World
from peract_data.tasks.assets import FixedBody

DRAWERS = ("top", "middle", "bottom")
"""Drawer names in variation order (the paper's: top, middle, bottom)."""

PANEL = 0.015
DEPTH = 0.28
WIDTH = 0.36
SLOT_HEIGHT = 0.13
HEIGHT = 4 * PANEL + 3 * SLOT_HEIGHT  # 0.45
TRAVEL = 0.18
"""Prismatic travel of every drawer, metres (joint upper limit)."""
OPEN_DISTANCE = 0.15
"""Metres: a drawer counts as open once pulled this far, RLBench's own condition for open_drawer
(``JointCondition(drawer_joint, 0.15)``), 83 % of the travel. The oracle pulls 2.1 cm past it: more
than the half voxel (1.25 cm) by which a 40^3 grid's voxel centre can fall short of a pull target
(``tools/snapped_oracle.py`` measures what that leaves)."""
PULL_FRACTION = 0.95
"""The oracle pulls to 95 % of the travel: 9 mm short of the joint stop, so the arm settles exactly on
its waypoint (a pull against the stop would not), and 2.1 cm past the success threshold."""

HANDLE_STANDOFF = 0.04   # bar centre in front of the drawer front
HANDLE_LENGTH = 0.06
"""Short enough that the palm (3.9 cm behind the tool point) clears the bar's top end at the grasp."""
HANDLE_BAR = 0.012       # square section of the bar
GRASP_PITCH = np.radians(60.0)
"""Approach of the handle grasp, down from horizontal. Steeper puts the hand and link 7 into the
handle of the drawer above (it sits 14.5 cm higher, in the same vertical plane)."""
PULL_PITCH = np.radians(70.0)
"""Pitch at the end of the pull: steepening while pulling keeps the elbow (joint 4) off its limit
near the base. The rotation is about the finger axis, so the pinched bar stays put."""

CLEARANCE = 0.002
DRAWER_WIDTH = WIDTH - 2 * PANEL - 2 * CLEARANCE        # 0.326
DRAWER_LENGTH = DEPTH - 2 * PANEL - 0.01                # 0.24, behind the front panel
DRAWER_WALL = 0.01
FLOOR_TOP = -SLOT_HEIGHT / 2 + CLEARANCE + DRAWER_WALL  # drawer frame: origin at the slot centre
WALL_HEIGHT = 0.075
RIM_TOP = FLOOR_TOP + WALL_HEIGHT
FRONT_TOP = SLOT_HEIGHT / 2 - CLEARANCE  # top of the front panel, drawer frame

DRAWER_MASS = 0.6
DRAWER_FRICTION = 3.0
"""N: Coulomb friction of each slide (a zero-velocity motor), so a drawer stays where it is left."""
DRAWER_DAMPING = 2.0

FRAME_RGBA = (0.55, 0.38, 0.22, 1.0)
FRONT_RGBA = (0.82, 0.7, 0.52, 1.0)
HANDLE_RGBA = (0.75, 0.75, 0.75, 1.0)

X_RANGE = (0.68, 0.74)
Y_RANGE = (-0.12, 0.12)
YAW_NOISE = np.radians(10.0)


def slot_center_z(drawer: str) -> float:
    """Height of the centre of a drawer's slot (and of its handle) above the table."""
    level = 2 - DRAWERS.index(drawer)  # bottom 0, middle 1, top 2
    return PANEL + SLOT_HEIGHT / 2 + level * (SLOT_HEIGHT + PANEL)


def interior_bounds() -> tuple[np.ndarray, np.ndarray]:
    """The inside of a drawer's box in that drawer's link frame: (lower corner, upper corner)."""
    x0 = -DEPTH / 2 + PANEL
    lo = np.array([x0, -DRAWER_WIDTH / 2 + DRAWER_WALL, FLOOR_TOP])
    hi = np.array([x0 + DRAWER_LENGTH - DRAWER_WALL, DRAWER_WIDTH / 2 - DRAWER_WALL, RIM_TOP])
    return lo, hi


def _drawer_link(drawer: str) -> Link:
    front_x = -DEPTH / 2 + PANEL / 2
    x0 = -DEPTH / 2 + PANEL
    box_cx = x0 + DRAWER_LENGTH / 2
    wall_z = FLOOR_TOP + WALL_HEIGHT / 2
    side_y = DRAWER_WIDTH / 2 - DRAWER_WALL / 2
    post_len = HANDLE_STANDOFF - HANDLE_BAR / 2
    post_z = HANDLE_LENGTH / 2 - 0.01
    shapes = [
        Box((PANEL, DRAWER_WIDTH, 2 * FRONT_TOP), (front_x, 0, 0), FRONT_RGBA),
        Box((DRAWER_LENGTH, DRAWER_WIDTH, DRAWER_WALL), (box_cx, 0, FLOOR_TOP - DRAWER_WALL / 2), FRONT_RGBA),
        Box((DRAWER_LENGTH, DRAWER_WALL, WALL_HEIGHT), (box_cx, side_y, wall_z), FRONT_RGBA),
        Box((DRAWER_LENGTH, DRAWER_WALL, WALL_HEIGHT), (box_cx, -side_y, wall_z), FRONT_RGBA),
        Box((DRAWER_WALL, DRAWER_WIDTH, WALL_HEIGHT), (x0 + DRAWER_LENGTH - DRAWER_WALL / 2, 0, wall_z), FRONT_RGBA),
        # Handle: the bar, and two posts slightly narrower than the bar so that closing fingers
        # touch the bar only.
        Box((HANDLE_BAR, HANDLE_BAR, HANDLE_LENGTH), (-DEPTH / 2 - HANDLE_STANDOFF, 0, 0), HANDLE_RGBA),
        Box((post_len, 0.008, 0.01), (-DEPTH / 2 - post_len / 2, 0, post_z), HANDLE_RGBA),
        Box((post_len, 0.008, 0.01), (-DEPTH / 2 - post_len / 2, 0, -post_z), HANDLE_RGBA),
    ]
    return Link(f"drawer_{drawer}", shapes, mass=DRAWER_MASS)


def _frame_link() -> Link:
    inner_h = HEIGHT - 2 * PANEL
    shapes = [
        Box((DEPTH, WIDTH, PANEL), (0, 0, PANEL / 2), FRAME_RGBA),
        Box((DEPTH, WIDTH, PANEL), (0, 0, HEIGHT - PANEL / 2), FRAME_RGBA),
        Box((DEPTH, PANEL, inner_h), (0, WIDTH / 2 - PANEL / 2, HEIGHT / 2), FRAME_RGBA),
        Box((DEPTH, PANEL, inner_h), (0, -(WIDTH / 2 - PANEL / 2), HEIGHT / 2), FRAME_RGBA),
        Box((PANEL, WIDTH - 2 * PANEL, inner_h), (DEPTH / 2 - PANEL / 2, 0, HEIGHT / 2), FRAME_RGBA),
    ]
    for level in (1, 2):  # dividers between the slots
        z = level * (PANEL + SLOT_HEIGHT) + PANEL / 2
        shapes.append(Box((DEPTH - PANEL, WIDTH - 2 * PANEL, PANEL), (-PANEL / 2, 0, z), FRAME_RGBA))
    return Link("frame", shapes, mass=15.0)


def cabinet_urdf() -> str:
    """Path of the generated cabinet URDF (content-addressed, so every task shares one file)."""
    links = [_frame_link()] + [_drawer_link(d) for d in DRAWERS]
    joints = [Joint(f"drawer_{d}_joint", "prismatic", "frame", f"drawer_{d}", xyz=(0, 0, slot_center_z(d)),
                    axis=(-1.0, 0.0, 0.0), lower=0.0, upper=TRAVEL, damping=DRAWER_DAMPING)
              for d in DRAWERS]
    return write_urdf("drawer_cabinet", links, joints)


@dataclass
class CabinetPose:
    position: np.ndarray  # footprint centre on the table, world frame
    yaw: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "CabinetPose":
        x = rng.uniform(*X_RANGE)
        y = rng.uniform(*Y_RANGE)
        # Face the robot base (front normal through the origin), give or take YAW_NOISE.
        yaw = float(np.arctan2(y, x) + rng.uniform(-YAW_NOISE, YAW_NOISE))
        return cls(np.array([x, y, 0.0]), yaw)


class Cabinet(FixedBody):
    """The cabinet loaded into a world, with the geometric queries the oracles and checks need."""

    def __init__(self, world: World, pose: CabinetPose, name: str = "cabinet"):
        super().__init__(world, pose, name, cabinet_urdf())
        c = world.client
        self.joints: dict[str, int] = {}
        for j in range(p.getNumJoints(self.body, physicsClientId=c)):
            jname = p.getJointInfo(self.body, j, physicsClientId=c)[1].decode()
            for d in DRAWERS:
                if jname == f"drawer_{d}_joint":
                    self.joints[d] = j
        for j in self.joints.values():
            # load_urdf released every motor; a weak zero-velocity motor is the slide's friction.
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=DRAWER_FRICTION,
                                    physicsClientId=c)
            p.changeDynamics(self.body, j, lateralFriction=1.0, physicsClientId=c)  # handle grip: explicit

    # ---- drawers -----------------------------------------------------------------------
    def opening(self, drawer: str) -> float:
        """How far the drawer is pulled out, metres (0 closed, TRAVEL fully out)."""
        return float(p.getJointState(self.body, self.joints[drawer], physicsClientId=self.world.client)[0])

    def is_open(self, drawer: str) -> bool:
        return self.opening(drawer) >= OPEN_DISTANCE

    def set_opening(self, drawer: str, value: float) -> None:
        """Teleport a drawer (tests and wrong-outcome checks)."""
        p.resetJointState(self.body, self.joints[drawer], value, 0.0, physicsClientId=self.world.client)

    def drawer_pose(self, drawer: str) -> tuple[np.ndarray, np.ndarray]:
        s = p.getLinkState(self.body, self.joints[drawer], computeForwardKinematics=True,
                           physicsClientId=self.world.client)
        return np.asarray(s[4]), np.asarray(s[5])

    def handle_position(self, drawer: str) -> np.ndarray:
        """Centre of the drawer's handle bar, world frame, where the drawer is now."""
        pos, quat = self.drawer_pose(drawer)
        rot = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return pos + rot @ np.array([-DEPTH / 2 - HANDLE_STANDOFF, 0.0, 0.0])

    def handle_approach(self, pitch: float = GRASP_PITCH) -> np.ndarray:
        """Unit approach direction (world; the hand's z axis) pitched ``pitch`` down from the
        horizontal, toward the cabinet."""
        return np.cos(pitch) * self.inward + np.sin(pitch) * np.array([0.0, 0.0, -1.0])

    def handle_grasp_quat(self, pitch: float = GRASP_PITCH) -> np.ndarray:
        """Tool orientation for the handle: approach ``handle_approach(pitch)``, fingers closing
        across the bar (along the cabinet's width).

        At 90 degrees it equals ``top_down_quat(yaw)`` (hand y = -lateral), so the wrist stays near
        its home angle."""
        a = self.handle_approach(pitch)
        y = -self.lateral
        x = np.cross(y, a)
        return matrix_to_quat(np.column_stack([x, y, a]))

    def interior_contains(self, drawer: str, point, margin: float = 0.0) -> bool:
        """Whether a world point lies inside the drawer's box (between its walls, above its floor,
        below its rim), shrunk by ``margin`` on every side."""
        pos, quat = self.drawer_pose(drawer)
        rot = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        local = rot.T @ (np.asarray(point, np.float64) - pos)
        lo, hi = interior_bounds()
        return bool(np.all(local >= lo + margin) and np.all(local <= hi - margin))

    def open_floor_point(self, drawer: str, distance: float) -> np.ndarray:
        """World point on the drawer's floor, on its centre line, ``distance`` in front of the
        cabinet's front plane: a point of the part of its inside that is open from above when the
        drawer is pulled out (up to ``opening - PANEL`` in front), where the drawer is now."""
        pos, quat = self.drawer_pose(drawer)
        rot = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        # The front plane in the drawer's frame: the drawer sits `opening` further out than closed.
        front_plane = -DEPTH / 2 + self.opening(drawer)
        return pos + rot @ np.array([front_plane - distance, 0.0, FLOOR_TOP])
