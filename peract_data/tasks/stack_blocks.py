"""stack_blocks: stack N blocks of the named colour on the green platform (60 variations).

Paper (Appendix A): 8 colour blocks, 4 of the specified colour and 4 distractors of another
colour, both from the full set of 20 colour instances, and 1 green platform; "stack ___ ___
blocks" (e.g. "stack 2 red blocks"); success when N blocks are inside the area of the green
platform.

Variations: ``variation = 3 * colour_index + (N - 2)``, i.e. colour ``COLOR_NAMES[v // 3]`` and
``N = 2 + v % 3`` (N in 2..4). The distractor colour is drawn from the rng among the other 19.
The platform is a thin slab in its own shade of green, ``PLATFORM_RGBA``, which is neither the
"green" nor the "lime" block colour, so that a green or lime target stays distinguishable from it.
Blocks and platform get random non-overlapping poses by rejection sampling.

Oracle, per block: pre-grasp above it (planned), straight down and close (the grasp yaw closes the
fingers across the direction to the platform), straight up to a transfer height above the stack,
straight to just above the stack's real top (through a point above it when a block on the table is
in the way of the diagonal), open, and straight up. Each place height comes from where the blocks
and the held block really are when the waypoint is computed.

Success (RLBench's ``DetectedSeveralCondition`` counts at least N): at least N target-colour
blocks are on the platform's area and stacked, i.e. each rests on the platform or on a block that
is itself (recursively) resting on it, and none of them is held by the gripper.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_color

BLOCK_HALF = 0.025
BLOCK_MASS = 0.1
NUM_PER_COLOR = 4
PLATFORM_HALF = (0.05, 0.05, 0.005)
PLATFORM_TOP = 2 * PLATFORM_HALF[2]
PLATFORM_RGBA = (0.35, 0.75, 0.4, 1.0)
# Sampling regions (robot base frame). Blocks stay between BLOCK_MIN_REACH and BLOCK_REACH from
# the base so that every top-down grasp and lift has a well-behaved IK solution; the platform is
# kept central because a 4-block stack (21 cm) needs room above it.
PLATFORM_REGION = ((0.40, 0.52), (-0.12, 0.12))
BLOCK_REGION = ((0.34, 0.64), (-0.30, 0.30))
BLOCK_REACH = 0.66
BLOCK_MIN_REACH = 0.42
"""Nearer the base than this, the IK of a top-down grasp (seeded from wherever the arm is) can
land on a folded branch from which the lift crosses a singularity."""
BLOCK_SPACING = 0.11
"""Minimum distance between block centres: room for the open fingers (8 cm apart) around a block."""
PLATFORM_SPACING = 0.16
"""Minimum distance from a block's centre to the platform's: the hand (20 cm across the fingers)
must not touch a tall stack while it grasps a block next to it."""
PRE_GRASP_ABOVE_STACK = 0.07
"""The pre-grasp's tool point is this far above the stack's top, and at least
``_motion.PRE_GRASP_ABOVE`` above the block's centre."""
PLACE_CLEARANCE = 0.008
"""The held block is released this far above the stack's top."""
TRANSFER_MIN = 0.14
TRANSFER_ABOVE_STACK = 0.08
"""Transfer height of the tool: above the stack top by this (the held block hangs 2.5 cm below)."""
PASS_CLEARANCE = 0.015
"""A diagonal move may pass over a block on the table only this much higher than its top."""
REST_TOLERANCE = 0.012
"""Success: how far (m) a block's centre may be from the height of resting on its support."""


