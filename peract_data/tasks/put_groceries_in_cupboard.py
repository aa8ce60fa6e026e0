"""put_groceries_in_cupboard: put the named one of nine groceries in the cupboard (9 variations).

Paper (Appendix A): 9 YCB objects and 1 cupboard that hovers in the air like magic; "put the ___
in the cupboard"; success when the specified object is inside the cupboard. Here the groceries
(``assets/cupboard.py``: crackers, chocolate jello, strawberry jello, soup, tuna, spam, coffee,
mustard, sugar, RLBench's names and order) are boxes and upright cylinders of distinct sizes and
colours, all nine always on the table at random non-overlapping poses, and the cupboard hangs
19 cm above the table (3 cm above the tallest item) to the robot's left or right, its opening
facing the robot.

Oracle (6 waypoints; the paper's RLBench oracle averages 5 keyframes): above the item (planned),
down and close (fingers across its narrow side, 2.5 cm below its top), straight up until it clears
the cupboard's floor, in front of the cupboard (planned, the item square to the opening), straight
in and release just above the floor, straight back out. The grasp yaw of a can (any would do) is
the first of a few whose hand clears the neighbours (a box has one: across its narrow side); the
layout is redrawn until the named item has one. The in-front and inside poses come from where
the item really hangs in the hand; the lift height, the in-front distance and the half turn of
the hand are picked by predicting the executor (``_motion``) so that every motion works, the held
item clears the scenery and the carry is a direct swing long enough for a keyframe (picked from
the start, then again from where the arm really is after the grasp and after the lift).

Success: the named item's centre is inside the cupboard (between its walls, floor and ceiling, at
least ``SUCCESS_MARGIN`` behind the front plane) and the gripper does not hold it. Another item
inside does not count.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import cupboard as cb
from peract_data.tasks.assets.cupboard import GROCERIES, Cupboard, CupboardPose, Grocery
from peract_data.tasks.base import Task

ITEM_REGION = ((0.34, 0.64), (-0.38, 0.38))
"""Where item centres are drawn (x, y ranges, robot base frame), within ``ITEM_REACH``."""
ITEM_REACH = (0.40, 0.68)
ITEM_GAP = 0.03
"""Least clearance between two items' footprint circles."""
CUPBOARD_CLEARANCE = 0.12
"""Least distance from an item's centre to the cupboard's footprint (it hangs over the table)."""
MAX_LAYOUTS = 1000
GRASP_BELOW_TOP = 0.025
"""The tool point this far below the item's top (the palm is 3.5 cm above the tool point)."""
MIN_GRASP_Z = 0.018
"""...but at least this high, so that the fingertips (1 cm below it) clear the table."""
HAND_HALF = (0.045, 0.115)
"""Half extents of the hand's footprint (across the fingers' closing axis, along it) with 1 cm to
spare, for the layout's neighbour check; the hand is 3.5 cm and more above the tool point."""
FINGER_HALF = (0.025, 0.065)
"""The same for the open fingers, which reach down to the tool point."""
CAN_YAWS = np.radians([0.0, 30.0, -30.0, 60.0, -60.0, 90.0])
"""Grasp yaws tried for a can, relative to the direction from the robot base to it."""
LIFT_CLEARANCE = (0.03, 0.06, 0.10, 0.15, 0.20, 0.25)
"""Candidate heights of the item's underside above the cupboard's floor after the lift."""
INSERT_DEPTH = 0.09
"""The item's centre ends this far behind the cupboard's front plane."""
INSERT_STARTS = (0.03, 0.07, 0.11, 0.16, 0.22, 0.28)
"""Candidates: before going in, the item's front this far in front of the front plane."""
RELEASE_GAP = 0.006
RETREAT = (0.14, 0.0, 0.03)
"""Back out of the cupboard (along the opening's axis) and up, metres."""
SUCCESS_MARGIN = 0.02
MAX_CARRY_MOTION = 2.0


