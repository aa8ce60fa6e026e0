"""close_jar: put the lid on the jar of the named colour and screw it on (20 variations).

Paper (Appendix A, "Close Jar"): 1 lid and 2 coloured jars, the colours sampled from the full set
of 20 colour instances; "close the ___ jar". Success metric: the lid is on top of the specified
jar and the gripper is not grasping anything. Variation v names colour ``COLOR_NAMES[v]``; the
other jar gets a distractor colour drawn from the other 19, and which of the two jars is the named
one is drawn too.

Scene (``assets/jar.py``): two fixed jars with necks and a free lid lying upright on the table,
laid out so that every pair is far enough apart for the hand (``MIN_JAR_SPACING``,
``MIN_LID_SPACING``) and neither jar is near the straight line from the lid to the other one (the
oracle's transfer passes low over that line).

Screwing (``assets/screw.py``): the lid's skirt around the neck makes a contact revolute joint;
the twist-to-seat condition counts the lid's clockwise turn while its skirt overlaps the neck.
Success here: the lid *seated* on the named jar (coaxial within ``SEATED_RADIAL_TOL``, its disc
resting on the neck, upright), screwed at least ``SCREW_THRESHOLD`` (90 degrees; our model of
"screw the lid in", which RLBench's proximity sensor does not check), and nothing grasped.

Oracle (6 waypoints, the paper's 6.0 keyframes): above the lid (planned), straight down and
close, straight up, straight to just above the named jar's neck (turning the wrist to the start of
the screw), then the screw: a straight line that lowers the lid over the neck while turning it
``SCREW_TURN`` clockwise, ending 1 mm above the seat, where the gripper opens; then straight up.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import jar
from peract_data.tasks.assets.screw import (SCREW_THRESHOLD, SEATED_MARGIN, SEATED_MAX_TILT, SEATED_Z_TOL, TwistToSeat,
                                            screw_in_waypoints, yaw_and_tilt)
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_color

REGION = ((0.36, 0.64), (-0.26, 0.26))
REACH = (0.40, 0.68)
"""Distance from the robot base of every object's centre, metres."""
MIN_JAR_SPACING = 0.13
MIN_LID_SPACING = 0.17
"""Lid to jar centres: the hand (10.8 cm either side of the tool point along the closing axis,
3.6 cm across) clears a jar at any grasp yaw."""
TRANSFER_CLEARANCE = 0.10
"""Least distance from each jar to the straight line from the lid to the other jar."""
MAX_TRIES = 500

GRASP_BELOW_ORIGIN = 0.0
"""Tool point below the lid's origin (its disc's centre) at the grasp: the finger pads on the disc,
the fingertips 14 mm above the table and clear of the (narrower) skirt."""
LIFT_Z = 0.18
"""Lid origin height after the lift: the skirt 4.5 cm above the jars' tops."""
SCREW_START_GAP = 0.002
"""Skirt bottom above the neck's top where the screw starts."""
# The screw (assets/screw.py, SCREW_TURN): the last 18 of its 20 mm of descent overlap the neck.
SEATED_RADIAL_TOL = jar.CLEARANCE + SEATED_MARGIN
"""The lid's axis off the jar's, metres: its skirt keeps it within the clearance on the neck."""


