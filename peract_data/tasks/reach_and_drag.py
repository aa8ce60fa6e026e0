"""reach_and_drag: use a stick to drag the cube onto the target of the named colour (20 variations).

Paper (Appendix A, "Drag Stick"): 1 block, 1 stick and 4 coloured target squares (RLBench's
``reach_and_drag`` with three more targets of random colours); the target colours are sampled
from the full set of 20 colour instances; "use the stick to drag the cube onto the ___ target";
success when some part of the block is inside the specified target area.

Variation v names ``COLOR_NAMES[v]``; the other three targets get three distinct colours drawn
from the other 19. Scene: a 4 cm cube at the far side of the workspace; the 4 targets (8 cm
squares, flat and collision-free like ``slide_block_to_color_target``'s) lie 0.17-0.19 m from it
towards the robot, 40 degrees apart, colours shuffled over the places; the stick (a
32 x 2 x 3 cm bar, 50 g) lies on the table off to one side, roughly along x, clear of the rest.

Oracle (6 waypoints): a collision-free move above one end of the stick; straight down and close
(5 cm from that end, the fingers across the bar); straight up; a straight line that turns the
stick across the drag direction and carries it above the cube's far side (the hand ``REACH`` to
one side of the cube, the bar's free part across the cube's path); straight down to just above
the table behind the cube, coming in from further out (``ABOVE_BACK``); and a straight drag that
pulls the cube, by contact with the bar only, onto the named target. Which end is grasped, which
way round the grasp is made and which side of the cube the hand takes are chosen so that the
wrist stays in range, the hand within comfortable reach, and the turn is least. Every target is
computed from where the stick really is in the hand when the waypoint is reached.

Why the descent comes in at a slant: a fast vertical stop with the arm stretched out (the
shoulder joint decelerating from 1 rad/s under the arm's weight) rings for ~0.1 s; the executor's
settle check can end at a zero crossing of that ringing, and the one dwell frame then shows the
arm moving > 0.1 rad/s, so the keyframe heuristic misses the stop (counts in
docs/experiments.md, "Oracle, keyframes and the action space").

Success: some part of the cube (its footprint, conservatively its inscribed circle as
``slide_block_to_color_target``) is inside the named target, the cube rests on the table, and the
robot itself never touched the cube (a step hook watches its contacts with the robot's links):
it must have been moved through the stick.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat, wrap_angle
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_colors

NUM_TARGETS = 4
CUBE_HALF = 0.02
CUBE_MASS = 0.1
CUBE_FRICTION = 0.5
CUBE_RGBA = (0.1, 0.7, 0.2, 1.0)
CUBE_REGION = ((0.54, 0.62), (-0.08, 0.08))
TARGET_HALF = 0.04
TARGET_DISTANCE = (0.17, 0.19)
"""From the cube's centre to each target's centre."""
TARGET_SPREAD = np.deg2rad(40.0)
TARGET_JITTER = np.deg2rad(10.0)
"""The targets' directions from the cube: pi (towards the robot) + (k - 1.5) * TARGET_SPREAD, all
turned by a common random angle within +-TARGET_JITTER."""
STICK_SIZE = (0.32, 0.02, 0.03)
"""Length, width, height of the stick, metres."""
STICK_MASS = 0.05
STICK_FRICTION = 0.8
STICK_RGBA = (0.6, 0.4, 0.2, 1.0)
STICK_REGION = ((0.38, 0.46), (0.28, 0.34))
"""The stick's centre: x and |y| (its side, +y or -y, drawn at random)."""
STICK_YAW = (-0.3, 0.3)
"""Its yaw: roughly along x, beside the targets."""
STICK_CLEARANCE = 0.07
"""Least distance from the stick's axis segment to a target's or the cube's centre."""

