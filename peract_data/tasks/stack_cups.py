"""stack_cups: stack the other two cups inside the cup of the named colour (20 variations).

Paper (Appendix A): 3 tall cups, colours from the full set of 20; "stack the other cups on top of
the ___ cup"; success when all other cups are inside the specified cup. Variation ``v`` names
``COLOR_NAMES[v]`` for the base cup; the other two cups get two other colours, drawn from the rng.

Scene: three identical tapered cups (``assets/cups.py``: 9 cm tall, 3.2 cm base, 6 cm rim, 2.5 mm
walls, 16-sided) upright on the table at random non-overlapping positions (15 cm apart at least,
0.42-0.64 m from the robot's base) and random yaws. A cup set into another rests on the other's
stacking lugs, 3 cm above its base (``NEST_RISE``); a nested pair is 12 cm tall, all three 15 cm.

Oracle, per other cup (nearest to the base first; 5 waypoints, 10 for the task as the paper's
RLBench oracle): above it (planned), straight down and close (the fingers around the rim, closing
across the direction to the stack), one straight line up and over to above the stack (through a
lift straight up first when that line would pass the held cup over another cup), straight down
until the held cup's base is ``DROP`` above where it rests nested in the stack's top cup, open, and
straight up. The release point comes from where the held cup really hangs in the hand and where
the stack's top cup really stands, measured when the waypoint is computed.

Success: each other cup is inside the named cup: its base, in the named cup's frame, lies within
``INSIDE_RADIUS`` of the axis and between the named cup's floor and rim, it stands within
``MAX_TILT`` of the named cup's axis, and the gripper does not hold it (a cup inside a cup that is
inside the named one counts, as in RLBench, where the third cup goes into the second).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets.cups import NEST_RISE, TALL_HEIGHT, TALL_R_TOP, cup_base, tall_cup_urdf
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_colors

NUM_CUPS = 3
CUP_FRICTION = 0.6
"""Plastic: cup on cup 0.36 (PyBullet multiplies the two frictions), cup on finger 0.6."""
REGION = ((0.30, 0.66), (-0.30, 0.30))
MIN_REACH = 0.42
MAX_REACH = 0.64
CUP_SPACING = 0.15
"""Minimum distance between cup axes: room for the open fingers around a cup beside another."""
GRIP_DEPTH = 0.008
"""The tool point this far below the rim: the fingertips (1.1 cm lower) reach 1.9 cm down the
cup, and the pads press on the rim's outer edge (the widest part of a tapered cup)."""
DROP = 0.006
"""The held cup is released this far above its nested resting height."""
OVER_CLEARANCE = (0.02, 0.04, 0.06, 0.09, 0.12, 0.16)
"""Heights of the held cup's base above the stack's rim to try for the line over the stack."""
PASS_CLEARANCE = 0.015
PASS_DISTANCE = 2 * TALL_R_TOP + 0.012
"""The line may pass the held cup near another cup only this much above the other's rim."""
INSIDE_RADIUS = 0.015
MAX_TILT = np.radians(20.0)