class CloseJar(Task):
    name = "close_jar"
    template = "close the ___ jar"
    goal_colours = COLORS
    variation_words = COLOR_NAMES
    paper_success_10_demos = 32
    paper_keyframes = 6.0

    # ---- scene ----------------------------------------------------------------------------------
    def _layout(self, rng: np.random.Generator) -> list[np.ndarray]:
        """(lid, jar, jar) positions."""
        draw = _motion.uniform_xy(rng, REGION)

        def attempt() -> list[np.ndarray] | None:
            pts = [draw() for _ in range(3)]
            lid, a, b = pts
            if not all(REACH[0] <= np.linalg.norm(q) <= REACH[1] for q in pts):
                return None
            if np.linalg.norm(a - b) < MIN_JAR_SPACING or min(np.linalg.norm(lid - a), np.linalg.norm(lid - b)) \
                    < MIN_LID_SPACING:
                return None
            if min(_motion.segment_distance(b, lid, a), _motion.segment_distance(a, lid, b)) < TRANSFER_CLEARANCE:
                return None
            return pts

        return _motion.sample_layout(self.name, attempt, MAX_TRIES)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.color = COLOR_NAMES[self.variation]
        self.distractor = other_color(self.color, rng)
        lid_xy, a_xy, b_xy = self._layout(rng)
        named_first = bool(rng.random() < 0.5)
        colors = (self.color, self.distractor) if named_first else (self.distractor, self.color)
        self.jars = {}
        for xy, color in zip((a_xy, b_xy), colors):
            name = f"{color}_jar"
            world.load_urdf(name, jar.jar_urdf(COLORS[color]), [*xy, 0.0], fixed=True)
            self.jars[color] = name
        self.target_jar, self.distractor_jar = self.jars[self.color], self.jars[self.distractor]
        lid_yaw = float(rng.uniform(-np.pi, np.pi))
        world.load_urdf("lid", jar.lid_urdf(), [*lid_xy, jar.LID_ON_TABLE_Z + 0.001],
                        p.getQuaternionFromEuler([0.0, 0.0, lid_yaw]), fixed=False)
        p.changeDynamics(world.bodies["lid"].body_id, -1, lateralFriction=world.config.lateral_friction,
                         spinningFriction=0.001, rollingFriction=0.0005, physicsClientId=world.client)
        # The twist-to-seat condition of the lid on each jar (the distractor's too: screwing the lid
        # onto the wrong jar is tracked, and fails).
        self.threads = {name: TwistToSeat(world, "lid", world.body_pose(name)[0], jar.SKIRT_BOTTOM, jar.ENGAGED_Z,
                                          SEATED_RADIAL_TOL)
                        for name in (self.target_jar, self.distractor_jar)}

    # ---- state ----------------------------------------------------------------------------------
    def lid_seated_on(self, world: World, jar_name: str) -> bool:
        """The lid rests on the jar's neck: coaxial, its disc on the neck's top, upright."""
        pos, quat = world.body_pose("lid")
        axis, _ = world.body_pose(jar_name)
        _, tilt = yaw_and_tilt(quat)
        return bool(np.linalg.norm(pos[:2] - axis[:2]) <= SEATED_RADIAL_TOL
                    and abs(pos[2] - jar.LID_SEATED_Z) <= SEATED_Z_TOL and tilt <= SEATED_MAX_TILT)

    def screwed(self, jar_name: str) -> float:
        """Clockwise turn (rad) of the lid on that jar's neck since it last engaged."""
        return self.threads[jar_name].screwed

    def closed(self, world: World, jar_name: str) -> bool:
        return self.lid_seated_on(world, jar_name) and self.screwed(jar_name) >= SCREW_THRESHOLD

    def success(self, world: World) -> bool:
        return self.closed(world, self.target_jar) and not world.grasped_bodies()

    # ---- oracle ---------------------------------------------------------------------------------
    def oracle(self, world: World) -> Iterator[Waypoint]:
        lid_pos, _ = world.body_pose("lid")
        axis = world.body_pose(self.target_jar)[0]
        above_jar = np.array([axis[0], axis[1], jar.NECK_TOP + SCREW_START_GAP + jar.SKIRT_HEIGHT
                              + jar.DISC_HEIGHT / 2])
        seat = np.array([axis[0], axis[1], jar.LID_SEATED_Z])
        grasp = lid_pos - np.array([0.0, 0.0, GRASP_BELOW_ORIGIN])
        yield from screw_in_waypoints(world, "lid", grasp, lid_pos, LIFT_Z - GRASP_BELOW_ORIGIN, above_jar, seat)
