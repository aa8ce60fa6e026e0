"""insert_onto_square_peg: put the square ring on the spoke of the named colour (20 variations).

Paper (Appendix A, "Insert Peg"): 1 square ring and 1 spoke platform with three coloured spokes,
the colours sampled from the full set of 20 colour instances; "put the ring on the ___ spoke".
Success metric: the square is on the specified spoke. Variation v names colour ``COLOR_NAMES[v]``;
the other two spokes get two different colours drawn from the other 19, and the named spoke's
place in the row is drawn too.

Scene (``assets/spokes.py``): the platform at a random position and any yaw, the ring lying flat
on the table at any yaw, at least ``RING_SPOKE_SPACING`` from every spoke and
``RING_BASE_SPACING`` from the base's footprint (room for the hand and the fingers).

Success: the named spoke passes through the ring's hole (its axis inside the hole, in the ring's
frame) with the ring below the spoke's top; where the gripper is does not matter (the paper's
metric does not ask).

Oracle (6 waypoints; the paper's demos average 5.0 keyframes): above the ring (planned), down and
close across two opposite outer faces, straight up over the spokes' tops, straight to above the
named spoke turning the ring square to it (the hand's closing axis across the row, so the long
hand never overhangs a neighbouring spoke), straight down until the ring is ``RELEASE_DEPTH``
down the spoke, where the gripper opens (the ring drops onto the base), then straight up.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix, top_down_quat, wrap_angle
from peract_data.sim.kinematics import IKError
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import spokes
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_colors

NUM_SPOKES = 3
PLATFORM_REGION = ((0.45, 0.58), (-0.16, 0.16))
RING_REGION = ((0.34, 0.66), (-0.30, 0.30))
REACH = (0.40, 0.68)
"""Distance from the robot base of the ring and of every spoke, metres."""
RING_SPOKE_SPACING = 0.17
RING_BASE_SPACING = 0.10
MAX_TRIES = 500

GRASP_ABOVE_ORIGIN = 0.004
"""Tool point above the ring's centre at the grasp: fingertips ~5 mm above the table."""
CARRY_CLEARANCE = 0.015
"""Ring bottom above the spokes' tops while carried."""
RELEASE_DEPTH = 0.04
"""Ring bottom this far below the spoke's top at the release."""
RETREAT = 0.12
WRIST_LIMIT = 2.6
"""rad: |joint 7| allowed at the grasp and at the placement."""
MIN_TRANSFER_MOTION = 0.6
"""rad: the least largest-joint motion of the move to above the spoke (keyframe heuristic)."""


def _rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


