"""sweep_to_dustpan_of_size: sweep the dirt into the short or the tall dustpan (2 variations).

Paper (Appendix A, "Sweep to Dustpan"): 5 dirt particles and 2 dustpans (RLBench's
``sweep_to_dustpan`` with a second dustpan added); "sweep dirt to the ___ dustpan"; success when
all 5 dirt particles are inside the specified dustpan.

Scene (``assets/dustpan.py``): 5 dirt particles (1.5 cm cubes, 10 g) scattered within 3.5 cm of a
random point in front of the robot; the two dustpans (fixed, same colour, they differ only in
size: wall height and handle) face that point from 0.19-0.22 m away along directions 34-46 degrees
either side of straight ahead (which size is on which side is drawn at random); a broom stands on
its H-shaped head off to one side, at a random yaw.

Oracle (5 waypoints): a collision-free move above the broom's handle; straight down and close
(the fingers close across the head's width); straight up until the head hangs at least 10 cm
above the table; a straight line that turns the broom to face the named dustpan and lowers its
head to ``HOVER`` above the table just behind the dirt; and a straight sweep along the dustpan's
axis that pushes the particles (by contact only: the head's bar and wings) up to near its back
wall. Of the two grasp yaws (a half turn apart) and the two ways to turn the symmetric head, the
oracle takes the one that keeps the wrist in range and turns least. Every target is computed
from where the broom really is in the hand when the waypoint is reached.

Success: every particle's centre is inside the named dustpan (its floor's footprint, below its
wall top, resting: not flying), and no particle was ever touched by the robot itself (it must be
the broom that moved them). The other dustpan does not count.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat, wrap_angle
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import dustpan as dp
from peract_data.tasks.base import Task

NUM_DIRT = 5
DIRT_HALF = 0.0075
DIRT_MASS = 0.01
DIRT_FRICTION = 0.5
DIRT_RGBA = (0.3, 0.22, 0.12, 1.0)
DIRT_RADIUS = 0.035
"""Particle centres lie within this of the dirt's centre..."""
DIRT_SPACING = 0.02
"""...and at least this far apart."""
DIRT_REGION = ((0.40, 0.46), (-0.05, 0.05))
DUSTPAN_ANGLE = (0.60, 0.80)
"""rad: each dustpan's direction from the dirt's centre, either side of +x (plus a common offset)."""
DUSTPAN_ANGLE_OFFSET = 0.08
DUSTPAN_DISTANCE = (0.19, 0.22)
"""From the dirt's centre to the dustpan's front lip."""
BROOM_REGION = ((0.30, 0.38), (0.20, 0.26))
"""The broom's x and |y|; its side (+y or -y) is drawn at random."""
BROOM_CLEARANCE = 0.09
"""Least distance from the broom's centre to a dustpan's footprint."""
BROOM_FRICTION = 0.6

GRASP_BELOW_TOP = 0.03
"""Tool point this far below the handle's top (the palm stays ~1.5 cm above it)."""
LIFT_HEAD = (0.10, 0.13, 0.16)
"""Heights of the head's bottom after the lift, tried in turn until the lift is long enough for
the keyframe heuristic (MIN_LIFT)."""
MIN_LIFT = 0.3
"""rad: the least largest-joint motion of the lift (it starts after the 0.3 s of closing, which
count towards the heuristic's 0.4 s refractory window)."""
WRIST_LIMIT = 2.6
"""|joint 7| allowed at the grasp and along the sweep (the joint's limit is 2.90 rad)."""
HOVER = 0.006
"""Height of the head's bottom while sweeping: clear of the table and the dustpan's floor, low on
the particles (1.5 cm tall)."""
START_GAP = 0.015
"""The wings' ends stop this far behind the nearest particle before the sweep."""
END_GAP = 0.02
"""The sweep ends with the wings' ends this far from the dustpan's back wall."""
IN_TOLERANCE = 0.003
"""Success: a particle's centre may be this far outside the floor's footprint (a particle lying
against a wall's inner face has its centre DIRT_HALF inside it)."""


