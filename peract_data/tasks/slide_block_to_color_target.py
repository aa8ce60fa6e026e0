"""slide_block_to_color_target: push the block onto the square of the named colour (4 variations).

Paper (Appendix A): 1 block and 4 coloured target squares (red, blue, pink, yellow); success when
some part of the block is inside the specified target area. Here the targets sit at the four
compass points around the block (a random common rotation of up to ±30°), colours shuffled.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, top_down_quat, wrap_angle
from peract_data.sim.world import World
from peract_data.tasks.base import Task

TARGET_COLORS = {
    "red": (1.0, 0.0, 0.0, 1.0), "blue": (0.0, 0.0, 1.0, 1.0),
    "pink": (1.0, 0.55, 0.7, 1.0), "yellow": (1.0, 1.0, 0.0, 1.0),
}
BLOCK_HALF = 0.025
TARGET_HALF = 0.04
TARGET_DISTANCE = 0.17
PUSH_HEIGHT = 0.03  # tool point; the fingertips are ~1 cm lower


class SlideBlockToColorTarget(Task):
    name = "slide_block_to_color_target"
    template = "slide the block to ___ target"
    goal_colours = TARGET_COLORS
    variation_words = tuple(TARGET_COLORS)
    paper_success_10_demos = 32
    paper_keyframes = 4.7

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        block_xy = np.array([rng.uniform(0.38, 0.52), rng.uniform(-0.12, 0.12)])
        block_yaw = rng.uniform(-0.3, 0.3)
        world.add_box("block", [BLOCK_HALF] * 3, [*block_xy, BLOCK_HALF],
                      quat_from_axis_angle([0, 0, 1], block_yaw), rgba=(0.1, 0.7, 0.2, 1), mass=0.1,
                      friction=0.5)
        base_angle = rng.uniform(-np.pi / 6, np.pi / 6)
        order = rng.permutation(4)
        self.target_xy = {}
        for slot, color_index in enumerate(order):
            color = list(TARGET_COLORS)[color_index]
            angle = base_angle + slot * np.pi / 2
            xy = block_xy + TARGET_DISTANCE * np.array([np.cos(angle), np.sin(angle)])
            world.add_box(f"target_{color}", [TARGET_HALF, TARGET_HALF, 0.0005], [*xy, 0.0005],
                          quat_from_axis_angle([0, 0, 1], angle), rgba=TARGET_COLORS[color], mass=0.0,
                          collision=False)
            self.target_xy[color] = xy
            self._target_angle = getattr(self, "_target_angle", {})
            self._target_angle[color] = angle

    def _target(self) -> tuple[str, np.ndarray]:
        color = list(TARGET_COLORS)[self.variation]
        return color, self.target_xy[color]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        block, _ = world.body_pose("block")
        _, target = self._target()
        d = target - block[:2]
        d /= np.linalg.norm(d)
        # Fingers' broad side across the push direction; the gripper is symmetric under a half
        # turn, so pick the yaw nearest the current one to keep the wrist in range.
        yaw = wrap_angle(np.arctan2(d[1], d[0]) + np.pi / 2)
        if yaw > np.pi / 2:
            yaw -= np.pi
        elif yaw < -np.pi / 2:
            yaw += np.pi
        quat = top_down_quat(yaw)
        start = block[:2] - d * (BLOCK_HALF * 1.4 + 0.03)
        end = target - d * (BLOCK_HALF + 0.012)
        yield Waypoint(np.array([*start, 0.12]), quat, gripper_open=False, ignore_collisions=False)
        yield Waypoint(np.array([*start, PUSH_HEIGHT]), quat, gripper_open=False, ignore_collisions=True)
        yield Waypoint(np.array([*end, PUSH_HEIGHT]), quat, gripper_open=False, ignore_collisions=True)
        yield Waypoint(np.array([*end, 0.15]), quat, gripper_open=False, ignore_collisions=True)

    def success(self, world: World) -> bool:
        color, target = self._target()
        block, _ = world.body_pose("block")
        # "Some part of the block is inside the target": the block's footprint (bounded by its
        # inscribed circle, conservatively) overlaps the target square in the target's frame.
        angle = self._target_angle[color]
        rel = block[:2] - target
        c, s = np.cos(-angle), np.sin(-angle)
        local = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
        return bool(np.all(np.abs(local) < TARGET_HALF + BLOCK_HALF) and block[2] < 0.05)