class InsertOntoSquarePeg(Task):
    name = "insert_onto_square_peg"
    template = "put the ring on the ___ spoke"
    goal_colours = COLORS
    variation_words = COLOR_NAMES
    paper_success_10_demos = 4
    paper_keyframes = 5.0

    # ---- scene ----------------------------------------------------------------------------------
    @staticmethod
    def spoke_positions(center_xy, yaw: float) -> list[np.ndarray]:
        return [np.asarray(center_xy)[:2] + _rot2(yaw) @ np.array([x, 0.0]) for x in spokes.SPOKE_X]

    @staticmethod
    def _outside_base(xy: np.ndarray, center: np.ndarray, yaw: float) -> float:
        """Distance from ``xy`` to the base's footprint rectangle."""
        local = np.abs(_rot2(yaw).T @ (xy - center))
        d = np.maximum(local - np.array(spokes.BASE_SIZE[:2]) / 2, 0.0)
        return float(np.linalg.norm(d))

    def _layout(self, rng: np.random.Generator) -> tuple[np.ndarray, float, np.ndarray]:
        """(platform centre, platform yaw, ring position)."""
        platform_draw, ring_draw = _motion.uniform_xy(rng, PLATFORM_REGION), _motion.uniform_xy(rng, RING_REGION)

        def attempt() -> tuple[np.ndarray, float, np.ndarray] | None:
            center = platform_draw()
            yaw = float(rng.uniform(-np.pi, np.pi))
            spoke_xy = self.spoke_positions(center, yaw)
            if not all(REACH[0] <= np.linalg.norm(s) <= REACH[1] for s in spoke_xy):
                return None
            ring = ring_draw()
            if not REACH[0] <= np.linalg.norm(ring) <= REACH[1]:
                return None
            if min(np.linalg.norm(ring - s) for s in spoke_xy) < RING_SPOKE_SPACING:
                return None
            if self._outside_base(ring, center, yaw) < RING_BASE_SPACING:
                return None
            return center, yaw, ring

        return _motion.sample_layout(self.name, attempt, MAX_TRIES)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.color = COLOR_NAMES[self.variation]
        self.distractors = other_colors(self.color, rng, NUM_SPOKES - 1)
        colors = [self.color] + self.distractors
        order = rng.permutation(NUM_SPOKES)
        self.spoke_colors = [colors[int(i)] for i in order]
        center, yaw, ring_xy = self._layout(rng)
        self.platform_yaw = yaw
        quat = quat_from_axis_angle([0, 0, 1], yaw)
        world.add_box("spoke_platform", [s / 2 for s in spokes.BASE_SIZE], [*center, spokes.BASE_SIZE[2] / 2], quat,
                      rgba=spokes.BASE_RGBA, mass=0.0)
        half = [spokes.SPOKE_SIDE / 2, spokes.SPOKE_SIDE / 2, spokes.SPOKE_HEIGHT / 2]
        for xy, color in zip(self.spoke_positions(center, yaw), self.spoke_colors):
            world.add_box(f"{color}_spoke", half, [*xy, spokes.BASE_TOP + spokes.SPOKE_HEIGHT / 2], quat,
                          rgba=COLORS[color], mass=0.0)
        self.target_spoke = f"{self.color}_spoke"
        ring_yaw = float(rng.uniform(-np.pi, np.pi))
        world.load_urdf("square_ring", spokes.ring_urdf(), [*ring_xy, spokes.RING_HEIGHT / 2 + 0.001],
                        quat_from_axis_angle([0, 0, 1], ring_yaw), fixed=False)
        p.changeDynamics(world.bodies["square_ring"].body_id, -1, lateralFriction=world.config.lateral_friction,
                         physicsClientId=world.client)

    # ---- state ----------------------------------------------------------------------------------
    def ring_on(self, world: World, spoke: str) -> bool:
        """The spoke passes through the ring's hole: its axis inside the hole (ring frame) and the
        ring below the spoke's top."""
        ring_pos, ring_quat = world.body_pose("square_ring")
        spoke_pos, _ = world.body_pose(spoke)
        rot = quat_to_matrix(ring_quat)
        # Where the spoke's axis crosses the ring's mid-plane, in the ring's frame.
        local = rot.T @ (np.array([spoke_pos[0], spoke_pos[1], ring_pos[2]]) - ring_pos)
        inside = bool(np.all(np.abs(local[:2]) < spokes.RING_HOLE / 2))
        return inside and ring_pos[2] < spokes.SPOKE_TOP

    def success(self, world: World) -> bool:
        return self.ring_on(world, self.target_spoke)

    # ---- oracle ---------------------------------------------------------------------------------
    def _ik(self, position, yaw: float, seed) -> np.ndarray | None:
        try:
            return _motion.kinematics().ik(np.asarray(position), top_down_quat(yaw), seed, restarts=5)
        except IKError:
            return None

    def _yaws(self, world: World, ring_yaw: float, lift: np.ndarray, above: np.ndarray) -> tuple[float, float]:
        """(grasp yaw, placement yaw). The grasp closes across two opposite faces of the ring (4
        choices), the placement's closing axis is across the row of spokes (2 choices); the ring
        then sits square to the spokes in every pairing. Of the pairings whose wrist stays inside
        ``WRIST_LIMIT`` and that turn the ring by at most 90 degrees on the way (see
        ``assets.screw.SCREW_TURN``: the grasp's older contact points keep their normals while hand
        and ring turn, and turned much further they drag the ring along with a finger when the
        gripper opens), take one whose transfer move is long enough with the least turn."""
        q_now, _ = world.arm_state()
        q_lift = self._ik(lift, 0.0, q_now)
        q_above = self._ik(above, 0.0, q_lift if q_lift is not None else q_now)
        if q_lift is None or q_above is None:
            return wrap_angle(ring_yaw - np.pi / 2), wrap_angle(self.platform_yaw)
        trans = float(np.max(np.abs(q_above[:6] - q_lift[:6])))
        best = None
        for k in range(4):
            grasp = ring_yaw - np.pi / 2 + k * np.pi / 2
            j7_grasp = q_lift[6] - grasp
            # The representation of the yaw that the IK's branch takes: joint 7 inside its range.
            j7_grasp = wrap_angle(j7_grasp)
            grasp = q_lift[6] - j7_grasp
            for place0 in (self.platform_yaw, self.platform_yaw + np.pi):
                turn = wrap_angle(place0 - grasp)
                j7_place = j7_grasp + (q_above[6] - q_lift[6]) - turn
                if abs(j7_grasp) > WRIST_LIMIT or abs(j7_place) > WRIST_LIMIT or abs(turn) > np.pi / 2 + 1e-6:
                    continue
                motion = max(trans, abs(j7_place - j7_grasp))
                key = (motion < MIN_TRANSFER_MOTION, abs(turn) if motion >= MIN_TRANSFER_MOTION else -motion)
                if best is None or key < best[0]:
                    best = (key, grasp, grasp + turn)
        if best is None:
            return wrap_angle(ring_yaw - np.pi / 2), wrap_angle(self.platform_yaw)
        return best[1], best[2]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        ring_pos, ring_quat = world.body_pose("square_ring")
        ring_yaw = _motion.quat_yaw(ring_quat)
        spoke_pos, _ = world.body_pose(self.target_spoke)
        grasp = ring_pos + np.array([0.0, 0.0, GRASP_ABOVE_ORIGIN])
        carry_z = spokes.SPOKE_TOP + CARRY_CLEARANCE + spokes.RING_HEIGHT / 2 + GRASP_ABOVE_ORIGIN
        lift = np.array([grasp[0], grasp[1], carry_z])
        above = np.array([spoke_pos[0], spoke_pos[1], carry_z])
        grasp_yaw, place_yaw = self._yaws(world, ring_yaw, lift, above)
        qg = top_down_quat(grasp_yaw)
        yield Waypoint(grasp + [0, 0, _motion.PRE_GRASP_ABOVE], qg, gripper_open=True, ignore_collisions=False)
        yield Waypoint(grasp, qg, gripper_open=False, ignore_collisions=True)
        yield Waypoint(lift, qg, gripper_open=False, ignore_collisions=True)
        # Where the ring really hangs in the hand now (its centre in the tool frame): put the tool
        # where that centre lands on the spoke's axis.
        offset = _motion.origin_in_tool_frame(world, "square_ring")
        qp = top_down_quat(place_yaw)
        rot_p = quat_to_matrix(qp)
        ring_above = np.array([spoke_pos[0], spoke_pos[1], spokes.SPOKE_TOP + CARRY_CLEARANCE
                               + spokes.RING_HEIGHT / 2])
        yield Waypoint(ring_above - rot_p @ offset, qp, gripper_open=False, ignore_collisions=True)
        ring_release = np.array([spoke_pos[0], spoke_pos[1], spokes.SPOKE_TOP - RELEASE_DEPTH
                                 + spokes.RING_HEIGHT / 2])
        release = ring_release - rot_p @ offset
        yield Waypoint(release, qp, gripper_open=True, ignore_collisions=True)
        yield Waypoint(release + [0, 0, RETREAT], qp, gripper_open=True, ignore_collisions=True)
