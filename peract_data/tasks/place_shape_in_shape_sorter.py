"""place_shape_in_shape_sorter: put the named shape into the sorter through its hole (5 variations).

Paper (Appendix A, "sort shape"): 5 shapes (cube, cylinder, triangle, star, moon), 1 sorter,
always 4 distractor shapes and the correct one; "put the ___ in the shape sorter"; success when
the specified shape is inside the sorter. The paper enlarged the shapes and the sorter so that
they are distinguishable in the RGB-D input; here the shapes are 4.4-6 cm across and 3.5 cm tall
(``assets/shape_sorter.py``). Variation ``v`` names ``SHAPES[v]``.

Scene: the sorter (17 x 25 cm, 5.5 cm tall, five holes each the shape's outline grown by 4 mm)
stands at the back of the table at a random pose (x 0.56-0.62 m, |y| <= 5 cm, yaw +-17 degrees),
the five shapes lie on the table in front of and beside it at random non-overlapping positions,
each at least 9 cm from the sorter, with yaws within 90 degrees of their holes' (a crescent, with
no rotational symmetry, would otherwise need up to a half turn of the wrist on the way).

Oracle (5 waypoints, as the paper's RLBench oracle): above the shape (planned), straight down and
close across it (the fingers from a flat or notch to the opposite face or tip, through the grasp
centre of ``shape_sorter.grasp``), one straight line up and over to 3 cm above its hole turning it
to the hole's orientation (the nearest of its symmetric ones; a lift straight up first when the
line would pass the held shape low over the sorter or another shape), straight down until its
underside is ``INSERT_DEPTH`` inside the hole, open (it drops in), and straight up. The pose over
the hole and the insertion come from where the shape really is in the hand, measured when each
waypoint is computed.

Success: the named shape's centre is inside the sorter (between its walls, below its top plate by
more than half the plate's thickness) and the gripper does not hold it. A distractor in the
sorter does not count.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix, top_down_quat, wrap_angle
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import shape_sorter as ss
from peract_data.tasks.assets.meshes import add_mesh_body, prism
from peract_data.tasks.base import Task

SHAPE_MASS = 0.05
SORTER_X = (0.56, 0.62)
SORTER_Y = (-0.05, 0.05)
SORTER_YAW = 0.3
REGION = ((0.25, 0.66), (-0.36, 0.36))
MIN_REACH = 0.40
MAX_REACH = 0.64
SORTER_SPACING = 0.09
"""Minimum distance from a shape's centre to the sorter's footprint: the open fingers (to ~5 cm
from the tool point along the closing axis) stay clear of its walls."""
SHAPE_SPACING = 0.11
GRIP_DEPTH = 0.008
"""The tool point this far below the shape's top: the fingertips reach 1.9 cm down its 3.5 cm."""
OVER_HOLE = (0.03, 0.05, 0.08, 0.11, 0.15, 0.20)
"""Heights of the held shape's underside above the plate to try for the line to the hole."""
INSERT_DEPTH = 0.008
"""Release with the shape's underside this far below the plate's top (inside its hole)."""
RETREAT = 0.10
PASS_CLEARANCE = 0.012
HELD_RADIUS = 0.032
"""Largest distance from the held shape's centre to its outline (the star's tips, the triangle's
corners), plus a little."""
FINGER_REACH = 0.052
"""Distance from the tool point to the open fingers' outer faces along the closing axis; the
fingertips are 1.1 cm below the tool point."""


