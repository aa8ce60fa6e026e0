"""Executes gripper-pose targets on the simulated Panda: the same code runs the oracle's demos and
the agent's predicted actions during evaluation.

A target is reached in one of two motion modes, the PerAct/RLBench "ignore collisions" flag:
- ``ignore_collisions=False``: IK for the goal, then an OMPL RRTConnect path in joint space that
  avoids every body except those already touching the robot or held in the gripper;
- ``ignore_collisions=True``: a straight Cartesian line through IK (contacts allowed: pushing,
  pulling, inserting).
Paths run on physics-step budgets at ``SimConfig.max_joint_speed``, never on the wall clock, so a
demo's outcome does not depend on the machine's speed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peract_data.demos import Waypoint
from peract_data.errors import MotionError
from peract_data.geometry import quat_angle_between
from peract_data.sim.kinematics import IKError, PandaKinematics
from peract_data.sim.planning import PlanningError, cartesian_path, interpolate_joint_path, plan_joint_path
from peract_data.sim.world import World


@dataclass
class MotionResult:
    reached: bool
    position_error: float
    rotation_error: float
    steps: int


class MotionExecutor:
    def __init__(self, world: World, kinematics: PandaKinematics | None = None, seed: int = 0):
        self.world = world
        self.kin = kinematics or PandaKinematics()
        self.seed = int(seed)
        self.motion_count = 0
        self.ignore_collisions = False
        """Flag of the motion in progress (recorded per frame)."""

    # ---- planning -----------------------------------------------------------------------
    def _touching_bodies(self) -> set[int]:
        w = self.world
        touching = set()
        for info in w.bodies.values():
            if info.body_id != w.robot and w.contacts(w.robot, info.body_id):
                touching.add(info.body_id)
        return touching

    def plan(self, position, quaternion, ignore_collisions: bool) -> list[np.ndarray]:
        """Joint path from the current configuration to the tool pose; raises MotionError."""
        w = self.world
        q_now, _ = w.arm_state()
        rng = np.random.default_rng(self.seed * 1000 + self.motion_count)
        try:
            if ignore_collisions:
                return cartesian_path(self.kin, q_now, np.asarray(position), np.asarray(quaternion))
            q_goal = self.kin.ik(np.asarray(position), np.asarray(quaternion), q_now, rng=rng)
        except IKError as e:
            raise MotionError(f"no IK solution for target {np.round(position, 3).tolist()}: {e}",
                              reason="ik_unreachable") from e
        except PlanningError as e:
            raise MotionError(f"straight-line motion failed: {e}", reason="plan_failed") from e
        ignore = self._touching_bodies()
        state = w.save_state()
        try:
            return plan_joint_path(q_now, q_goal, lambda q: w.config_is_free(q, ignore), self.kin.lower,
                                   self.kin.upper, seed=int(rng.integers(2**31 - 1)))
        except PlanningError as e:
            raise MotionError(f"no collision-free path: {e}", reason="plan_failed") from e
        finally:
            w.restore_state(state)
            w.remove_state(state)

    # ---- execution ----------------------------------------------------------------------
    def follow(self, path: list[np.ndarray]) -> int:
        """Track a joint path at the configured joint speed, then settle. Returns physics steps."""
        w = self.world
        cfg = w.config
        dense = interpolate_joint_path(path, cfg.max_joint_speed * cfg.time_step)
        steps = 0
        for q in dense[1:]:
            w.set_arm_target(q)
            w.step()
            steps += 1
        for _ in range(cfg.settle_steps):
            _, v = w.arm_state()
            if np.max(np.abs(v)) < 0.02:
                break
            w.step()
            steps += 1
        return steps

    def set_gripper(self, open_: bool) -> None:
        w = self.world
        if open_ == w.gripper_open:
            return
        w.set_gripper(open_)
        w.step(w.config.gripper_steps)
        if not open_:
            w.weld_grasped()

    def move_to(self, position, quaternion, gripper_open: bool, ignore_collisions: bool) -> MotionResult:
        """Reach a tool pose with the given motion mode, then set the gripper. Raises MotionError
        when no IK solution or path exists; a reached pose is checked against the target."""
        self.ignore_collisions = bool(ignore_collisions)
        path = self.plan(position, quaternion, ignore_collisions)
        self.motion_count += 1
        steps = self.follow(path)
        pos, quat = self.world.tool_pose()
        pos_err = float(np.linalg.norm(pos - np.asarray(position)))
        rot_err = quat_angle_between(quat, quaternion)
        if gripper_open == self.world.gripper_open:
            # Hold still for one recording period so that a recorded frame sees the arm at rest:
            # the keyframe heuristic finds a waypoint without a gripper change only from that stop.
            self.world.step(self.world.config.record_every)
        self.set_gripper(gripper_open)
        return MotionResult(pos_err < 0.01 and rot_err < 0.05, pos_err, rot_err, steps)

    def execute(self, waypoint: Waypoint) -> MotionResult:
        return self.move_to(waypoint.position, waypoint.quaternion, waypoint.gripper_open,
                            waypoint.ignore_collisions)

