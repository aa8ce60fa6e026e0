"""push_buttons: push coloured buttons in a given order (50 variations).

Paper (Appendix A, "Push Buttons"): always three buttons in the scene, their colours sampled from
the full set of 20 colour instances; push the coloured buttons in the specified sequence.
Success metric: all the specified buttons were pressed (here: in the specified order, and no
other button pressed first: see ``success``).

Variations (a fixed enumeration, like RLBench's mix of 1-, 2- and 3-button sequences):
variation v asks for ``n = 1 + v % 3`` buttons with colours ``COLOR_NAMES[(v + 7 k) % 20]`` for
k = 0 .. n-1. Every colour opens some sequence, the colours of one sequence are distinct, and v,
v + 20 and v + 40 share a first colour but differ in length, so the 50 goals are all different.
The remaining scene buttons get distractor colours drawn from the other colours.

Presses are tracked during the episode by a step hook on ``world.step_hooks``: a cap depressed past
``PRESS_THRESHOLD`` is a press; it must come back above ``RELEASE_THRESHOLD`` before it can count
again. The oracle uses a closed gripper: for each button a collision-free move above it, then a
straight-line press down. The last press is the final keyframe (as RLBench's demos, 2 keyframes
per button: 2, 4 or 6).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, top_down_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import buttons
from peract_data.tasks.base import COLOR_NAMES, COLORS, Task

NUM_BUTTONS = 3
BUTTON_REGION = ((0.36, 0.62), (-0.22, 0.22))
MIN_SPACING = 0.13             # between button centres: the closed fingers never touch a neighbour
ABOVE = 0.21                   # tool point above the cap top: see oracle()
FINGERTIP_BELOW_TOOL = 0.009   # the closed fingertips reach this far below the tool point (measured)
PRESS_DEPTH = 0.009            # fingertips aim this far below the cap rest top (travel 0.012)


def sequence(variation: int) -> list[str]:
    """The colours to press, in order, for ``variation`` (see the module docstring)."""
    n = 1 + variation % 3
    return [COLOR_NAMES[(variation + 7 * k) % len(COLOR_NAMES)] for k in range(n)]


class PushButtons(Task):
    name = "push_buttons"
    num_variations = 50
    template = "push the ___ button, [then the ___ button]"
    goal_colours = COLORS
    paper_success_10_demos = 56
    paper_keyframes = 3.8

    def goal(self, variation: int) -> str:
        # The template's optional part repeats once per further button: more than blanks to fill.
        self.check_variation(variation)
        colors = sequence(variation)
        return "push the " + ", then the ".join(f"{c} button" for c in colors)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.targets = sequence(self.variation)
        spare = [c for c in COLOR_NAMES if c not in self.targets]
        distractors = [spare[i] for i in rng.choice(len(spare), NUM_BUTTONS - len(self.targets), replace=False)]
        colors = [self.targets[i] if i < len(self.targets) else distractors[i - len(self.targets)]
                  for i in range(NUM_BUTTONS)]
        colors = [colors[i] for i in rng.permutation(NUM_BUTTONS)]
        # Rejection sampling of well-separated positions (deterministic: rng only).
        points = _motion.sample_points(NUM_BUTTONS, _motion.uniform_xy(rng, BUTTON_REGION),
                                       lambda xy, placed: all(np.linalg.norm(xy - q) >= MIN_SPACING for q in placed),
                                       tries=None)
        self.button_names: dict[str, str] = {}
        for color, xy in zip(colors, points):
            name = f"button_{color}"
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            body = world.load_urdf(name, buttons.button_urdf(COLORS[color]), [*xy, 0.0],
                                   quat_from_axis_angle([0, 0, 1], yaw))
            # The return spring: a deliberate holding motor (load_urdf released the default one).
            p.setJointMotorControl2(body, buttons.CAP_JOINT, p.POSITION_CONTROL, targetPosition=0.0,
                                    force=buttons.SPRING_FORCE, physicsClientId=world.client)
            self.button_names[color] = name
        self.presses: list[str] = []
        self._down = {c: False for c in self.button_names}
        world.step_hooks.append(self._track_presses)

    def _track_presses(self, world: World) -> None:
        for color, name in self.button_names.items():
            depth = -world.joint_position(name, buttons.CAP_JOINT)
            if not self._down[color] and depth > buttons.PRESS_THRESHOLD:
                self._down[color] = True
                self.presses.append(color)
            elif self._down[color] and depth < buttons.RELEASE_THRESHOLD:
                self._down[color] = False

    def cap_top(self, world: World, color: str) -> np.ndarray:
        pos, _ = world.body_pose(self.button_names[color])
        return np.array([pos[0], pos[1], pos[2] + buttons.CAP_REST_TOP])

    def oracle(self, world: World) -> Iterator[Waypoint]:
        quat = top_down_quat(0.0)
        for color in self.targets:
            top = self.cap_top(world, color)
            # Collision-free move above the button (the gripper closes there, before the first
            # press), then a straight-line press to a pose the arm reaches against the cap's
            # spring: fingertips PRESS_DEPTH below the rest top, within the cap's travel.
            yield Waypoint(top + [0.0, 0.0, ABOVE], quat, gripper_open=False, ignore_collisions=False)
            press = top + [0.0, 0.0, FINGERTIP_BELOW_TOOL - PRESS_DEPTH]
            yield Waypoint(press, quat, gripper_open=False, ignore_collisions=True)

    def first_presses(self) -> list[str]:
        """Colours in the order each button was first pressed."""
        order: list[str] = []
        for c in self.presses:
            if c not in order:
                order.append(c)
        return order

    def success(self, world: World) -> bool:
        # The specified buttons, first pressed in the specified order, and no distractor pressed:
        # pressing everything in the scene would otherwise pass too. Re-pressing a button already
        # pressed is harmless (RLBench's conditions also stay met once met).
        return self.first_presses() == self.targets