def variation_params(variation: int) -> tuple[str, int]:
    """(colour name, number of blocks to stack) of a variation."""
    return COLOR_NAMES[variation // 3], 2 + variation % 3


class StackBlocks(Task):
    name = "stack_blocks"
    num_variations = 3 * len(COLOR_NAMES)
    template = "stack ___ ___ blocks"
    goal_colours = COLORS
    variation_words = tuple((str(count), color) for color, count in map(variation_params, range(num_variations)))
    paper_success_10_demos = 12
    paper_keyframes = 14.6

    # ---- scene ----------------------------------------------------------------------------------
    def _layout(self, rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
        """(platform position, block positions)."""
        platform_draw, block_draw = _motion.uniform_xy(rng, PLATFORM_REGION), _motion.uniform_xy(rng, BLOCK_REGION)

        def attempt() -> tuple[np.ndarray, list[np.ndarray]] | None:
            platform = platform_draw()
            blocks = _motion.sample_points(
                2 * NUM_PER_COLOR, block_draw,
                lambda xy, placed: bool(BLOCK_MIN_REACH <= np.linalg.norm(xy) <= BLOCK_REACH
                                        and np.linalg.norm(xy - platform) >= PLATFORM_SPACING
                                        and all(np.linalg.norm(xy - b) >= BLOCK_SPACING for b in placed)))
            return None if blocks is None else (platform, blocks)  # None: jammed, start over

        return _motion.sample_layout(self.name, attempt)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        color, self.count = variation_params(self.variation)
        distractor = other_color(color, rng)
        platform_xy, block_xy = self._layout(rng)
        platform_yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
        world.add_box("platform", list(PLATFORM_HALF), [*platform_xy, PLATFORM_HALF[2]],
                      quat_from_axis_angle([0, 0, 1], platform_yaw), rgba=PLATFORM_RGBA, mass=0.0)
        self.target_blocks = [f"{color}_block_{i}" for i in range(NUM_PER_COLOR)]
        self.distractor_blocks = [f"{distractor}_block_{i}" for i in range(NUM_PER_COLOR)]
        # A random permutation hands out the sampled positions: the first ones (drawn while the
        # table was emptiest) go to neither colour systematically.
        order = rng.permutation(2 * NUM_PER_COLOR)
        names = self.target_blocks + self.distractor_blocks
        for k, i in enumerate(order):
            name = names[i]
            rgba = COLORS[color] if i < NUM_PER_COLOR else COLORS[distractor]
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            world.add_box(name, [BLOCK_HALF] * 3, [*block_xy[k], BLOCK_HALF + 0.001],
                          quat_from_axis_angle([0, 0, 1], yaw), rgba=rgba, mass=BLOCK_MASS)
        self.color, self.distractor = color, distractor

    # ---- geometry helpers ------------------------------------------------------------------------
    def _platform(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = world.body_pose("platform")
        return pos[:2], quat_to_matrix(quat)[:2, :2]

    def _over_platform(self, world: World, xy: np.ndarray) -> bool:
        """Whether a block centred at ``xy`` has part of its footprint over the platform."""
        centre, rot = self._platform(world)
        local = rot.T @ (np.asarray(xy)[:2] - centre)
        return bool(np.all(np.abs(local) < np.array(PLATFORM_HALF[:2]) + BLOCK_HALF))

    def _blocks(self) -> list[str]:
        return self.target_blocks + self.distractor_blocks

    def _stacked(self, world: World) -> set[str]:
        """Blocks resting on the platform, or on a block that (recursively) does, not held."""
        pose = {n: world.body_pose(n)[0] for n in self._blocks()}
        held = set(world.grasped_bodies())
        stacked = {n for n, pos in pose.items() if n not in held and self._over_platform(world, pos)
                   and abs(pos[2] - (PLATFORM_TOP + BLOCK_HALF)) < REST_TOLERANCE}
        grew = True
        while grew:
            grew = False
            for n, pos in pose.items():
                if n in stacked or n in held:
                    continue
                for s in list(stacked):
                    below = pose[s]
                    if (np.linalg.norm(pos[:2] - below[:2]) < 2 * BLOCK_HALF
                            and abs(pos[2] - below[2] - 2 * BLOCK_HALF) < REST_TOLERANCE):
                        stacked.add(n)
                        grew = True
                        break
        return stacked

    def _aabb(self, world: World, name: str):
        return p.getAABB(world.bodies[name].body_id, physicsClientId=world.client)

    # ---- oracle ----------------------------------------------------------------------------------
    def _approach(self, world: World, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pre-grasp position, grasp position, quaternion) for picking block ``name`` now."""
        platform_xy, _ = self._platform(world)
        pos, quat = world.body_pose(name)
        yaw = _motion.quat_yaw(quat)
        # Of the two grasps a cube allows, close the fingers across the direction to the
        # platform: the hand is long along the closing axis and would sweep a tall stack.
        to_stack = platform_xy - pos[:2]
        to_stack /= max(np.linalg.norm(to_stack), 1e-9)
        candidates = [_motion.half_turn_yaw(yaw), _motion.half_turn_yaw(yaw + np.pi / 2)]
        grasp_yaw = min(candidates, key=lambda a: abs(-np.sin(a) * to_stack[0] + np.cos(a) * to_stack[1]))
        # The free move to the pre-grasp comes from above the stack: keep the fingertips (1 cm
        # below the tool point) above the stack's top all the way.
        top_z, _ = self._stack_top(world, exclude=name)
        pre = pos + [0, 0, max(_motion.PRE_GRASP_ABOVE, top_z + PRE_GRASP_ABOVE_STACK - pos[2])]
        return pre, pos.copy(), top_down_quat(grasp_yaw)

    def oracle(self, world: World) -> Iterator[Waypoint]:
        platform_xy, _ = self._platform(world)
        # Nearest first: the short transfers come while the stack is low.
        targets = sorted(self.target_blocks,
                         key=lambda n: float(np.linalg.norm(world.body_pose(n)[0][:2] - platform_xy)))[:self.count]
        approach = self._approach(world, targets[0])
        for k, name in enumerate(targets):
            pre, grasp, q = approach
            yield Waypoint(pre, q, gripper_open=True, ignore_collisions=False)
            yield Waypoint(grasp, q, gripper_open=False, ignore_collisions=True)
            top_z, _ = self._stack_top(world, exclude=name)
            height = max(TRANSFER_MIN, top_z + TRANSFER_ABOVE_STACK)
            lift = np.array([grasp[0], grasp[1], height])
            yield Waypoint(lift, q, gripper_open=False, ignore_collisions=True)
            # Where the block really hangs in the hand now: its offset from the tool point and
            # its lowest point; set it down centred on the stack's real top, just above it.
            tool, _ = world.tool_pose()
            held, _ = world.body_pose(name)
            hang = tool[2] - self._aabb(world, name)[0][2]
            top_z, top_xy = self._stack_top(world, exclude=name)
            place = np.array([*(top_xy - (held[:2] - tool[:2])), top_z + PLACE_CLEARANCE + hang])
            if not self._diagonal_is_clear(world, name, lift, place, hang, held[:2] - tool[:2]):
                yield Waypoint(np.array([place[0], place[1], height]), q, gripper_open=False,
                               ignore_collisions=True)
            yield Waypoint(place, q, gripper_open=True, ignore_collisions=True)
            # Straight up out of the stack before anything else: a planned move from down there
            # passes the open fingers within millimetres of the block just set down, and the arm
            # lags the plan enough to knock it off.
            approach = self._approach(world, targets[k + 1]) if k + 1 < len(targets) else None
            # The keyframe heuristic ignores a stop within 4 frames of the previous keyframe: rise
            # until the free move on to the next pre-grasp is long enough.
            rise = _motion.retreat_height(world, place, q, None if approach is None else (approach[0], approach[2]))
            yield Waypoint(place + [0, 0, rise], q, gripper_open=True, ignore_collisions=True)

    def _stack_top(self, world: World, exclude: str) -> tuple[float, np.ndarray]:
        """Height of the stack's top face and the xy to put the next block at."""
        platform_xy, _ = self._platform(world)
        top_z, top_xy = PLATFORM_TOP, platform_xy
        for n in self._blocks():
            if n == exclude:
                continue
            pos, _ = world.body_pose(n)
            if self._over_platform(world, pos):
                z = self._aabb(world, n)[1][2]
                if z > top_z:
                    top_z, top_xy = z, pos[:2]
        return float(top_z), np.asarray(top_xy, np.float64)

    def _diagonal_is_clear(self, world: World, held: str, start: np.ndarray, end: np.ndarray, hang: float,
                           offset: np.ndarray) -> bool:
        """Whether the held block (and the fingers beside it) can go straight from ``start`` to
        ``end`` (tool points) without touching a block on the table. Stack blocks are under the
        line's end, which it approaches from above, so they need no check."""
        others = []
        for n in self._blocks():
            pos, _ = world.body_pose(n)
            if n != held and not self._over_platform(world, pos):
                others.append((pos[:2], self._aabb(world, n)[1][2]))
        # Centre distance below which the held block (or a finger beside it) can be over another:
        # two half-diagonals plus a finger's width.
        reach = 2 * BLOCK_HALF * np.sqrt(2) + 0.03
        for t in np.linspace(0.0, 1.0, 41):
            tool = start + t * (end - start)
            bottom = tool[2] - hang
            xy = tool[:2] + offset
            for other_xy, other_top in others:
                if np.linalg.norm(xy - other_xy) < reach and bottom < other_top + PASS_CLEARANCE:
                    return False
        return True

    def success(self, world: World) -> bool:
        stacked = self._stacked(world)
        return sum(n in stacked for n in self.target_blocks) >= self.count
