"""turn_tap: turn the left or the right handle of a faucet (2 variations).

Paper (Appendix A, "Turn Tap"): 1 faucet with 2 handles; turn either the left or the right
handle, left and right defined with respect to the faucet's orientation. Success metric: the
revolute joint of the specified handle is at least 90 degrees off from its starting position.

Here the faucet (``assets/tap.py``) faces the robot within +-45 degrees of yaw; "left" is the
faucet's own left as seen from its front (faucet +y), so it moves with the faucet's rotation. The
oracle makes the paper's two keyframes: a collision-free move that puts the open fingers around
the handle's bar, centred on its joint axis (the gripper closes there), then a straight-line yaw
rotation of 100 degrees about that axis.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, top_down_quat, wrap_angle
from peract_data.sim.world import World
from peract_data.tasks.assets import tap
from peract_data.tasks.base import Task

SIDES = ("left", "right")
TURN = np.deg2rad(100.0)       # > 90 degrees: margin for the bar lagging the fingers a little
GRASP_ABOVE_BAR = 0.004        # tool point above the bar's centre: fingertips ~7 mm below it


class TurnTap(Task):
    name = "turn_tap"
    template = "turn ___ tap"
    variation_words = SIDES
    paper_success_10_demos = 72
    paper_keyframes = 2.0

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        xy = np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.12, 0.12)])
        self.yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
        world.load_urdf("faucet", tap.tap_urdf(), [*xy, 0.0], quat_from_axis_angle([0, 0, 1], self.yaw))
        body = world.bodies["faucet"].body_id
        for j in tap.JOINT_INDEX.values():
            # A deliberate friction motor (load_urdf released the default one): the handles stay
            # where they are left instead of swinging when brushed.
            p.setJointMotorControl2(body, j, p.VELOCITY_CONTROL, targetVelocity=0.0,
                                    force=tap.HANDLE_FRICTION_TORQUE, physicsClientId=world.client)
        self.start_angle = {side: world.joint_position("faucet", j) for side, j in tap.JOINT_INDEX.items()}

    def handle_axis(self, world: World, side: str) -> np.ndarray:
        """World position of the handle's joint axis at the bar's centre height."""
        pos, quat = world.body_pose("faucet")
        sign = 1.0 if side == "left" else -1.0
        local = (0.0, sign * tap.HANDLE_OFFSET_Y, tap.BAR_CENTER_Z)
        return np.asarray(p.multiplyTransforms(pos, quat, local, (0, 0, 0, 1))[0])

    def oracle(self, world: World) -> Iterator[Waypoint]:
        side = SIDES[self.variation]
        axis = self.handle_axis(world, side)
        # Fingers close across the bar: along the faucet's x axis turned by the handle's angle.
        # Gripper yaw 0 closes along world y (90 degrees from x), hence the -90 degrees. The
        # gripper is symmetric under a half turn: take the yaw in [-90, 90] degrees, then turn
        # 100 degrees towards yaw 0 (the metric counts either direction), which keeps the wrist
        # joint (about 0.785 - yaw when pointing down) well inside its limits.
        across = self.yaw + world.joint_position("faucet", tap.JOINT_INDEX[side])
        yaw = wrap_angle(across - np.pi / 2)
        if yaw > np.pi / 2:
            yaw -= np.pi
        elif yaw < -np.pi / 2:
            yaw += np.pi
        grasp = axis + np.array([0.0, 0.0, GRASP_ABOVE_BAR])
        yield Waypoint(grasp, top_down_quat(yaw), gripper_open=False, ignore_collisions=False)
        turned = top_down_quat(yaw + (TURN if yaw <= 0 else -TURN))
        yield Waypoint(grasp, turned, gripper_open=False, ignore_collisions=True)

    def turned_by(self, world: World, side: str) -> float:
        return abs(world.joint_position("faucet", tap.JOINT_INDEX[side]) - self.start_angle[side])

    def success(self, world: World) -> bool:
        return bool(self.turned_by(world, SIDES[self.variation]) >= np.pi / 2)
