"""open_drawer: open the top, middle or bottom drawer of a cabinet (3 variations).

Paper (Appendix A): 1 drawer (cabinet); "open the ___ drawer"; success when the prismatic joint of
the specified drawer is fully extended. Here, as in RLBench's task code: pulled out at least 15 cm of
its 18 cm travel (``assets.drawer.OPEN_DISTANCE``); the oracle pulls to 95 % (``PULL_FRACTION``), short of the joint
stop so that the arm settles exactly on its waypoint. The three handles look the same: only their height tells the
drawers apart. Cabinet placement and yaw are randomised within a kinematically feasible range
(see ``assets/drawer.py``).

Oracle (3 waypoints, the paper's 3.0 keyframes): above-front of the handle (planned), down onto the
bar and close, pull straight out along the drawer axis (the demo ends holding the handle).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.sim.world import World
from peract_data.tasks.assets.drawer import DRAWERS, PULL_FRACTION, PULL_PITCH, TRAVEL, Cabinet, CabinetPose
from peract_data.tasks.base import Task

PRE_GRASP = 0.08  # back along the approach axis from the bar


class OpenDrawer(Task):
    name = "open_drawer"
    template = "open the ___ drawer"
    variation_words = DRAWERS
    paper_success_10_demos = 68
    paper_keyframes = 3.0

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.cabinet = Cabinet(world, CabinetPose.sample(rng))

    @property
    def drawer(self) -> str:
        return DRAWERS[self.variation]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        yield from handle_pull_waypoints(self.cabinet, self.drawer, release=False)

    def success(self, world: World) -> bool:
        return self.cabinet.is_open(self.drawer)


def handle_pull_waypoints(cabinet: Cabinet, drawer: str, release: bool) -> Iterator[Waypoint]:
    """Grasp the drawer's handle and pull it out to PULL_FRACTION of its travel (shared with
    put_item_in_drawer). ``release``: open the gripper at the end of the pull."""
    quat = cabinet.handle_grasp_quat()
    approach = cabinet.handle_approach()
    handle = cabinet.handle_position(drawer)
    yield Waypoint(handle - PRE_GRASP * approach, quat, gripper_open=True, ignore_collisions=False)
    yield Waypoint(handle, quat, gripper_open=False, ignore_collisions=True)
    # Pull along the drawer axis from where the handle actually is now (the close may nudge it).
    handle = cabinet.handle_position(drawer)
    remaining = PULL_FRACTION * TRAVEL - cabinet.opening(drawer)
    yield Waypoint(handle - remaining * cabinet.inward, cabinet.handle_grasp_quat(PULL_PITCH), gripper_open=release,
                   ignore_collisions=True)
