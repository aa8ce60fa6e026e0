"""Parts shared by the screwing tasks (``close_jar``, ``light_bulb_in``) and the ring-shaped scene
objects: rotated URDF boxes, round walls built from them, and the twist-to-seat condition.

How screwing is modelled (no URDF thread: the part is a free body, picked up from the table):
the part and its socket fit coaxially with a few millimetres of clearance (a jar lid's skirt
around the jar's neck, a bulb's cap inside the lamp's dock), so contact alone makes a revolute
joint about the socket's axis. A step hook (``TwistToSeat``) integrates, every physics step, how
far the part turns about that axis while it is *engaged* (the end of it that goes in, e.g. the
cap's bottom, inside the socket: within its clearance of the axis, below its rim); taking it out
unscrews it, i.e. resets the count. Clockwise seen from above (a right-hand thread going in) counts positive,
turning back counts negative. A part is *screwed in* once that count reaches the task's
threshold. The thread does not pull the part down or hold it: it is a condition, not a force, and
it never moves anything.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_to_matrix, top_down_quat
from peract_data.sim.kinematics import IKError, PandaKinematics
from peract_data.sim.urdf import Box
from peract_data.sim.world import World
from peract_data.tasks import _motion


SCREW_TURN = np.deg2rad(130.0)
"""Clockwise wrist turn of the oracle's screw, while the part goes into its socket. It runs from
half of it anticlockwise of the grasp's turn to half clockwise: Bullet keeps a grasp's older
contact points with their normals fixed in the world while hand and part turn together, and
points turned by more than ~90 degrees push the part along with a finger when the gripper opens."""
SCREW_THRESHOLD = np.deg2rad(90.0)
"""Success: the least clockwise turn of the part in its socket (our model of "screw in")."""
SEATED_MARGIN = 0.002
"""Success: how far beyond the socket's clearance the part may be off its axis, metres."""
SEATED_Z_TOL = 0.004
"""Success: how far the part may be from its seated height, metres."""
SEATED_MAX_TILT = 0.15
"""rad: seated parts are upright (one leaning on the socket's edge is not in)."""
RELEASE_ABOVE_SEAT = 0.001
"""The oracle opens the gripper with the part this far above its seat."""
RETREAT = 0.12
"""The oracle's rise after the release."""


@dataclass
class RotBox(Box):
    """A URDF box with an orientation (``peract_data.sim.urdf.Box`` has none; the URDF writer reads
    ``rpy`` from any shape that has one)."""

    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


def ring_wall(inner_radius: float, outer_radius: float, z0: float, z1: float, rgba, segments: int = 16,
              collision: bool = True) -> list[RotBox]:
    """A round wall (a tube) from ``z0`` to ``z1`` as ``segments`` boxes around the z axis: their
    inner faces are ``inner_radius`` from the axis (the inscribed radius of the opening), and
    they are wide enough to close the outer corners."""
    thickness = outer_radius - inner_radius
    width = 2.0 * outer_radius * np.tan(np.pi / segments) + 1e-4
    r = inner_radius + thickness / 2
    boxes = []
    for k in range(segments):
        a = 2.0 * np.pi * k / segments
        boxes.append(RotBox((thickness, width, z1 - z0), (r * np.cos(a), r * np.sin(a), (z0 + z1) / 2), rgba,
                            collision, rpy=(0.0, 0.0, a)))
    return boxes


