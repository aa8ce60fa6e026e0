"""place_wine_at_rack_location: put the wine bottle in the left, middle or right saddle of the
wooden rack (3 variations).

Paper (Appendix A): 1 wine bottle and 1 wooden rack; "stack the wine bottle to the ___ of the
rack"; success when the bottle is at the specified location on the rack, the locations defined
with respect to the rack's orientation. Here the rack (``assets/wine_rack.py``) stands on the
table facing the robot; left, middle and right are its saddles as seen from its front (RLBench
numbers them middle, left, right). The bottle lies on the table beside the rack, its neck
towards the robot +/-35 degrees. RLBench's bottle stands upright and is turned to lying in the
hand; here it starts lying because turning a bottle held by its body from upright to lying
needs a horizontal approach at its mid-height, which has no IK below ~0.45 m (see the field
notes), and a bottle held by the neck would pivot in the fingers.

Oracle (6 waypoints; the paper's RLBench oracle averages 5 keyframes): above the bottle's centre
of mass (planned), down and close (fingers across the body), lift, straight over the named saddle
(high enough that the move gives a keyframe of its own) with the neck turned out of the rack's
front, straight down and release just above the bars, straight up. The place pose comes from
where the bottle really hangs in the hand after the lift.

Success: the bottle lies (axis within 20 degrees of the rack's depth axis, horizontal within 15)
with its body's middle in the named saddle (between its pegs, over the bars) at the height of
resting on the bars, and the gripper does not hold it. In another saddle, on the pegs or on the
table, it fails.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import wine_rack as rack
from peract_data.tasks.assets.wine_rack import SLOTS, SLOT_Y
from peract_data.tasks.base import Task

RACK_DISTANCE = (0.56, 0.62)
"""Distance of the rack's centre from the robot base, m."""
RACK_BEARING = np.radians(8.0)
RACK_YAW_NOISE = np.radians(15.0)
# Where the bottle's centre of mass starts, in the rack's frame (x away from its front): level
# with the rack give or take, 26-32 cm to its left or right (clear of it whatever the bottle's
# yaw), the neck towards the robot +/-35 degrees.
BOTTLE_X = (-0.08, 0.04)
BOTTLE_SIDE = (0.26, 0.32)
BOTTLE_YAW = np.radians(35.0)
BOTTLE_REACH = (0.42, 0.70)
LIFT_Z = 0.15
"""Tool height after the lift: the bottle's underside 12 cm up, 4.5 cm above the pegs."""
CARRY_HEIGHTS = (0.20, 0.26, 0.32, 0.38)
"""Candidate tool heights above the saddle, lowest first (see ``_above``)."""
RELEASE_GAP = 0.006
"""The bottle's underside above the bars when the fingers open."""
RETREAT = 0.12
REST_TOLERANCE = 0.015
"""Success: how far (m) the bottle's axis may be from the height of resting on the bars."""
LYING_TOLERANCE = np.radians(15.0)
AXIS_TOLERANCE = np.radians(20.0)
"""Success: the bottle's axis this close to horizontal and to the rack's depth axis."""
SLOT_HALF_GAP = (rack.SLOT_PITCH - rack.PEG_SIZE[1]) / 2
"""Half the free width of a saddle between its pegs."""


def _yaw_of(direction) -> float:
    return float(np.arctan2(direction[1], direction[0]))