def _rect_hits_circle(centre, yaw: float, half: tuple[float, float], point, radius: float) -> bool:
    """Whether a rectangle (``half``: along yaw, across it) overlaps a circle."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(point)[:2] - np.asarray(centre)[:2]
    local = np.abs(np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]))
    nearest = np.minimum(local, half)
    return bool(np.linalg.norm(local - nearest) < radius)


class PutGroceriesInCupboard(Task):
    name = "put_groceries_in_cupboard"
    template = "put the ___ in the cupboard"
    variation_words = tuple(item.name for item in GROCERIES)
    paper_success_10_demos = 0
    paper_keyframes = 5.0

    @property
    def item(self) -> Grocery:
        return GROCERIES[self.variation]

    @staticmethod
    def body_name(item: Grocery) -> str:
        return item.name.replace(" ", "_")

    # ---- scene -------------------------------------------------------------------------------
    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.cupboard = Cupboard(world, CupboardPose.sample(rng))
        layout = self._layout(rng)
        for item, (xy, yaw) in zip(GROCERIES, layout):
            pos = [xy[0], xy[1], item.size[2] + 0.001]
            quat = quat_from_axis_angle([0, 0, 1], yaw)
            if item.shape == "box":
                world.add_box(self.body_name(item), list(item.size), pos, quat, rgba=item.rgba, mass=item.mass)
            else:
                world.add_cylinder(self.body_name(item), item.size[0], item.height, pos, quat, rgba=item.rgba,
                                   mass=item.mass)

    def _layout(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """(position, yaw) of each item of ``GROCERIES``, with a grasp for the named one."""
        draw = _motion.uniform_xy(rng, ITEM_REGION)

        def attempt() -> list[tuple[np.ndarray, float]] | None:
            placed: list[tuple[np.ndarray, float]] = []
            for item in GROCERIES:
                for _ in range(100):
                    xy = draw()
                    if not ITEM_REACH[0] <= np.linalg.norm(xy) <= ITEM_REACH[1]:
                        continue
                    if self._near_cupboard(xy):
                        continue
                    if all(np.linalg.norm(xy - q) >= item.footprint_radius + other.footprint_radius + ITEM_GAP
                           for (q, _), other in zip(placed, GROCERIES)):
                        placed.append((xy, float(rng.uniform(-np.pi / 2, np.pi / 2))))
                        break
                else:
                    return None
            return placed if self._grasp_yaws(placed) else None

        return _motion.sample_layout(self.name, attempt, MAX_LAYOUTS)

    def _near_cupboard(self, xy: np.ndarray) -> bool:
        x, y, _ = self.cupboard_local([xy[0], xy[1], 0.0])
        dx = max(abs(x) - cb.DEPTH / 2, 0.0)
        dy = max(abs(y) - cb.WIDTH / 2, 0.0)
        return bool(np.hypot(dx, dy) < CUPBOARD_CLEARANCE)

    def cupboard_local(self, point) -> np.ndarray:
        pose = self.cupboard.pose
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        d = np.asarray(point, np.float64) - pose.position
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def _grasp_yaws(self, layout: list[tuple[np.ndarray, float]]) -> list[float]:
        """Top-down grasp yaws of the named item (the yaw of the hand's x, across the closing
        axis) whose hand and open fingers clear every other item that stands high enough to be
        in their way."""
        item = self.item
        xy, yaw = layout[self.variation]
        if item.shape == "box":
            candidates = [_motion.half_turn_yaw(yaw)]
        else:
            bearing = float(np.arctan2(xy[1], xy[0]))
            candidates = [_motion.half_turn_yaw(bearing + a) for a in CAN_YAWS]
        grasp_z = self._grasp_z(item)
        ok = []
        for g in candidates:
            clear = True
            for k, (q, _) in enumerate(layout):
                if k == self.variation:
                    continue
                other = GROCERIES[k]
                r = other.footprint_radius
                if _rect_hits_circle(xy, g, FINGER_HALF, q, r) or (
                        other.height > grasp_z + 0.035 and _rect_hits_circle(xy, g, HAND_HALF, q, r)):
                    clear = False
                    break
            if clear:
                ok.append(g)
        return ok

    @staticmethod
    def _grasp_z(item: Grocery) -> float:
        return max(item.height - GRASP_BELOW_TOP, MIN_GRASP_Z)

    # ---- oracle ------------------------------------------------------------------------------
    def oracle(self, world: World) -> Iterator[Waypoint]:
        name = self.body_name(self.item)
        layout = []
        for item in GROCERIES:
            pos, quat = world.body_pose(self.body_name(item))
            layout.append((pos[:2], _motion.quat_yaw(quat)))
        pos, _ = world.body_pose(name)
        yaws = self._grasp_yaws(layout) or [layout[self.variation][1]]
        grasp_at = np.array([pos[0], pos[1], pos[2] - self.item.size[2] + self._grasp_z(self.item)])
        pre, grasp, lift, start, turn = self._choose(world, grasp_at, yaws)
        yield pre
        yield grasp
        # Planned again from where the arm and the item really are now (the choice above was
        # predicted from the start): the lift and the in-front distance, preferred ones first.
        body = world.bodies[name].body_id
        held = _motion.in_tool_frame(world, name)
        below = grasp.position[2] - (world.body_pose(name)[0][2] - self.item.size[2])
        lifts = [lift] + [Waypoint(np.array([*grasp.position[:2], cb.FLOOR_Z + c + below]), grasp.quaternion,
                                   gripper_open=False, ignore_collisions=True) for c in LIFT_CLEARANCE]
        options = [(lf, st) for lf in lifts for st in [start] + list(INSERT_STARTS)]
        plans = [[lf] + self._insertion(held, st, turn) for lf, st in options]
        plan = _motion.first_workable(
            world, plans, carried=(body, held),
            accept=lambda q, qs: _motion.MIN_FREE_MOTION <= _motion.joint_motion(qs[0], qs[1]) <= MAX_CARRY_MOTION)
        start = options[next(k for k, pl in enumerate(plans) if pl is plan)][1]
        yield plan[0]
        # ...and the in-front distance once more after the lift.
        held = _motion.in_tool_frame(world, name)
        tails = [self._insertion(held, st, turn) for st in [start] + list(INSERT_STARTS)]
        yield from _motion.first_workable(
            world, tails, carried=(body, held),
            accept=lambda q, qs: _motion.joint_motion(q, qs[0]) >= _motion.MIN_FREE_MOTION)

    def _insert_quat(self, turn: bool) -> np.ndarray:
        return top_down_quat(self.cupboard.pose.yaw + (np.pi if turn else 0.0))

    def _insertion(self, held: np.ndarray, start: float, turn: bool) -> list[Waypoint]:
        """In front of the cupboard (planned), straight in and release, straight back out, for
        the item held at ``held`` (its pose in the tool frame)."""
        cup = self.cupboard
        q_insert = self._insert_quat(turn)
        rot = quat_to_matrix(q_insert)
        item = self.item
        held_rot = rot @ held[:3, :3]
        # The item's extents along the cupboard's axis and down, as it will be held.
        half = np.array(item.size)
        ahead = float(np.sum(np.abs(held_rot.T @ cup.inward) * half))
        below = float(np.sum(np.abs(held_rot.T @ np.array([0.0, 0.0, 1.0])) * half))
        target = cup.to_world([cb.FRONT_X + INSERT_DEPTH, 0.0, cb.FLOOR_Z + below + RELEASE_GAP])
        inside = target - rot @ held[:3, 3]
        travel = INSERT_DEPTH + ahead + start
        back = -RETREAT[0] * cup.inward + np.array([0.0, 0.0, RETREAT[2]])
        return [
            Waypoint(inside - travel * cup.inward, q_insert, gripper_open=False, ignore_collisions=False),
            Waypoint(inside, q_insert, gripper_open=True, ignore_collisions=True),
            Waypoint(inside + back, q_insert, gripper_open=True, ignore_collisions=True),
        ]

    def _choose(self, world: World, grasp_at: np.ndarray, yaws: list[float]):
        """(pre-grasp, grasp, lift, insertion start, half turn at the cupboard): the first
        candidates after which every motion is predicted to work (the held item clearing the
        scenery while carried) and the carry to the cupboard is long enough for a keyframe of
        its own; the preferred ones when none is."""
        name = self.body_name(self.item)
        body = world.bodies[name].body_id
        q_now, _ = world.arm_state()
        first = None
        for yaw in yaws:
            q_grasp = top_down_quat(yaw)
            # Of the two half turns at the cupboard, the one nearer the grasp's yaw first.
            d = (self.cupboard.pose.yaw - yaw + np.pi) % (2 * np.pi) - np.pi
            turns = (False, True) if abs(d) <= np.pi / 2 else (True, False)
            held = _motion.in_tool_frame(world, name, grasp_at, q_grasp)
            below = grasp_at[2] - (world.body_pose(name)[0][2] - self.item.size[2])
            pre = Waypoint(grasp_at + [0, 0, _motion.PRE_GRASP_ABOVE], q_grasp, gripper_open=True,
                           ignore_collisions=False)
            grasp = Waypoint(grasp_at, q_grasp, gripper_open=False, ignore_collisions=True)
            lifts = [Waypoint(np.array([grasp_at[0], grasp_at[1], cb.FLOOR_Z + c + below]), q_grasp,
                              gripper_open=False, ignore_collisions=True) for c in LIFT_CLEARANCE]
            for turn in turns:
                for start in INSERT_STARTS:
                    tail = self._insertion(held, start, turn)
                    for lift in lifts:
                        first = first or (pre, grasp, lift, start, turn)
                        wps = [pre, grasp, lift] + tail
                        try:
                            qs = _motion.predict(world, wps, q_now, ignore=[set()] + [{body}] * 5,
                                                 carried=[None, None, (body, held), (body, held), (body, held), None])
                        except _motion.Unworkable:
                            continue
                        if _motion.MIN_FREE_MOTION <= _motion.joint_motion(qs[2], qs[3]) <= MAX_CARRY_MOTION:
                            return pre, grasp, lift, start, turn
        return first

    # ---- success -----------------------------------------------------------------------------
    def success(self, world: World) -> bool:
        name = self.body_name(self.item)
        if world.is_grasping(name):
            return False
        pos, _ = world.body_pose(name)
        return self.cupboard.contains(pos, front_margin=SUCCESS_MARGIN)