GRIP_FROM_END = 0.05
"""The fingers close this far from the grasped end of the stick."""
GRASP_BELOW_TOP = 0.01
"""Tool point this far below the stick's top: the fingertips stay ~1 cm above the table."""
LIFT_BOTTOM = (0.08, 0.11, 0.14, 0.18)
"""Heights of the stick's lowest point after the lift, tried in turn until the lift is long enough
for the keyframe heuristic (MIN_LIFT)."""
MIN_LIFT = 0.3
"""rad: the least largest-joint motion of the lift (it starts after the 0.3 s of closing, which
count towards the heuristic's 0.4 s)."""
ABOVE_PLACE = (0.12, 0.16, 0.20, 0.25, 0.30)
"""Heights of the stick's lowest point above the place, tried in turn until the descent and the
carry before it are long enough for the keyframe heuristic (MIN_DESCENT, MIN_CARRY)."""
ABOVE_BACK = 0.12
"""The point above the place is also this much further from the target: the stick comes down
towards the target, which spares the shoulder a fast vertical stop (see the module docstring)."""
MIN_DESCENT = 0.45
"""rad: the least largest-joint motion of the descent (at 1 rad/s: > 4 recorded frames)."""
MIN_CARRY = 0.5
"""rad: the least largest-joint motion of the carry from the lift to above the place (where the
stick lies near the cube, the carry is short)."""
PLACE_BOTTOM = 0.008
"""Height of the stick's lowest point while dragging: off the table, low on the cube."""
REACH = 0.14
"""Along the stick, from the fingers to the cube's centre: the bar covers the cube with ~9 cm to spare."""
BEHIND_GAP = 0.015
"""Gap between the stick and the cube's far face before the drag."""
SLIDE_ON = 0.025
"""The cube slides on about this far after the stick stops (measured over seeds 0-9): the drag
stops this much short, so that the cube comes to rest near the target's centre."""
HAND_REACH = (0.33, 0.68)
"""Horizontal distances from the robot's base within which the hand is comfortable."""
WRIST_LIMIT = 2.6
"""|joint 7| allowed for the poses of the turn (the joint's limit is 2.90 rad)."""


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


