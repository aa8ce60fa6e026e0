"""light_bulb_in: take the bulb from the holder of the named colour and screw it into the lamp
stand (20 variations).

Paper (Appendix A, "Screw Bulb"): 2 light bulbs, 2 holders and 1 lamp stand; the holder colours
sampled from the full set of 20 colour instances, always one named and one distractor holder;
"screw in the ___ light bulb". Success metric: the bulb from the specified holder is inside the
lamp stand's dock. Variation v names colour ``COLOR_NAMES[v]``; the other holder gets a distractor
colour drawn from the other 19. The bulbs look alike: only their holders tell them apart.

Scene (``assets/lamp.py``): the lamp stand and the two holders, each with a bulb standing in it,
far enough apart that the hand grasping a bulb clears the others (``HOLDER_SPACING``,
``LAMP_SPACING``).

Screwing (``assets/screw.py``): the cap inside the dock makes a contact revolute joint; the
twist-to-seat condition counts the bulb's clockwise turn while its cap is in the dock. Success
here: the named bulb *seated* in the dock (its cap's bottom on the dock's floor, within the
clearance of its axis, upright), screwed at least ``SCREW_THRESHOLD`` (90 degrees; our model of
"screw in", which RLBench's proximity sensor does not check), and not held (RLBench's task also
requires ``NothingGrasped``).

Oracle (6 waypoints; the paper's demos average 7.0 keyframes): above the named bulb (planned),
down and close on its glass, straight up, straight to just above the dock (turning the wrist to
the start of the screw), the screw: a straight line that lowers the cap into the dock to 1 mm
above its floor while turning it ``SCREW_TURN`` clockwise, where the gripper opens; then straight
up.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import lamp
from peract_data.tasks.assets.screw import (SCREW_THRESHOLD, SEATED_MARGIN, SEATED_MAX_TILT, SEATED_Z_TOL, TwistToSeat,
                                            screw_in_waypoints, yaw_and_tilt)
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task, other_color

LAMP_REGION = ((0.45, 0.60), (-0.18, 0.18))
HOLDER_REGION = ((0.36, 0.64), (-0.28, 0.28))
REACH = (0.40, 0.64)
"""Distance from the robot base of the lamp and the holders, metres: further out, the arm sags a few
millimetres short of a grasp this low."""
HOLDER_SPACING = 0.15
LAMP_SPACING = 0.18
MAX_TRIES = 500

LIFT_Z = 0.2
"""Bulb origin height after the lift: the cap's bottom 4.3 cm above the dock's rim."""
SCREW_START_GAP = 0.003
"""Cap bottom above the dock's rim where the screw starts."""
# The screw (assets/screw.py, SCREW_TURN): the last 24 of its 27 mm of descent are in the dock.
SEATED_RADIAL_TOL = lamp.CLEARANCE + SEATED_MARGIN
"""The cap's bottom off the dock's axis, metres: the dock's wall keeps it within the clearance."""


class LightBulbIn(Task):
    name = "light_bulb_in"
    template = "screw in the ___ light bulb"
    goal_colours = COLORS
    variation_words = COLOR_NAMES
    paper_success_10_demos = 28
    paper_keyframes = 7.0

    # ---- scene ----------------------------------------------------------------------------------
    def _layout(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lamp, holder, holder) positions."""
        lamp_draw, holder_draw = _motion.uniform_xy(rng, LAMP_REGION), _motion.uniform_xy(rng, HOLDER_REGION)

        def attempt() -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
            lamp_xy, a, b = lamp_draw(), holder_draw(), holder_draw()
            if not all(REACH[0] <= np.linalg.norm(q) <= REACH[1] for q in (lamp_xy, a, b)):
                return None
            if np.linalg.norm(a - b) < HOLDER_SPACING:
                return None
            if min(np.linalg.norm(a - lamp_xy), np.linalg.norm(b - lamp_xy)) < LAMP_SPACING:
                return None
            return lamp_xy, a, b

        return _motion.sample_layout(self.name, attempt, MAX_TRIES)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.color = COLOR_NAMES[self.variation]
        self.distractor = other_color(self.color, rng)
        lamp_xy, a_xy, b_xy = self._layout(rng)
        named_first = bool(rng.random() < 0.5)
        colors = (self.color, self.distractor) if named_first else (self.distractor, self.color)
        world.load_urdf("lamp_stand", lamp.lamp_urdf(), [*lamp_xy, 0.0], fixed=True)
        self.bulbs = {}
        for xy, color in zip((a_xy, b_xy), colors):
            world.load_urdf(f"{color}_holder", lamp.holder_urdf(COLORS[color]), [*xy, 0.0], fixed=True)
            bulb = f"{color}_holder_bulb"
            yaw = float(rng.uniform(-np.pi, np.pi))
            world.load_urdf(bulb, lamp.bulb_urdf(), [*xy, lamp.BULB_IN_HOLDER_Z + 0.001],
                            [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)], fixed=False)
            body = world.bodies[bulb].body_id
            p.changeDynamics(body, -1, lateralFriction=world.config.lateral_friction, spinningFriction=0.001,
                             physicsClientId=world.client)
            self.bulbs[color] = bulb
        self.target_bulb, self.distractor_bulb = self.bulbs[self.color], self.bulbs[self.distractor]
        dock = world.body_pose("lamp_stand")[0]
        self.threads = {name: TwistToSeat(world, name, dock, lamp.CAP_BOTTOM, lamp.ENGAGED_Z, SEATED_RADIAL_TOL)
                        for name in (self.target_bulb, self.distractor_bulb)}

    # ---- state ----------------------------------------------------------------------------------
    def seated(self, world: World, bulb: str) -> bool:
        """The bulb stands in the dock: its cap's bottom on the dock's floor (within the clearance
        of its axis), upright."""
        cap = self.threads[bulb].probe_position(world)
        axis, _ = world.body_pose("lamp_stand")
        _, tilt = yaw_and_tilt(world.body_pose(bulb)[1])
        return bool(np.linalg.norm(cap[:2] - axis[:2]) <= SEATED_RADIAL_TOL
                    and abs(cap[2] - lamp.DOCK_FLOOR) <= SEATED_Z_TOL and tilt <= SEATED_MAX_TILT)

    def screwed(self, bulb: str) -> float:
        """Clockwise turn (rad) of that bulb in the dock since its cap last went in."""
        return self.threads[bulb].screwed

    def screwed_in(self, world: World, bulb: str) -> bool:
        return self.seated(world, bulb) and self.screwed(bulb) >= SCREW_THRESHOLD

    def success(self, world: World) -> bool:
        return self.screwed_in(world, self.target_bulb) and not world.is_grasping(self.target_bulb)

    # ---- oracle ---------------------------------------------------------------------------------
    def oracle(self, world: World) -> Iterator[Waypoint]:
        bulb_pos, _ = world.body_pose(self.target_bulb)
        axis = world.body_pose("lamp_stand")[0]
        above_dock = np.array([axis[0], axis[1], lamp.DOCK_RIM + SCREW_START_GAP + lamp.CAP_BELOW_ORIGIN])
        seat = np.array([axis[0], axis[1], lamp.BULB_SEATED_Z])
        yield from screw_in_waypoints(world, self.target_bulb, bulb_pos, bulb_pos, LIFT_Z, above_dock, seat)