class PlaceWineAtRackLocation(Task):
    name = "place_wine_at_rack_location"
    template = "stack the wine bottle to the ___ of the rack"
    variation_words = SLOTS
    paper_success_10_demos = 20
    paper_keyframes = 5.0

    @property
    def slot(self) -> str:
        return SLOTS[self.variation]

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        r = rng.uniform(*RACK_DISTANCE)
        bearing = rng.uniform(-RACK_BEARING, RACK_BEARING)
        self.rack_pos = np.array([r * np.cos(bearing), r * np.sin(bearing), 0.0])
        self.rack_yaw = float(bearing + rng.uniform(-RACK_YAW_NOISE, RACK_YAW_NOISE))
        world.load_urdf("rack", rack.rack_urdf(), self.rack_pos, quat_from_axis_angle([0, 0, 1], self.rack_yaw),
                        fixed=True)

        def draw_centre() -> np.ndarray:
            side = 1.0 if rng.random() < 0.5 else -1.0
            return self.to_world([rng.uniform(*BOTTLE_X), side * rng.uniform(*BOTTLE_SIDE), 0.0])

        centre = _motion.first_accepted(draw_centre,
                                        lambda c: BOTTLE_REACH[0] <= np.linalg.norm(c[:2]) <= BOTTLE_REACH[1])
        neck_yaw = self.rack_yaw + np.pi + rng.uniform(-BOTTLE_YAW, BOTTLE_YAW)
        lie = quat_multiply(quat_from_axis_angle([0, 0, 1], neck_yaw), quat_from_axis_angle([0, 1, 0], np.pi / 2))
        world.load_urdf("bottle", rack.bottle_urdf(), [centre[0], centre[1], rack.BOTTLE_RADIUS + 0.001], lie,
                        fixed=False)
        # A lying bottle has nothing to stop it rolling once nudged: a little rolling friction.
        p.changeDynamics(world.bodies["bottle"].body_id, -1, lateralFriction=world.config.lateral_friction,
                         rollingFriction=0.001, spinningFriction=0.001, physicsClientId=world.client)

    # ---- rack frame --------------------------------------------------------------------------
    @property
    def rack_x(self) -> np.ndarray:
        """Unit vector (world) from the rack's front to its back."""
        return np.array([np.cos(self.rack_yaw), np.sin(self.rack_yaw), 0.0])

    def to_world(self, local) -> np.ndarray:
        c, s = np.cos(self.rack_yaw), np.sin(self.rack_yaw)
        return self.rack_pos + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])

    def to_local(self, point) -> np.ndarray:
        c, s = np.cos(self.rack_yaw), np.sin(self.rack_yaw)
        d = np.asarray(point, np.float64) - self.rack_pos
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    # ---- oracle ------------------------------------------------------------------------------
    def oracle(self, world: World) -> Iterator[Waypoint]:
        pos, quat = world.body_pose("bottle")
        axis = quat_to_matrix(quat)[:, 2]
        # Fingers across the body (top_down_quat(yaw) closes them across yaw).
        q_grasp = top_down_quat(_motion.half_turn_yaw(_yaw_of(axis)))
        yield Waypoint(pos + [0, 0, _motion.PRE_GRASP_ABOVE], q_grasp, gripper_open=True, ignore_collisions=False)
        yield Waypoint(pos, q_grasp, gripper_open=False, ignore_collisions=True)
        yield Waypoint(np.array([pos[0], pos[1], LIFT_Z]), q_grasp, gripper_open=False, ignore_collisions=True)
        # Where the bottle really hangs in the hand now: its pose in the tool frame.
        held = _motion.in_tool_frame(world, "bottle")
        neck_in_hand = held[:3, 2]
        # Turn the hand about the vertical so that the neck points out of the rack's front.
        flipped = np.array([neck_in_hand[0], -neck_in_hand[1], -neck_in_hand[2]])  # top_down_quat(0) is pi about x
        q_place = top_down_quat(_yaw_of(-self.rack_x) - _yaw_of(flipped))
        rot = quat_to_matrix(q_place)
        middle = self.to_world([0.0, SLOT_Y[self.slot], rack.BAR_TOP + rack.BOTTLE_RADIUS + RELEASE_GAP])
        com = middle + rack.BODY_OFFSET * self.rack_x  # the centre of mass is towards the neck (-rack_x)
        place = com - rot @ held[:3, 3]
        yield self._above(world, place, q_place)
        yield Waypoint(place, q_place, gripper_open=True, ignore_collisions=True)
        yield Waypoint(place + [0, 0, RETREAT], q_place, gripper_open=True, ignore_collisions=True)

    def _above(self, world: World, place: np.ndarray, q_place: np.ndarray) -> Waypoint:
        """The waypoint above the saddle: at the lowest of ``CARRY_HEIGHTS`` that makes the move
        from the lift long enough for a keyframe of its own (the heuristic ignores a stop within
        0.4 s of the previous keyframe, and the rack can be near)."""
        q_now, _ = world.arm_state()
        candidates = [Waypoint(np.array([place[0], place[1], z]), q_place, gripper_open=False,
                               ignore_collisions=True) for z in CARRY_HEIGHTS]
        for wp in candidates:
            try:
                (q,) = _motion.predict(world, [wp], q_now)
            except _motion.Unworkable:
                continue
            if _motion.joint_motion(q_now, q) >= _motion.MIN_FREE_MOTION:
                return wp
        return candidates[-1]

    # ---- success -----------------------------------------------------------------------------
    def success(self, world: World) -> bool:
        if world.is_grasping("bottle"):
            return False
        pos, quat = world.body_pose("bottle")
        axis = quat_to_matrix(quat)[:, 2]
        if abs(axis[2]) > np.sin(LYING_TOLERANCE) or abs(float(np.dot(axis, self.rack_x))) < np.cos(AXIS_TOLERANCE):
            return False
        x, y, z = self.to_local(pos + rack.BODY_OFFSET * axis)  # the body's middle
        return bool(abs(y - SLOT_Y[self.slot]) <= SLOT_HALF_GAP and abs(x) <= rack.BAR_X + rack.BAR_SIZE[0] / 2
                    and abs(z - (rack.BAR_TOP + rack.BOTTLE_RADIUS)) <= REST_TOLERANCE)