class ReachAndDrag(Task):
    name = "reach_and_drag"
    template = "use the stick to drag the cube onto the ___ target"
    goal_colours = COLORS
    variation_words = COLOR_NAMES
    paper_success_10_demos = 36
    paper_keyframes = 6.0

    # ---- scene ----------------------------------------------------------------------------------
    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.color = COLOR_NAMES[self.variation]
        colors = [self.color] + other_colors(self.color, rng, NUM_TARGETS - 1)
        colors = [colors[i] for i in rng.permutation(NUM_TARGETS)]
        (cx0, cx1), (cy0, cy1) = CUBE_REGION
        cube = np.array([rng.uniform(cx0, cx1), rng.uniform(cy0, cy1)])
        world.add_box("cube", [CUBE_HALF] * 3, [*cube, CUBE_HALF + 0.0005],
                      quat_from_axis_angle([0, 0, 1], rng.uniform(-np.pi / 4, np.pi / 4)), rgba=CUBE_RGBA,
                      mass=CUBE_MASS, friction=CUBE_FRICTION)
        jitter = rng.uniform(-TARGET_JITTER, TARGET_JITTER)
        self.targets: dict[str, tuple[np.ndarray, float]] = {}
        for k, color in enumerate(colors):
            angle = np.pi + (k - 1.5) * TARGET_SPREAD + jitter
            xy = cube + rng.uniform(*TARGET_DISTANCE) * np.array([np.cos(angle), np.sin(angle)])
            yaw = float(angle)
            world.add_box(f"target_{color}", [TARGET_HALF, TARGET_HALF, 0.0005], [*xy, 0.0005],
                          quat_from_axis_angle([0, 0, 1], yaw), rgba=COLORS[color], mass=0.0, collision=False)
            self.targets[color] = (xy, yaw)
        side = 1.0 if rng.random() < 0.5 else -1.0
        (sx0, sx1), (sy0, sy1) = STICK_REGION
        keep_clear = [cube] + [xy for xy, _ in self.targets.values()]
        for _ in range(1000):
            centre = np.array([rng.uniform(sx0, sx1), side * rng.uniform(sy0, sy1)])
            yaw = rng.uniform(*STICK_YAW)
            axis = np.array([np.cos(yaw), np.sin(yaw)]) * STICK_SIZE[0] / 2
            if all(_motion.segment_distance(q, centre - axis, centre + axis) >= STICK_CLEARANCE for q in keep_clear):
                break
        else:  # pragma: no cover - the regions are laid out so that this does not happen
            raise RuntimeError("reach_and_drag: no place for the stick")
        world.add_box("stick", [s / 2 for s in STICK_SIZE], [*centre, STICK_SIZE[2] / 2 + 0.0005],
                      quat_from_axis_angle([0, 0, 1], yaw), rgba=STICK_RGBA, mass=STICK_MASS,
                      friction=STICK_FRICTION)
        self.cube_touched = False
        self._robot, self._cube = world.robot, world.bodies["cube"].body_id
        world.step_hooks.append(self._track_touch)

    def _track_touch(self, world: World) -> None:
        if not self.cube_touched and p.getContactPoints(self._robot, self._cube, physicsClientId=world.client):
            self.cube_touched = True

    # ---- oracle -----------------------------------------------------------------------------------
    def _stick_lowest(self, world: World) -> float:
        return float(p.getAABB(world.bodies["stick"].body_id, physicsClientId=world.client)[0][2])

    def _plan(self, world: World) -> tuple:
        """Choose the grasped end and the hand's side of the cube. Returns (grasp yaw, final yaw,
        the point B behind the cube that the stick's axis passes through, the direction r along
        the stick from the hand to its free end, the drag direction d, the drag length, the grip
        point)."""
        cube, _ = world.body_pose("cube")
        target, _ = self.targets[self.color]
        d = _unit(target - cube[:2])
        u = np.array([-d[1], d[0]])
        behind = cube[:2] - d * (CUBE_HALF + STICK_SIZE[1] / 2 + BEHIND_GAP)
        drag = float(np.linalg.norm(target - cube[:2])) + BEHIND_GAP - SLIDE_ON
        centre, sq = world.body_pose("stick")
        a = quat_to_matrix(sq)[:2, 0]
        best, best_key = None, None
        # Both grasp yaws (a half turn apart: the same grasp, another wrist angle), both ends of
        # the stick and both sides of the cube for the hand.
        for grasp_yaw in (_motion.half_turn_yaw(float(np.arctan2(a[1], a[0]))),
                          wrap_angle(_motion.half_turn_yaw(float(np.arctan2(a[1], a[0]))) + np.pi)):
            h = 1.0 if np.dot([np.cos(grasp_yaw), np.sin(grasp_yaw)], a) > 0 else -1.0
            for sigma in (1.0, -1.0):
                r = sigma * u
                hand0 = behind - r * REACH
                hand1 = hand0 + d * drag
                for eps in (1.0, -1.0):
                    grip = centre[:2] + eps * a * (STICK_SIZE[0] / 2 - GRIP_FROM_END)
                    f = -eps * h  # the free end lies along f * (hand x) once grasped
                    turn = wrap_angle(float(np.arctan2(f * r[1], f * r[0])) - grasp_yaw)
                    final_yaw = grasp_yaw + turn  # the representative the wrist actually reaches
                    wrists = [_motion.wrist_estimate(grasp_yaw, grip), _motion.wrist_estimate(final_yaw, hand0),
                              _motion.wrist_estimate(final_yaw, hand1)]
                    reach = [float(np.linalg.norm(x)) for x in (grip, hand0, hand1)]
                    ok = all(abs(w) <= WRIST_LIMIT for w in wrists) and all(
                        HAND_REACH[0] <= x <= HAND_REACH[1] for x in reach)
                    key = (not ok, abs(turn) + 0.25 * max(abs(w) for w in wrists))
                    if best_key is None or key < best_key:
                        best_key, best = key, (grasp_yaw, final_yaw, behind, r, d, drag, grip)
        return best

    def _tool_for_stick(self, world: World, centre_xy: np.ndarray, bottom: float, turn: float) -> np.ndarray:
        """The tool position that puts the stick's centre at ``centre_xy`` and its lowest point at
        ``bottom`` after the hand turns by ``turn`` about z (the stick turning with it, as it
        hangs in the hand now)."""
        tool, _ = world.tool_pose()
        stick, _ = world.body_pose("stick")
        c, s = np.cos(turn), np.sin(turn)
        rel = stick[:2] - tool[:2]
        rel = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
        return np.array([*(centre_xy - rel), bottom + tool[2] - self._stick_lowest(world)])

    def _rise(self, world: World, low: np.ndarray, quat: np.ndarray, offsets, min_motion: float,
              min_approach: float = 0.0) -> np.ndarray:
        """The first of ``offsets`` (3-vectors) for which the straight move between ``low`` and
        ``low + offset`` moves some joint at least ``min_motion``, and the move from where the arm
        is now to ``low + offset`` at least ``min_approach`` (IK from the arm's configuration now),
        so that each move's end gets a keyframe of its own; the last one if none does."""
        q_now, _ = world.arm_state()
        for offset in offsets:
            qs = _motion.ik_chain(q_now, (low + offset, quat), (low, quat))
            if qs is None:
                continue
            q_high, q_low = qs
            if (_motion.joint_motion(q_low, q_high) >= min_motion
                    and _motion.joint_motion(q_high, q_now) >= min_approach):
                return np.asarray(offset, np.float64)
        return np.asarray(offsets[-1], np.float64)

    def oracle(self, world: World) -> Iterator[Waypoint]:
        grasp_yaw, final_yaw, behind, r, d, drag, grip = self._plan(world)
        q_grasp = top_down_quat(grasp_yaw)
        top = world.body_pose("stick")[0][2] + STICK_SIZE[2] / 2
        grasp = np.array([*grip, top - GRASP_BELOW_TOP])
        yield Waypoint(grasp + [0, 0, _motion.PRE_GRASP_ABOVE], q_grasp, gripper_open=True, ignore_collisions=False)
        yield Waypoint(grasp, q_grasp, gripper_open=False, ignore_collisions=True)
        tool, _ = world.tool_pose()
        lowest = self._stick_lowest(world)
        rise = self._rise(world, tool, q_grasp, [(0.0, 0.0, b - lowest) for b in LIFT_BOTTOM], MIN_LIFT)
        yield Waypoint(tool + rise, q_grasp, gripper_open=False, ignore_collisions=True)
        # Turn the stick across the drag direction and carry it over the cube's far side. The
        # turn comes from the stick's real yaw in the hand (it may have slipped a little).
        _, tq = world.tool_pose()
        turn = wrap_angle(final_yaw - _motion.quat_yaw(tq))
        q_final = top_down_quat(_motion.quat_yaw(tq) + turn)
        stick_centre = behind + r * (STICK_SIZE[0] / 2 - GRIP_FROM_END - REACH)
        place = self._tool_for_stick(world, stick_centre, PLACE_BOTTOM, turn)
        back = -d * ABOVE_BACK
        above = self._rise(world, place, q_final, [(back[0], back[1], h) for h in ABOVE_PLACE], MIN_DESCENT,
                           MIN_CARRY)
        yield Waypoint(place + above, q_final, gripper_open=False, ignore_collisions=True)
        place = self._tool_for_stick(world, stick_centre, PLACE_BOTTOM, 0.0)
        yield Waypoint(place, q_final, gripper_open=False, ignore_collisions=True)
        yield Waypoint(place + np.array([*(d * drag), 0.0]), q_final, gripper_open=False, ignore_collisions=True)

    # ---- success ----------------------------------------------------------------------------------
    def success(self, world: World) -> bool:
        target, angle = self.targets[self.color]
        cube, _ = world.body_pose("cube")
        rel = cube[:2] - target
        c, s = np.cos(-angle), np.sin(-angle)
        local = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
        inside = bool(np.all(np.abs(local) < TARGET_HALF + CUBE_HALF))
        return inside and cube[2] < 2 * CUBE_HALF and not self.cube_touched