class StackCups(Task):
    name = "stack_cups"
    template = "stack the other cups on top of the ___ cup"
    goal_colours = COLORS
    variation_words = COLOR_NAMES
    paper_success_10_demos = 0
    paper_keyframes = 10.0

    # ---- scene ----------------------------------------------------------------------------------
    def _layout(self, rng: np.random.Generator) -> list[np.ndarray]:
        def free(xy: np.ndarray, cups: list[np.ndarray]) -> bool:
            return bool(MIN_REACH <= np.linalg.norm(xy) <= MAX_REACH
                        and all(np.linalg.norm(xy - c) >= CUP_SPACING for c in cups))

        draw = _motion.uniform_xy(rng, REGION)
        return _motion.sample_layout(self.name, lambda: _motion.sample_points(NUM_CUPS, draw, free))

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        color = COLOR_NAMES[self.variation]
        self.colors = [color] + other_colors(color, rng, NUM_CUPS - 1)
        self.base = f"{color}_cup"
        self.others = [f"{c}_cup" for c in self.colors[1:]]
        positions = self._layout(rng)
        order = rng.permutation(NUM_CUPS)
        for k, i in enumerate(order):
            yaw = float(rng.uniform(-np.pi, np.pi))
            path, self.com = tall_cup_urdf(COLORS[self.colors[i]])
            body = world.load_urdf(f"{self.colors[i]}_cup", path, [*positions[k], self.com[2] + 0.0005],
                                   quat_from_axis_angle([0, 0, 1], yaw), fixed=False)
            p.changeDynamics(body, -1, lateralFriction=CUP_FRICTION, physicsClientId=world.client)

    # ---- cup geometry ----------------------------------------------------------------------------
    def _frame(self, world: World, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(centre of the cup's underside, rotation matrix) now."""
        pos, quat = world.body_pose(name)
        rot = quat_to_matrix(quat)
        return cup_base(pos, rot, self.com), rot

    def _rim_z(self, world: World, name: str) -> float:
        base, rot = self._frame(world, name)
        return float((base + TALL_HEIGHT * rot[:, 2])[2] + TALL_R_TOP * np.linalg.norm(rot[:2, 2]))

    def _inside(self, world: World, inner: str, outer: str) -> bool:
        base_o, rot_o = self._frame(world, outer)
        base_i, rot_i = self._frame(world, inner)
        local = rot_o.T @ (base_i - base_o)
        tilt = float(np.arccos(np.clip(rot_i[:, 2] @ rot_o[:, 2], -1.0, 1.0)))
        return bool(np.linalg.norm(local[:2]) < INSIDE_RADIUS and 0.0 < local[2] < TALL_HEIGHT and tilt < MAX_TILT)

    # ---- oracle ----------------------------------------------------------------------------------
    def _approach(self, world: World, name: str, stack_xy: np.ndarray):
        base, _ = self._frame(world, name)
        top = base + [0.0, 0.0, TALL_HEIGHT]
        # The hand is 21 cm long across the fingers: close them across the direction to the stack.
        d = stack_xy - base[:2]
        q = top_down_quat(_motion.half_turn_yaw(float(np.arctan2(d[1], d[0]))))
        grasp = top - [0.0, 0.0, GRIP_DEPTH]
        return grasp + [0.0, 0.0, _motion.PRE_GRASP_ABOVE], grasp, q

    def _line_is_clear(self, world: World, held: str, start: np.ndarray, end: np.ndarray,
                       offset: np.ndarray) -> bool:
        """Whether the held cup (its base at tool + ``offset``) can go straight from tool point
        ``start`` to ``end`` without passing low over another cup."""
        others = []
        for n in [self.base, *self.others]:
            if n != held:
                base, _ = self._frame(world, n)
                others.append((base[:2], self._rim_z(world, n)))
        for t in np.linspace(0.0, 1.0, 41):
            bottom = start + t * (end - start) + offset
            for xy, rim in others:
                if np.linalg.norm(bottom[:2] - xy) < PASS_DISTANCE and bottom[2] < rim + PASS_CLEARANCE:
                    return False
        return True

    def oracle(self, world: World) -> Iterator[Waypoint]:
        base_xy = self._frame(world, self.base)[0][:2]
        order = sorted(self.others, key=lambda n: float(np.linalg.norm(self._frame(world, n)[0][:2] - base_xy)))
        top_cup = self.base
        approach = self._approach(world, order[0], base_xy)
        for k, name in enumerate(order):
            pre, grasp, q = approach
            yield Waypoint(pre, q, gripper_open=True, ignore_collisions=False)
            yield Waypoint(grasp, q, gripper_open=False, ignore_collisions=True)
            # Where the held cup's base is relative to the tool point, and where it goes.
            tool, _ = world.tool_pose()
            offset = self._frame(world, name)[0] - tool
            top_base, top_rot = self._frame(world, top_cup)
            rest = top_base + (NEST_RISE + DROP) * top_rot[:, 2]
            stack_rim = max(self._rim_z(world, n) for n in [self.base, *self.others] if n != name)
            over = None
            for clear in OVER_CLEARANCE:
                candidate = np.array([*(rest[:2] - offset[:2]), stack_rim + clear - offset[2]])
                if self._line_is_clear(world, name, tool, candidate, offset):
                    over = candidate
                    break
            if over is None:
                over = np.array([*(rest[:2] - offset[:2]), stack_rim + OVER_CLEARANCE[1] - offset[2]])
                yield Waypoint(np.array([tool[0], tool[1], over[2]]), q, gripper_open=False, ignore_collisions=True)
            yield Waypoint(over, q, gripper_open=False, ignore_collisions=True)
            # Down into the stack's top cup, from where the held cup really hangs now.
            tool, _ = world.tool_pose()
            offset = self._frame(world, name)[0] - tool
            top_base, top_rot = self._frame(world, top_cup)
            place = top_base + (NEST_RISE + DROP) * top_rot[:, 2] - offset
            yield Waypoint(place, q, gripper_open=True, ignore_collisions=True)
            top_cup = name
            approach = self._approach(world, order[k + 1], base_xy) if k + 1 < len(order) else None
            rise = _motion.retreat_height(world, place, q, None if approach is None else (approach[0], approach[2]))
            yield Waypoint(place + [0, 0, rise], q, gripper_open=True, ignore_collisions=True)

    def success(self, world: World) -> bool:
        held = set(world.grasped_bodies())
        return all(n not in held and self._inside(world, n, self.base) for n in self.others)