class PlaceShapeInShapeSorter(Task):
    name = "place_shape_in_shape_sorter"
    template = "put the ___ in the shape sorter"
    variation_words = ss.SHAPES
    paper_success_10_demos = 16
    paper_keyframes = 5.0

    # ---- scene ----------------------------------------------------------------------------------
    def _sorter_distance(self, xy: np.ndarray, centre: np.ndarray, yaw: float) -> float:
        c, s = np.cos(yaw), np.sin(yaw)
        d = np.array([[c, s], [-s, c]]) @ (xy - centre)
        out = np.maximum(np.abs(d) - np.array([ss.HALF_X, ss.HALF_Y]), 0.0)
        return float(np.linalg.norm(out)) if np.any(out > 0) else -1.0

    def _layout(self, rng: np.random.Generator, centre: np.ndarray, yaw: float) -> list[np.ndarray]:
        def free(xy: np.ndarray, shapes: list[np.ndarray]) -> bool:
            return bool(MIN_REACH <= np.linalg.norm(xy) <= MAX_REACH
                        and self._sorter_distance(xy, centre, yaw) >= SORTER_SPACING
                        and all(np.linalg.norm(xy - o) >= SHAPE_SPACING for o in shapes))

        draw = _motion.uniform_xy(rng, REGION)
        return _motion.sample_layout(self.name, lambda: _motion.sample_points(len(ss.SHAPES), draw, free))

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.shape = ss.SHAPES[self.variation]
        centre = np.array([rng.uniform(*SORTER_X), rng.uniform(*SORTER_Y)])
        yaw = float(rng.uniform(-SORTER_YAW, SORTER_YAW))
        world.load_urdf("shape_sorter", ss.sorter_urdf(), [*centre, 0.0], quat_from_axis_angle([0, 0, 1], yaw),
                        fixed=True)
        positions = self._layout(rng, centre, yaw)
        order = rng.permutation(len(ss.SHAPES))
        h = ss.SHAPE_HEIGHT / 2
        for k, i in enumerate(order):
            shape = ss.SHAPES[i]
            pos = [*positions[k], h + 0.001]
            quat = quat_from_axis_angle([0, 0, 1], yaw + float(rng.uniform(-np.pi / 2, np.pi / 2)))
            rgba = ss.SHAPE_RGBA[shape]
            if shape == "cube":
                world.add_box(shape, [ss.CUBE_HALF, ss.CUBE_HALF, h], pos, quat, rgba=rgba, mass=SHAPE_MASS)
            elif shape == "cylinder":
                world.add_cylinder(shape, ss.CYLINDER_RADIUS, ss.SHAPE_HEIGHT, pos, quat, rgba=rgba, mass=SHAPE_MASS)
            else:
                add_mesh_body(world, shape, [prism(poly, -h, h) for poly in ss.outline(shape)], pos, quat, rgba,
                              SHAPE_MASS, asset=f"shape_{shape}")

    # ---- geometry ---------------------------------------------------------------------------------
    def _sorter(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = world.body_pose("shape_sorter")
        return pos, quat_to_matrix(quat)

    def _hole(self, world: World, shape: str) -> tuple[np.ndarray, float]:
        """(centre of the hole on top of the plate, yaw of the hole's frame)."""
        pos, rot = self._sorter(world)
        centre = pos + rot @ np.array([*ss.HOLES[shape], ss.HEIGHT])
        return centre, float(np.arctan2(rot[1, 0], rot[0, 0]))

    def _in_sorter(self, world: World, shape: str) -> bool:
        pos, rot = self._sorter(world)
        local = rot.T @ (world.body_pose(shape)[0] - pos)
        inner = np.array([ss.HALF_X - ss.WALL, ss.HALF_Y - ss.WALL])
        return bool(np.all(np.abs(local[:2]) < inner) and 0.0 < local[2] < ss.PLATE_BOTTOM - ss.PLATE / 2)

    # ---- oracle ----------------------------------------------------------------------------------
    def _line_is_clear(self, world: World, held: str, start: np.ndarray, end: np.ndarray,
                       bottom_offset: float) -> bool:
        """Whether the held shape (its underside ``bottom_offset`` below the tool point) and the
        fingers can go straight from tool point ``start`` to ``end`` clear of the sorter and the
        other shapes."""
        pos, rot = self._sorter(world)
        others = [(world.body_pose(n)[0][:2], ss.SHAPE_HEIGHT) for n in ss.SHAPES if n != held]
        finger_drop = 0.011
        for t in np.linspace(0.0, 1.0, 41):
            tool = start + t * (end - start)
            bottom = tool[2] - bottom_offset
            local = rot[:2, :2].T @ (tool[:2] - pos[:2])
            out = np.linalg.norm(np.maximum(np.abs(local) - np.array([ss.HALF_X, ss.HALF_Y]), 0.0))
            if out < HELD_RADIUS and bottom < ss.HEIGHT + PASS_CLEARANCE:
                return False
            if out < FINGER_REACH and tool[2] - finger_drop < ss.HEIGHT + PASS_CLEARANCE:
                return False
            for xy, top in others:
                d = np.linalg.norm(tool[:2] - xy)
                if (d < 2 * HELD_RADIUS and bottom < top + PASS_CLEARANCE) or \
                        (d < FINGER_REACH + HELD_RADIUS and tool[2] - finger_drop < top + PASS_CLEARANCE):
                    return False
        return True

    def _grasp_yaw(self, shape: str, shape_yaw: float, turn: float) -> float:
        """The grasp's yaw: of the outline's symmetric grasps (and the gripper's half turn), the
        one that keeps the wrist nearest its middle at the grasp and after turning by ``turn``."""
        angle, _, _ = ss.grasp(shape)
        n = max(ss.SYMMETRY[shape], 1)
        options = [wrap_angle(shape_yaw + angle + 2 * np.pi * k / n + h * np.pi) for k in range(n) for h in (0, 1)]
        return min(options, key=lambda g: max(abs(g), abs(g + turn)))

    def oracle(self, world: World) -> Iterator[Waypoint]:
        shape = self.shape
        pos, quat = world.body_pose(shape)
        shape_yaw = _motion.quat_yaw(quat)
        hole, hole_yaw = self._hole(world, shape)
        n = ss.SYMMETRY[shape]
        if n == 0:
            turn = 0.0
        else:
            turn = min((wrap_angle(hole_yaw - shape_yaw + 2 * np.pi * k / n) for k in range(n)), key=abs)
        goal_yaw = shape_yaw + turn
        g0 = self._grasp_yaw(shape, shape_yaw, turn)
        q0 = top_down_quat(g0)
        # The grasp centre, in the shape's frame, along the grasp's own closing axis.
        angle, centre, _ = ss.grasp(shape)
        rel = wrap_angle(g0 - shape_yaw - angle)  # 0 or a symmetric/half-turn offset
        c, s = np.cos(shape_yaw + rel), np.sin(shape_yaw + rel)
        grasp_xy = pos[:2] + np.array([[c, -s], [s, c]]) @ centre
        top = pos[2] + ss.SHAPE_HEIGHT / 2
        grasp = np.array([*grasp_xy, top - GRIP_DEPTH])
        yield Waypoint(grasp + [0, 0, _motion.PRE_GRASP_ABOVE], q0, gripper_open=True, ignore_collisions=False)
        yield Waypoint(grasp, q0, gripper_open=False, ignore_collisions=True)

        def target(height: float):
            """Tool pose that puts the held shape, turned to its hole, centred over the hole with
            its underside ``height`` above the plate's top (from where it is in the hand now)."""
            tool, tq = world.tool_pose()
            spos, squat = world.body_pose(shape)
            # The shape's position in the tool frame; turn the tool about the vertical by what the
            # shape still lacks of its goal yaw, so that the shape comes over the hole aligned.
            inv_rot = quat_to_matrix(tq).T
            rel_pos = inv_rot @ (spos - tool)
            spin = quat_from_axis_angle([0, 0, 1], 0.0 if n == 0 else wrap_angle(goal_yaw - _motion.quat_yaw(squat)))
            goal_quat = quat_multiply(spin, tq)
            goal_shape = hole + [0.0, 0.0, height + ss.SHAPE_HEIGHT / 2]
            goal_tool = goal_shape - quat_to_matrix(goal_quat) @ rel_pos
            return goal_tool, goal_quat, tool[2] - (spos[2] - ss.SHAPE_HEIGHT / 2)

        tool, _ = world.tool_pose()
        over, q1, below = None, None, 0.0
        for height in OVER_HOLE:
            over, q1, below = target(height)
            if self._line_is_clear(world, shape, tool, over, below):
                break
        else:
            over, q1, below = target(OVER_HOLE[1])
            yield Waypoint(np.array([tool[0], tool[1], over[2]]), q0, gripper_open=False, ignore_collisions=True)
        yield Waypoint(over, q1, gripper_open=False, ignore_collisions=True)
        insert, q2, _ = target(-INSERT_DEPTH)
        yield Waypoint(insert, q2, gripper_open=True, ignore_collisions=True)
        yield Waypoint(insert + [0, 0, RETREAT], q2, gripper_open=True, ignore_collisions=True)

    def success(self, world: World) -> bool:
        return self.shape not in world.grasped_bodies() and self._in_sorter(world, self.shape)
