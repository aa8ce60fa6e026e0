"""meat_off_grill: take the chicken or the steak off the grill and put it on the side (2 variations).

Paper (Appendix A): 1 piece of chicken, 1 piece of steak and 1 grill; "take the ___ off the grill";
success when the specified meat is on the side, away from the grill. Here the grill is a box with
raised bars and a rim (``assets/grill.py``) at a random pose; the chicken (a lying cylinder, a
drumstick) and the steak (a flat box) lie on the bars, one in each half, sides drawn at random.
Success: the named meat rests on the table (not on the grill, not in the hand) and is at least
``SIDE_CLEARANCE`` from every part of the grill. Where the other meat is does not matter.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import grill
from peract_data.tasks.base import Task

MEATS = ("chicken", "steak")
CHICKEN_RADIUS = 0.022
CHICKEN_LENGTH = 0.11
CHICKEN_RGBA = (0.85, 0.55, 0.22, 1.0)
STEAK_HALF = (0.055, 0.0325, 0.0125)
STEAK_RGBA = (0.5, 0.1, 0.08, 1.0)
MEAT_OFFSET_Y = 0.075
"""Distance of each meat's centre from the grill's long axis, in the grill frame."""
SIDE_DISTANCE = grill.HALF_Y + 0.11
"""Where the oracle puts the meat down: this far from the grill's long axis, on the meat's side."""
SIDE_CLEARANCE = 0.02
"""Success: the meat's nearest point is at least this far from the grill."""
STEAK_GRASP_RAISE = 0.004
"""Grasp the steak a little above its middle so that the fingertips (~1 cm below the tool point)
stay clear of the bars."""
LIFT_HEIGHT = 0.25
LIFT_OUT = 0.08
"""The lift rises and moves towards the meat's side at once: the meat clears the rim before it
reaches it, and the descent to the side then stays well above the rim."""
DROP_CLEARANCE = 0.01


class MeatOffGrill(Task):
    name = "meat_off_grill"
    template = "take the ___ off the grill"
    variation_words = MEATS
    paper_success_10_demos = 68
    paper_keyframes = 5.0

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        grill_xy = np.array([rng.uniform(0.46, 0.54), rng.uniform(-0.06, 0.06)])
        grill_yaw = float(rng.uniform(-0.35, 0.35))
        world.load_urdf("grill", grill.grill_urdf(), [*grill_xy, 0.0], quat_from_axis_angle([0, 0, 1], grill_yaw),
                        fixed=True)
        c, s = np.cos(grill_yaw), np.sin(grill_yaw)
        rot = np.array([[c, -s], [s, c]])
        chicken_side = 1.0 if rng.random() < 0.5 else -1.0
        for meat, side in (("chicken", chicken_side), ("steak", -chicken_side)):
            local = np.array([rng.uniform(-0.06, 0.06), side * (MEAT_OFFSET_Y + rng.uniform(-0.008, 0.008))])
            xy = grill_xy + rot @ local
            yaw = grill_yaw + rng.uniform(-0.25, 0.25)
            turn = quat_from_axis_angle([0, 0, 1], yaw)
            if meat == "chicken":
                # A drumstick lying down: the cylinder's axis (its local z) turned to horizontal.
                quat = quat_multiply(turn, quat_from_axis_angle([0, 1, 0], np.pi / 2))
                world.add_cylinder("chicken", CHICKEN_RADIUS, CHICKEN_LENGTH,
                                   [*xy, grill.BAR_TOP + CHICKEN_RADIUS + 0.001], quat, rgba=CHICKEN_RGBA,
                                   mass=0.12)
                # A lying cylinder has nothing to stop it rolling once nudged (set down, or touched
                # by a closing finger): a little rolling friction, as real meat has.
                p.changeDynamics(world.bodies["chicken"].body_id, -1, rollingFriction=0.001,
                                 spinningFriction=0.001, physicsClientId=world.client)
            else:
                world.add_box("steak", list(STEAK_HALF), [*xy, grill.BAR_TOP + STEAK_HALF[2] + 0.001], turn,
                              rgba=STEAK_RGBA, mass=0.15)

    def _grill_frame(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = world.body_pose("grill")
        return pos[:2], quat_to_matrix(quat)[:2, :2]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        meat = MEATS[self.variation]
        pos, quat = world.body_pose(meat)
        axes = quat_to_matrix(quat)
        long_axis = axes[:, 2] if meat == "chicken" else axes[:, 0]
        # Fingers close across the meat's long axis (top_down_quat(yaw) closes them across yaw).
        yaw = _motion.half_turn_yaw(np.arctan2(long_axis[1], long_axis[0]))
        q = top_down_quat(yaw)
        grasp = pos + np.array([0.0, 0.0, STEAK_GRASP_RAISE if meat == "steak" else 0.0])
        gxy, grot = self._grill_frame(world)
        local = grot.T @ (pos[:2] - gxy)
        side = 1.0 if local[1] >= 0 else -1.0
        out = grot @ np.array([0.0, side])
        yield Waypoint(grasp + [0, 0, 0.12], q, gripper_open=True, ignore_collisions=False)
        yield Waypoint(grasp, q, gripper_open=False, ignore_collisions=True)
        lift = np.array([*(grasp[:2] + LIFT_OUT * out), LIFT_HEIGHT])
        yield Waypoint(lift, q, gripper_open=False, ignore_collisions=True)
        # Put it down where it really hangs in the hand: the meat's offset from the tool point
        # (xy and the height of its lowest point) as measured now, after the lift.
        tool, _ = world.tool_pose()
        held, _ = world.body_pose(meat)
        lowest = p.getAABB(world.bodies[meat].body_id, physicsClientId=world.client)[0][2]
        side_xy = gxy + grot @ np.array([local[0], side * SIDE_DISTANCE])
        place = np.array([*(side_xy - (held[:2] - tool[:2])), DROP_CLEARANCE + tool[2] - lowest])
        yield Waypoint(place, q, gripper_open=True, ignore_collisions=True)
        yield Waypoint(place + [0, 0, 0.12], q, gripper_open=True, ignore_collisions=True)

    def success(self, world: World) -> bool:
        meat = MEATS[self.variation]
        body = world.bodies[meat].body_id
        if world.is_grasping(meat):
            return False
        # On the table: its lowest point at table height (a meat still on the bars is 8.8 cm up).
        lowest = p.getAABB(body, physicsClientId=world.client)[0][2]
        if lowest > 0.01:
            return False
        # Away from the grill: nothing of the grill within SIDE_CLEARANCE (leaning on its side fails).
        near = p.getClosestPoints(body, world.bodies["grill"].body_id, distance=SIDE_CLEARANCE,
                                  physicsClientId=world.client)
        return not near