def polygon_prism(radius: float, z0: float, z1: float, rgba, sides: int = 16, collision: bool = True) -> list[RotBox]:
    """A solid regular ``sides``-gon prism about the z axis (inscribed radius ``radius``) from ``z0``
    to ``z1``, as ``sides / 2`` bars through the axis. Bullet gives a cylinder resting on a
    cylinder a single contact point (it rocks); boxes touch boxes in up to four points, so these
    stand in for the flat faces that parts rest on."""
    width = 2.0 * radius * np.tan(np.pi / sides) + 1e-4
    return [RotBox((2.0 * radius, width, z1 - z0), (0.0, 0.0, (z0 + z1) / 2), rgba, collision,
                   rpy=(0.0, 0.0, 2.0 * np.pi * k / sides)) for k in range(sides // 2)]


def yaw_and_tilt(quat) -> tuple[float, float]:
    """Rotation of a body about the world z axis (from its x axis) and the tilt of its z axis
    from the vertical, radians."""
    rot = quat_to_matrix(np.asarray(quat, np.float64))
    return float(np.arctan2(rot[1, 0], rot[0, 0])), float(np.arccos(np.clip(rot[2, 2], -1.0, 1.0)))


class TwistToSeat:
    """The twist-to-seat condition of one part in one socket, updated by a step hook.

    ``probe``: the point on the part's axis that goes into the socket (a lid's skirt bottom, a
    bulb's cap bottom), in the part's frame; the part is *engaged* while that point is within
    ``radial_tol`` of the socket's axis ``axis_xy`` (sockets are fixed bodies) and its height is
    within ``engaged_z``. ``screwed`` is the clockwise turn (radians) accumulated while engaged;
    steps where the part is tilted by more than ``max_tilt`` (being knocked about, not turned on
    its axis) add nothing. Leaving the socket resets it.
    """

    def __init__(self, world: World, part: str, axis_xy, probe, engaged_z: tuple[float, float], radial_tol: float,
                 max_tilt: float = 0.25):
        self.part = part
        self.axis_xy = np.asarray(axis_xy, np.float64)[:2].copy()
        self.probe = np.asarray(probe, np.float64).reshape(3).copy()
        self.engaged_z = (float(engaged_z[0]), float(engaged_z[1]))
        self.radial_tol = float(radial_tol)
        self.max_tilt = float(max_tilt)
        self.screwed = 0.0
        self.engaged = False
        self._last_yaw: float | None = None
        self(world)
        world.step_hooks.append(self)

    def probe_position(self, world: World) -> np.ndarray:
        pos, quat = world.body_pose(self.part)
        return pos + quat_to_matrix(quat) @ self.probe

    def is_engaged(self, world: World) -> bool:
        tip = self.probe_position(world)
        return bool(np.linalg.norm(tip[:2] - self.axis_xy) <= self.radial_tol
                    and self.engaged_z[0] <= tip[2] <= self.engaged_z[1])

    def __call__(self, world: World) -> None:
        engaged = self.is_engaged(world)
        yaw, tilt = yaw_and_tilt(world.body_pose(self.part)[1])
        upright = tilt <= self.max_tilt
        if not engaged:
            self.screwed = 0.0
        elif self.engaged and self._last_yaw is not None and upright:
            # Clockwise from above = yaw decreasing; a step turns the part by far less than pi.
            self.screwed -= float((yaw - self._last_yaw + np.pi) % (2.0 * np.pi) - np.pi)
        self.engaged = engaged
        self._last_yaw = yaw if upright else None


def wrist_at_yaw_zero(kin: PandaKinematics, q_seed, position, default: float = 0.8) -> float:
    """Joint 7 of the top-down tool pose at yaw 0 at ``position`` (IK seeded from ``q_seed``).
    Pointing down, the wrist's axis is vertical, so the same pose at yaw psi has joint 7 at this
    minus psi, the other joints unchanged: the oracles pick screw and grasp yaws from it."""
    try:
        q = kin.ik(np.asarray(position, np.float64), top_down_quat(0.0), q_seed, restarts=5)
    except IKError:
        return default
    return float(q[6])


def screw_in_waypoints(world: World, part: str, grasp: np.ndarray, wrist_at: np.ndarray, lift_z: float,
                       above: np.ndarray, seat: np.ndarray) -> Iterator[Waypoint]:
    """The screwing oracle (6 waypoints): above ``grasp`` (planned), down and close, straight up
    to ``lift_z``, straight to put the part's origin at ``above`` (turning the wrist to the start
    of the screw), the screw: a straight line that puts it ``RELEASE_ABOVE_SEAT`` above ``seat``
    turning it ``SCREW_TURN`` clockwise, where the gripper opens; then straight up by ``RETREAT``.

    The part is round, so any yaw grips it: the grasp has the wrist (joint 7) at 0 over
    ``wrist_at``, and the screw runs from ``SCREW_TURN / 2`` anticlockwise of the wrist at 0 over
    ``above`` to as far clockwise (centred on the grasp's turn); the wrist's turn on the move
    above the socket also makes that move long enough for the keyframe heuristic. The poses of the
    held part come from where it hangs in the hand after the lift."""
    kin = _motion.kinematics()
    grasp_yaw = wrist_at_yaw_zero(kin, world.arm_state()[0], wrist_at)
    screw_yaw = wrist_at_yaw_zero(kin, world.arm_state()[0], above) + SCREW_TURN / 2
    q_grasp = top_down_quat(grasp_yaw)
    yield Waypoint(grasp + [0, 0, _motion.PRE_GRASP_ABOVE], q_grasp, gripper_open=True, ignore_collisions=False)
    yield Waypoint(grasp, q_grasp, gripper_open=False, ignore_collisions=True)
    yield Waypoint(np.array([grasp[0], grasp[1], lift_z]), q_grasp, gripper_open=False, ignore_collisions=True)
    offset = _motion.origin_in_tool_frame(world, part)

    def tool_for(target: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        q = top_down_quat(yaw)
        return target - quat_to_matrix(q) @ offset, q

    pos, q = tool_for(above, screw_yaw)
    yield Waypoint(pos, q, gripper_open=False, ignore_collisions=True)
    pos, q = tool_for(seat + [0, 0, RELEASE_ABOVE_SEAT], screw_yaw - SCREW_TURN)
    yield Waypoint(pos, q, gripper_open=True, ignore_collisions=True)
    yield Waypoint(pos + [0, 0, RETREAT], q, gripper_open=True, ignore_collisions=True)
