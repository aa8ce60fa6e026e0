"""place_cups: hang 1, 2 or 3 mugs by their handles on the spokes of a cup holder (3 variations).

Paper (Appendix A): 3 cups with handles and 1 cup holder with three spokes; "place ___ cups on
the cup holder"; success when N cups are on the cup holder, each on a separate spoke, "a very high
precision task where the handle of the cup has to be exactly aligned with the spoke". Variation
``k`` asks for ``N = k + 1`` cups; the blank is the count as the paper writes it ("place 1 cups
on the cup holder", as RLBench's ``'place %d cups on the cup holder'``).

Scene (``assets/cups.py``): the holder, a mug tree (a pole with three horizontal spokes 120 degrees
apart, 16 cm up, 10 cm long, each with a 4 mm upturned knob at its tip), at a random position
(x 0.44-0.50 m, |y| <= 6 cm) and yaw; three mugs (6 cm across, 8 cm tall, a closed loop handle
whose 1.8 x 2.6 cm hole runs tangent to the wall) upright on the table at random non-overlapping
positions at least 22 cm from the holder, with random yaws and three distinct colours of the 20.

Oracle, per mug (the N nearest the holder, nearest first, each to the free spoke that points most
towards it, on whichever side of the spoke keeps the wrist's turn smallest; 5 waypoints, the
paper's RLBench oracle averages 11.5 keyframes over the three variations): above the mug
(planned), straight down and close (the fingers across the mug, along the handle's hole, on two
flats of its wall 3 cm below the rim), one straight line to the pre-place pose 3 cm beyond the
spoke's tip with the hole on the spoke's axis, straight along the spoke until the hole is
``HANG_AT`` from the pole, open (the mug drops ~1 cm onto the spoke by its handle's top bar and
swings until it hangs below the spoke), and straight up. When the straight line to the pre-place
pose would take the mug (body and handle) or the arm (the executor's own IK along the line,
checked for collisions) through the holder, a hanging mug or another mug, the mug goes over the
pre-place pose first, straight from the grasp or after a lift straight up, at heights for which
each move lasts long enough for the keyframe heuristic. Every target after the grasp comes from
where the mug really is in the hand (a tilt in the grasp is turned out), measured when the
waypoint is computed.

Success: at least N mugs hang on distinct spokes: a mug is on a spoke when the spoke's axis passes
through its handle's hole (in the mug's frame) and the gripper does not hold it.
"""
from __future__ import annotations

import itertools
from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat, wrap_angle
from peract_data.sim.kinematics import matrix_to_quat
from peract_data.sim.planning import PlanningError, cartesian_path
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import cups as c
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task

NUM_MUGS = 3
MUG_FRICTION = 0.6
HOLDER_X = (0.44, 0.50)
HOLDER_Y = (-0.06, 0.06)
REGION = ((0.28, 0.66), (-0.36, 0.36))
MIN_REACH = 0.42
MAX_REACH = 0.64
HOLDER_SPACING = 0.22
"""Minimum distance from a mug's axis to the holder's pole: clear of the hanging mugs."""
MUG_SPACING = 0.15
GRIP_DEPTH = 0.03
"""The tool point this far below the mug's rim: the pads (to 1.1 cm below it) press on 4 cm of
the wall, nearer the mug's centre of mass, so that the mug hardly pivots about the fingers while
the arm accelerates; they stay 2 cm beside the spoke at the hang."""
PRE_PLACE_AT = c.SPOKE_LENGTH + 0.03
"""Distance from the pole's axis along the spoke of the hole's centre before the slide."""
HANG_AT = 0.065
"""...and after it, where the mug is let go."""
HOLE_LIFT = 0.002
"""The hole's centre this far above the spoke's axis while sliding: 4.5 mm over the knob's top and
8.5 mm under the spoke's bottom, with the hole's half height of 13 mm."""
TRANSFER_Z = c.POLE_TOP + 0.04
"""Underside of a mug carried over the holder (fallback path)."""
OVER_EXTRA = (0.0, 0.05, 0.10, 0.15)
"""Heights above TRANSFER_Z to try for the lift and the point over the pre-place pose."""
MUG_FOOTPRINT = 0.034
"""Radius around a mug's axis that its body (and a few mm of margin) covers."""
PASS_CLEARANCE = 0.015