class SweepToDustpanOfSize(Task):
    name = "sweep_to_dustpan_of_size"
    template = "sweep dirt to the ___ dustpan"
    variation_words = dp.SIZES
    paper_success_10_demos = 72
    paper_keyframes = 4.6

    # ---- scene ----------------------------------------------------------------------------------
    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        (x0, x1), (y0, y1) = DIRT_REGION
        centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        offset = rng.uniform(-DUSTPAN_ANGLE_OFFSET, DUSTPAN_ANGLE_OFFSET)
        sides = rng.permutation(2)  # sides[i]: +1 side (index 0) or -1 side for dp.SIZES[i]
        self.dustpans: dict[str, str] = {}
        self.frames: dict[str, tuple[np.ndarray, float]] = {}
        for i, size in enumerate(dp.SIZES):
            sign = 1.0 if sides[i] == 0 else -1.0
            angle = offset + sign * rng.uniform(*DUSTPAN_ANGLE)
            lip = centre + rng.uniform(*DUSTPAN_DISTANCE) * np.array([np.cos(angle), np.sin(angle)])
            name = f"dustpan_{size}"
            world.load_urdf(name, dp.dustpan_urdf(size), [*lip, 0.0], quat_from_axis_angle([0, 0, 1], angle),
                            fixed=True)
            self.dustpans[size] = name
            self.frames[size] = (lip, float(angle))
        # Dirt: rejection sampling in a disc (rng only, so deterministic).
        def draw_dirt() -> np.ndarray:
            r, t = DIRT_RADIUS * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            return centre + r * np.array([np.cos(t), np.sin(t)])

        points = _motion.sample_points(NUM_DIRT, draw_dirt,
                                       lambda xy, placed: all(np.linalg.norm(xy - q) >= DIRT_SPACING for q in placed),
                                       tries=None)
        self.dirt = [f"dirt_{i}" for i in range(NUM_DIRT)]
        for name, xy in zip(self.dirt, points):
            world.add_box(name, [DIRT_HALF] * 3, [*xy, DIRT_HALF + 0.0005],
                          quat_from_axis_angle([0, 0, 1], rng.uniform(-np.pi / 4, np.pi / 4)), rgba=DIRT_RGBA,
                          mass=DIRT_MASS, friction=DIRT_FRICTION)
        # The broom, off to one side, clear of both dustpans.
        side = 1.0 if rng.random() < 0.5 else -1.0
        (bx0, bx1), (by0, by1) = BROOM_REGION
        for _ in range(1000):
            xy = np.array([rng.uniform(bx0, bx1), side * rng.uniform(by0, by1)])
            if all(self._footprint_distance(size, xy) >= BROOM_CLEARANCE for size in dp.SIZES):
                break
        else:  # pragma: no cover - the regions are laid out so that this does not happen
            raise RuntimeError("sweep_to_dustpan_of_size: no place for the broom")
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        body = world.load_urdf("broom", dp.broom_urdf(), [*xy, dp.HEAD_HALF_HEIGHT + 0.0005],
                               quat_from_axis_angle([0, 0, 1], yaw), fixed=False)
        p.changeDynamics(body, -1, lateralFriction=BROOM_FRICTION, physicsClientId=world.client)
        self.touched: set[str] = set()
        self._robot = world.robot
        self._dirt_ids = {n: world.bodies[n].body_id for n in self.dirt}
        world.step_hooks.append(self._track_touches)

    def _track_touches(self, world: World) -> None:
        for name, body in self._dirt_ids.items():
            if name not in self.touched and p.getContactPoints(self._robot, body, physicsClientId=world.client):
                self.touched.add(name)

    def _to_dustpan(self, size: str, xy) -> np.ndarray:
        """``xy`` (world) in the dustpan's frame (x into it from the lip, y across)."""
        lip, angle = self.frames[size]
        c, s = np.cos(angle), np.sin(angle)
        rel = np.asarray(xy)[:2] - lip
        return np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])

    def _footprint_distance(self, size: str, xy) -> float:
        local = self._to_dustpan(size, xy)
        handle = dp.TALL_POLE[0] if size == "tall" else dp.SHORT_HANDLE[0]
        lo = np.array([0.0, -dp.OUTER_HALF_WIDTH])
        hi = np.array([dp.OUTER_DEPTH + handle, dp.OUTER_HALF_WIDTH])
        return float(np.linalg.norm(local - np.clip(local, lo, hi)))

    # ---- oracle -----------------------------------------------------------------------------------
    def _broom_lowest(self, world: World) -> float:
        return float(p.getAABB(world.bodies["broom"].body_id, physicsClientId=world.client)[0][2])

    def _tool_for_head(self, world: World, head_xy: np.ndarray, head_bottom: float, turn: float) -> np.ndarray:
        """The tool position that puts the broom's head centre at ``head_xy`` with its lowest point
        at ``head_bottom``, after the hand turns by ``turn`` about z from where it is now (the
        broom turning with it, as it hangs in the hand now)."""
        tool, _ = world.tool_pose()
        broom, _ = world.body_pose("broom")
        c, s = np.cos(turn), np.sin(turn)
        rel = broom[:2] - tool[:2]
        rel = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
        drop = tool[2] - self._broom_lowest(world)
        return np.array([*(head_xy - rel), head_bottom + drop])

    def _rise(self, world: World, quat: np.ndarray, rises, min_motion: float) -> float:
        """The first of ``rises`` for which the straight lift from the tool's position now moves
        some joint at least ``min_motion`` (so that it gets a keyframe of its own); the last one
        if none does."""
        q_now, _ = world.arm_state()
        tool, _ = world.tool_pose()
        for rise in rises:
            qs = _motion.ik_chain(q_now, (tool + [0, 0, rise], quat))
            if qs is not None and _motion.joint_motion(qs[0], q_now) >= min_motion:
                return rise
        return rises[-1]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        size = dp.SIZES[self.variation]
        lip, angle = self.frames[size]
        d = np.array([np.cos(angle), np.sin(angle)])
        broom, bq = world.body_pose("broom")
        broom_yaw = _motion.quat_yaw(bq)
        # Fingers close across the head's width: the hand's y along the broom's y, at either of
        # two yaws a half turn apart; the head is symmetric, so it may turn either way round to
        # face along the dustpan's axis. Of the four, the one that keeps the wrist (joint 7) in
        # range at the grasp and along the sweep and turns least.
        along = [float((world.body_pose(n)[0][:2] - lip) @ d) for n in self.dirt]
        start_s = min(along) - DIRT_HALF * np.sqrt(2) - dp.HEAD_HALF_DEPTH - START_GAP
        end_s = dp.INNER_DEPTH - END_GAP - dp.HEAD_HALF_DEPTH
        start_xy, end_xy = lip + start_s * d, lip + end_s * d
        half = _motion.half_turn_yaw(angle - broom_yaw)
        best_key, grasp_yaw, turn = None, 0.0, 0.0
        for gy in (_motion.half_turn_yaw(broom_yaw), wrap_angle(_motion.half_turn_yaw(broom_yaw) + np.pi)):
            for tn in (half, half - np.pi if half >= 0 else half + np.pi):
                wrists = [_motion.wrist_estimate(gy, broom), _motion.wrist_estimate(gy + tn, start_xy),
                          _motion.wrist_estimate(gy + tn, end_xy)]
                key = (max(abs(w) for w in wrists) > WRIST_LIMIT, abs(tn) + 0.25 * max(abs(w) for w in wrists))
                if best_key is None or key < best_key:
                    best_key, grasp_yaw, turn = key, gy, tn
        q_grasp = top_down_quat(grasp_yaw)
        top = broom + quat_to_matrix(bq) @ np.array([0.0, 0.0, dp.STICK_TOP])
        grasp = top - [0.0, 0.0, GRASP_BELOW_TOP]
        yield Waypoint(grasp + [0, 0, _motion.PRE_GRASP_ABOVE], q_grasp, gripper_open=True, ignore_collisions=False)
        yield Waypoint(grasp, q_grasp, gripper_open=False, ignore_collisions=True)
        lowest = self._broom_lowest(world)
        rise = self._rise(world, q_grasp, [h - lowest for h in LIFT_HEAD], MIN_LIFT)
        tool, _ = world.tool_pose()
        yield Waypoint(tool + [0, 0, rise], q_grasp, gripper_open=False, ignore_collisions=True)
        # Turn the broom so that its head faces along the dustpan's axis and put it down behind
        # the dirt on that axis. The turn comes from the broom's real yaw in the hand now (it may
        # have slipped a little), the way round that was planned.
        _, bq = world.body_pose("broom")
        _, tq = world.tool_pose()
        tool_yaw = _motion.quat_yaw(tq)
        actual = _motion.half_turn_yaw(angle - _motion.quat_yaw(bq))
        planned = wrap_angle(grasp_yaw + turn - tool_yaw)
        turn = min((actual, actual - np.pi, actual + np.pi), key=lambda a: abs(a - planned))
        q_sweep = top_down_quat(tool_yaw + turn)
        start = self._tool_for_head(world, start_xy, HOVER, turn)
        yield Waypoint(start, q_sweep, gripper_open=False, ignore_collisions=True)
        end = self._tool_for_head(world, end_xy, HOVER, 0.0)
        yield Waypoint(end, q_sweep, gripper_open=False, ignore_collisions=True)

    # ---- success ----------------------------------------------------------------------------------
    def inside(self, world: World, size: str, name: str) -> bool:
        """Whether particle ``name``'s centre is inside dustpan ``size``: over its floor, below the
        top of its walls, and at rest (not flying through)."""
        pos, _ = world.body_pose(name)
        x, y = self._to_dustpan(size, pos)
        body = world.bodies[name].body_id
        speed = float(np.linalg.norm(p.getBaseVelocity(body, physicsClientId=world.client)[0]))
        return bool(-IN_TOLERANCE <= x <= dp.INNER_DEPTH + IN_TOLERANCE
                    and abs(y) <= dp.INNER_HALF_WIDTH + IN_TOLERANCE
                    and pos[2] < dp.WALL_HEIGHT[size] and speed < 0.05)

    def success(self, world: World) -> bool:
        size = dp.SIZES[self.variation]
        return not self.touched and all(self.inside(world, size, n) for n in self.dirt)