def _yaw(rot: np.ndarray) -> float:
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def _segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = b - a
    t = np.clip((pts - a) @ e / float(e @ e), 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * e), axis=1)


class PlaceCups(Task):
    name = "place_cups"
    template = "place ___ cups on the cup holder"
    variation_words = ("1", "2", "3")
    paper_success_10_demos = 0
    paper_keyframes = 11.5

    # ---- scene ----------------------------------------------------------------------------------
    def _layout(self, rng: np.random.Generator, holder: np.ndarray) -> list[np.ndarray]:
        def free(xy: np.ndarray, mugs: list[np.ndarray]) -> bool:
            return bool(MIN_REACH <= np.linalg.norm(xy) <= MAX_REACH and np.linalg.norm(xy - holder) >= HOLDER_SPACING
                        and all(np.linalg.norm(xy - m) >= MUG_SPACING for m in mugs))

        draw = _motion.uniform_xy(rng, REGION)
        return _motion.sample_layout(self.name, lambda: _motion.sample_points(NUM_MUGS, draw, free))

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.count = self.variation + 1
        holder = np.array([rng.uniform(*HOLDER_X), rng.uniform(*HOLDER_Y)])
        holder_yaw = float(rng.uniform(-np.pi, np.pi))
        world.load_urdf("cup_holder", c.holder_urdf(), [*holder, 0.0], quat_from_axis_angle([0, 0, 1], holder_yaw),
                        fixed=True)
        colors = [COLOR_NAMES[int(i)] for i in rng.choice(len(COLOR_NAMES), size=NUM_MUGS, replace=False)]
        self.mugs = [f"{color}_cup" for color in colors]
        for xy, name, color in zip(self._layout(rng, holder), self.mugs, colors):
            path, self.com = c.mug_urdf(COLORS[color])
            yaw = float(rng.uniform(-np.pi, np.pi))
            body = world.load_urdf(name, path, [*xy, self.com[2] + 0.0005], quat_from_axis_angle([0, 0, 1], yaw),
                                   fixed=False)
            p.changeDynamics(body, -1, lateralFriction=MUG_FRICTION, physicsClientId=world.client)

    # ---- geometry ---------------------------------------------------------------------------------
    def _mug(self, world: World, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(centre of the mug's underside, rotation matrix) now."""
        pos, quat = world.body_pose(name)
        rot = quat_to_matrix(quat)
        return c.cup_base(pos, rot, self.com), rot

    def _spokes(self, world: World) -> list[tuple[np.ndarray, np.ndarray]]:
        """(point on the pole's axis at spoke height, unit direction) of each spoke."""
        pos, quat = world.body_pose("cup_holder")
        rot = quat_to_matrix(quat)
        centre = pos + rot @ np.array([0.0, 0.0, c.SPOKE_Z])
        return [(centre, rot @ np.array([np.cos(a), np.sin(a), 0.0])) for a in c.spoke_angles()]

    def _spoke_of(self, world: World, name: str) -> int | None:
        """The spoke whose axis passes through the mug's handle hole, if any."""
        base, rot = self._mug(world, name)
        for i, (centre, u) in enumerate(self._spokes(world)):
            d = np.arange(c.POLE_RADIUS, c.SPOKE_LENGTH - c.KNOB_RADIUS, 0.001)
            local = (centre + d[:, None] * u - base) @ rot  # rows: points in the mug's frame
            inside = ((c.HOLE_X[0] < local[:, 0]) & (local[:, 0] < c.HOLE_X[1])
                      & (np.abs(local[:, 1]) < c.HANDLE_WIDTH / 2)
                      & (c.HOLE_Z[0] < local[:, 2]) & (local[:, 2] < c.HOLE_Z[1]))
            if inside.any():
                return i
        return None

    # ---- oracle ----------------------------------------------------------------------------------
    def _goal_pose(self, spoke: tuple[np.ndarray, np.ndarray], side: int, along: float
                   ) -> tuple[np.ndarray, float]:
        """(underside centre, yaw) of a mug whose hole's centre is ``along`` out on the spoke,
        ``HOLE_LIFT`` above its axis, with the mug on the ``side`` (+1: left of the spoke's
        direction) and the hole's axis along the spoke."""
        centre, u = spoke
        yaw = float(np.arctan2(u[1], u[0])) - side * np.pi / 2
        rot = quat_to_matrix(quat_from_axis_angle([0, 0, 1], yaw))
        hole = centre + along * u + [0.0, 0.0, HOLE_LIFT]
        return hole - rot @ c.HOLE_CENTER, yaw

    def _plan(self, world: World, count: int) -> list[tuple[str, int, int, float]]:
        """(mug, spoke, side, grasp yaw) for each mug to hang, in order."""
        pole = world.body_pose("cup_holder")[0][:2]
        spokes = self._spokes(world)
        mugs = sorted(self.mugs, key=lambda n: float(np.linalg.norm(self._mug(world, n)[0][:2] - pole)))[:count]

        def facing(name: str, i: int) -> float:
            d = self._mug(world, name)[0][:2] - pole
            u = spokes[i][1][:2]
            return float(np.arccos(np.clip(d @ u / np.linalg.norm(d), -1.0, 1.0)))

        assignment = min(itertools.permutations(range(c.SPOKES), len(mugs)),
                         key=lambda perm: sum(facing(n, i) for n, i in zip(mugs, perm)))
        plan = []
        for name, i in zip(mugs, assignment):
            yaw0 = _yaw(self._mug(world, name)[1])
            best = None
            for side in (1, -1):
                _, yaw1 = self._goal_pose(spokes[i], side, HANG_AT)
                turn = wrap_angle(yaw1 - yaw0)
                for g0 in (wrap_angle(yaw0), wrap_angle(yaw0 + np.pi)):
                    cost = max(abs(g0), abs(g0 + turn))
                    if best is None or cost < best[0]:
                        best = (cost, side, g0)
            plan.append((name, i, best[1], best[2]))
        return plan

    def _tool_for(self, world: World, name: str, base: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """Tool pose that puts the held mug upright with its underside centre at ``base`` and yaw
        ``yaw``, from where the mug is in the hand now (a tilt in the grasp is turned out)."""
        tool, tq = world.tool_pose()
        mug_base, mug_rot = self._mug(world, name)
        tool_rot = quat_to_matrix(tq)
        goal_rot = quat_to_matrix(quat_from_axis_angle([0, 0, 1], yaw))
        # The mug's pose in the tool frame stays; the tool takes the mug's goal pose times it.
        rel_rot = tool_rot.T @ mug_rot
        rel_pos = tool_rot.T @ (mug_base - tool)
        goal_tool_rot = goal_rot @ rel_rot.T
        return base - goal_tool_rot @ rel_pos, matrix_to_quat(goal_tool_rot)

    def _arm_line_is_free(self, world: World, held: str, end: np.ndarray, quat: np.ndarray) -> bool:
        """Whether the executor's straight line to the tool pose (predicted with the same IK) keeps
        the arm and the hand clear of everything but the held mug."""
        q_now, _ = world.arm_state()
        try:
            path = cartesian_path(_motion.kinematics(), q_now, end, quat)
        except PlanningError:
            return False
        ignore = {world.bodies[held].body_id}
        state = world.save_state()
        try:
            return all(world.config_is_free(q, ignore) for q in path[1::2] + [path[-1]])
        finally:
            world.restore_state(state)
            world.remove_state(state)

    def _line_is_clear(self, world: World, held: str, start: np.ndarray, end: np.ndarray, yaw_end: float,
                       quat_end: np.ndarray) -> bool:
        """Whether the held mug can follow the tool straight from ``start`` to ``end`` (turning
        from its yaw now to ``yaw_end``) without passing through the holder, a hanging mug or
        another mug, and the arm with it (``_arm_line_is_free``). The mug is its body (a disc of
        ``MUG_FOOTPRINT``) and its handle (two discs along it), each over its own height range."""
        tool, _ = world.tool_pose()
        base0, rot0 = self._mug(world, held)
        offset = base0 - tool
        yaw0 = _yaw(rot0)
        turn = wrap_angle(yaw_end - yaw0)
        spokes = self._spokes(world)
        pole = spokes[0][0][:2]
        others = []
        for n in self.mugs:
            if n != held:
                lo, hi = p.getAABB(world.bodies[n].body_id, physicsClientId=world.client)
                others.append((np.asarray(lo), np.asarray(hi)))
        handle = [(c.MUG_RADIUS + 0.005, 0.009), (c.HANDLE_REACH - 0.007, 0.009)]
        for t in np.linspace(0.0, 1.0, 41)[1:]:
            b = start + t * (end - start) + offset
            yaw = yaw0 + t * turn
            x_dir = np.array([np.cos(yaw), np.sin(yaw)])
            parts = [(b[:2], MUG_FOOTPRINT, b[2], b[2] + c.MUG_HEIGHT)]
            parts += [(b[:2] + r * x_dir, rad, b[2] + c.HANDLE_BOTTOM, b[2] + c.HANDLE_TOP) for r, rad in handle]
            for xy, rad, z0, z1 in parts:
                # The holder: its base disc, its pole, and its spokes with their knobs.
                if z0 < c.BASE_HEIGHT + PASS_CLEARANCE and np.linalg.norm(xy - pole) < rad + c.BASE_RADIUS:
                    return False
                if z0 < c.POLE_TOP + PASS_CLEARANCE and np.linalg.norm(xy - pole) < rad + c.POLE_RADIUS + 0.005:
                    return False
                if z0 < c.KNOB_TOP + PASS_CLEARANCE and z1 > c.SPOKE_Z - c.SPOKE_RADIUS - PASS_CLEARANCE:
                    for centre, u in spokes:
                        tip = centre[:2] + c.SPOKE_LENGTH * u[:2]
                        if _segment_distance(xy[None], centre[:2], tip)[0] < rad + c.SPOKE_RADIUS + 0.005:
                            return False
                for lo, hi in others:
                    near = np.all(xy > lo[:2] - rad) and np.all(xy < hi[:2] + rad)
                    if near and z0 < hi[2] + PASS_CLEARANCE and z1 > lo[2] - PASS_CLEARANCE:
                        return False
        return self._arm_line_is_free(world, held, end, quat_end)

    def _long_enough(self, q_seed: np.ndarray, a: np.ndarray, qa: np.ndarray, b: np.ndarray, qb: np.ndarray
                     ) -> bool:
        """Whether a straight move from tool pose a to b (IK seeded from ``q_seed``) turns some joint
        by ``MIN_FREE_MOTION``: it then lasts longer than the keyframe heuristic's 4 frames."""
        qs = _motion.ik_chain(q_seed, (a, qa), (b, qb))
        return qs is not None and _motion.joint_motion(qs[1], qs[0]) >= _motion.MIN_FREE_MOTION

    def _route(self, world: World, name: str, q0: np.ndarray, pre_base: np.ndarray, yaw: float,
               pre_place: np.ndarray, q_pre: np.ndarray) -> list[tuple[str, float]]:
        """The way from the grasp to the pre-place pose when the straight line is blocked: over it
        first (the mug's underside at a height above the holder), straight from the grasp if that
        line is clear, else after a lift straight up; each height the first whose move to the next
        waypoint is long enough (``_long_enough``). Items: ("lift" | "over", underside height)."""
        q_now, _ = world.arm_state()
        tool, _ = world.tool_pose()
        base, _ = self._mug(world, name)
        overs = []
        for extra in OVER_EXTRA:
            over, q_over = self._tool_for(world, name, np.array([*pre_base[:2], TRANSFER_Z + extra]), yaw)
            if self._long_enough(q_now, over, q_over, pre_place, q_pre):
                overs.append((TRANSFER_Z + extra, over, q_over))
        if not overs:
            extra = OVER_EXTRA[-1]
            overs = [(TRANSFER_Z + extra,
                      *self._tool_for(world, name, np.array([*pre_base[:2], TRANSFER_Z + extra]), yaw))]
        for height, over, q_over in overs:
            if self._line_is_clear(world, name, tool, over, yaw, q_over):
                return [("over", height)]
        height, over, q_over = overs[0]
        for extra in OVER_EXTRA:
            lift = tool + [0.0, 0.0, TRANSFER_Z + extra - base[2]]
            if self._long_enough(q_now, lift, q0, over, q_over):
                return [("lift", TRANSFER_Z + extra), ("over", height)]
        return [("lift", TRANSFER_Z), ("over", height)]

    def _pre_grasp(self, world: World, name: str, g0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        base, _ = self._mug(world, name)
        grasp = base + [0.0, 0.0, c.MUG_HEIGHT - GRIP_DEPTH]
        q = top_down_quat(g0)
        return grasp + [0.0, 0.0, _motion.PRE_GRASP_ABOVE], q, grasp

    def oracle(self, world: World) -> Iterator[Waypoint]:
        plan = self._plan(world, self.count)
        spokes = self._spokes(world)
        approach = self._pre_grasp(world, plan[0][0], plan[0][3])
        for k, (name, i, side, g0) in enumerate(plan):
            pre, q0, grasp = approach
            yield Waypoint(pre, q0, gripper_open=True, ignore_collisions=False)
            yield Waypoint(grasp, q0, gripper_open=False, ignore_collisions=True)
            pre_base, yaw1 = self._goal_pose(spokes[i], side, PRE_PLACE_AT)
            tool, _ = world.tool_pose()
            pre_place, q1 = self._tool_for(world, name, pre_base, yaw1)
            if not self._line_is_clear(world, name, tool, pre_place, yaw1, q1):
                for kind, height in self._route(world, name, q0, pre_base, yaw1, pre_place, q1):
                    if kind == "lift":
                        tool, _ = world.tool_pose()
                        target, quat = tool + [0.0, 0.0, height - self._mug(world, name)[0][2]], q0
                    else:
                        target, quat = self._tool_for(world, name, np.array([*pre_base[:2], height]), yaw1)
                    yield Waypoint(target, quat, gripper_open=False, ignore_collisions=True)
                pre_place, q1 = self._tool_for(world, name, pre_base, yaw1)
            yield Waypoint(pre_place, q1, gripper_open=False, ignore_collisions=True)
            hang_base, _ = self._goal_pose(spokes[i], side, HANG_AT)
            hang, q2 = self._tool_for(world, name, hang_base, yaw1)
            yield Waypoint(hang, q2, gripper_open=True, ignore_collisions=True)
            approach = self._pre_grasp(world, plan[k + 1][0], plan[k + 1][3]) if k + 1 < len(plan) else None
            rise = _motion.retreat_height(world, hang, q2, None if approach is None else approach[:2])
            yield Waypoint(hang + [0, 0, rise], q2, gripper_open=True, ignore_collisions=True)

    def success(self, world: World) -> bool:
        held = set(world.grasped_bodies())
        spokes = {self._spoke_of(world, n) for n in self.mugs if n not in held}
        spokes.discard(None)
        return len(spokes) >= self.count
