"""put_item_in_drawer: open the top, middle or bottom drawer and put the block in it (3 variations).

Paper (Appendix A): 1 block and 1 drawer (cabinet); "put the item in the ___ drawer"; success when
the block is inside the specified drawer. Every drawer starts closed, so the oracle opens the drawer
first: the same handle grasp and pull as ``open_drawer`` (to ~95 % of the 18 cm travel, which
leaves ~15 cm of the drawer's inside open from above), then picks the block top-down and lowers it
into the open part. RLBench puts the item on top of the cabinet; here the cabinet stands 0.68-0.74 m
out (nearer, the pulled handle is out of reach) and its 0.45 m top is then beyond a top-down grasp
(no IK), so the block starts on the table between the robot and the cabinet.

Success: the block's centre lies inside the specified drawer's box (between its walls, above its
floor and below its rim, in the drawer's own frame, so it moves with the drawer) and the gripper
does not hold it. A block in another drawer, on the cabinet or on the table fails.

Oracle (10 waypoints; the paper's RLBench oracle averages 12 keyframes): above the handle, grasp,
pull and let go, back off, above the block, grasp, lift, carry over the open drawer, lower and
release, retreat. The back-off and the height above the block are picked from a few candidates by
predicting the executor's IK and straight lines (see ``_choose_approach``): from the arm folded at
the pulled-out handle, any single choice leaves ~2 % of scenes on an IK branch where a later line
crosses a singularity or the forearm hits the drawer.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, top_down_quat
from peract_data.sim.kinematics import IKError
from peract_data.sim.planning import PlanningError, cartesian_path
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets.drawer import DRAWERS, FRONT_TOP, Cabinet, CabinetPose, slot_center_z
from peract_data.tasks.base import Task
from peract_data.tasks.open_drawer import handle_pull_waypoints

BLOCK_HALF = 0.02
BLOCK_RGBA = (0.1, 0.45, 0.9, 1.0)
# Block on the table in front of the cabinet and off to one side, cabinet frame (x into the
# cabinet, front plane at x = -DEPTH/2 = -0.14): 26-32 cm in front of the cabinet (the pulled-out
# drawer ends 17 cm out, its handle 21 cm) and 20-28 cm beside its centre line (the hand at the
# handle spans +/-10 cm). Tried and dropped: beside the cabinet or nearer to its front, reaching
# down swings the forearm over the pulled-out drawer (the IK the executor finds keeps the base
# joint turned toward the cabinet) and pushes it shut; on the centre line it is too close to the
# base, where straight top-down lines cross a wrist singularity (joint 5 flips), hence also
# MIN_REACH. The yaw stays within 15 degrees of the cabinet's, so the 20 cm wide hand grasping it
# stays roughly parallel to the front, clear of the pulled-out drawer.
BLOCK_X = (-0.46, -0.40)
BLOCK_SIDE = (0.20, 0.28)
BLOCK_YAW = np.pi / 12
MIN_REACH = 0.33  # block distance from the robot base axis, m
CARRY_CLEARANCE = 0.03  # block bottom above the open drawer's front panel (its highest part) while carrying
DROP_DISTANCE = 0.10    # release point in front of the cabinet's front plane (open part: ~0-15.6 cm); the
                        # hand (+/-3.2 cm) and link 7 (+/-4.4 cm) clear the handles of the drawers above
                        # (3.4-4.6 cm out) and the open drawer's front panel (15.6 cm)
RELEASE_GAP = 0.012     # block bottom above the drawer floor when the fingers open
PRE_GRASP_HEIGHTS = (0.10, 0.13)  # tool above the block's centre before the straight descent


class PutItemInDrawer(Task):
    name = "put_item_in_drawer"
    template = "put the item in the ___ drawer"
    variation_words = DRAWERS
    paper_success_10_demos = 16
    paper_keyframes = 12.0

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.cabinet = Cabinet(world, CabinetPose.sample(rng))

        def draw_block() -> np.ndarray:  # in the cabinet's frame
            side = 1.0 if rng.random() < 0.5 else -1.0
            return np.array([rng.uniform(*BLOCK_X), side * rng.uniform(*BLOCK_SIDE), BLOCK_HALF])

        local = _motion.first_accepted(draw_block, lambda b: np.linalg.norm(self.cabinet.to_world(b)[:2]) >= MIN_REACH)
        self.block_rel_yaw = float(rng.uniform(-BLOCK_YAW, BLOCK_YAW))
        world.add_box("block", [BLOCK_HALF] * 3, self.cabinet.to_world(local),
                      quat_from_axis_angle([0, 0, 1], self.cabinet.pose.yaw + self.block_rel_yaw),
                      rgba=BLOCK_RGBA, mass=0.08)

    @property
    def drawer(self) -> str:
        return DRAWERS[self.variation]

    def oracle(self, world: World) -> Iterator[Waypoint]:
        cab = self.cabinet
        yield from handle_pull_waypoints(cab, self.drawer, release=True)
        # The rest is planned now, from the drawer and the block where they really are.
        block, block_quat = world.body_pose("block")
        # Fingers across the pair of faces nearest to facing sideways (the block's yaw relative to
        # the cabinet folded into +/-45 degrees; it is within 15 degrees as placed).
        block_yaw = 2 * np.arctan2(block_quat[2], block_quat[3])
        rel = (block_yaw - cab.pose.yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
        grasp_quat = top_down_quat(cab.pose.yaw + rel)
        place_quat = top_down_quat(cab.pose.yaw)
        drop = cab.open_floor_point(self.drawer, DROP_DISTANCE)
        # Carrying height: on the way the block passes over the pulled-out drawer's front panel and
        # handle.
        carry_z = slot_center_z(self.drawer) + FRONT_TOP + CARRY_CLEARANCE + BLOCK_HALF
        release = drop + [0, 0, RELEASE_GAP + BLOCK_HALF]
        tail = [
            Waypoint(block, grasp_quat, gripper_open=False, ignore_collisions=True),
            Waypoint(np.array([block[0], block[1], carry_z]), grasp_quat, gripper_open=False,
                     ignore_collisions=True),
            # Over the open part of the drawer, the hand square to the cabinet so that its 20 cm
            # width lies along the drawer's width; lower, release, retreat.
            Waypoint(np.array([drop[0], drop[1], carry_z]), place_quat, gripper_open=False,
                     ignore_collisions=True),
            Waypoint(release, place_quat, gripper_open=True, ignore_collisions=True),
            Waypoint(release + [0, 0, 0.15], place_quat, gripper_open=True, ignore_collisions=True),
        ]
        # Back off from the released handle (planned), preferred first: straight up, turning the hand
        # top-down (unfolds the wrist); other heights and orientations; or straight to high above
        # the block.
        tool, pull_quat = world.tool_pose()
        back_offs = [Waypoint(tool + [0, 0, up], quat, gripper_open=True, ignore_collisions=False)
                     for up, quat in ((0.15, place_quat), (0.15, grasp_quat), (0.20, place_quat),
                                      (0.10, pull_quat), (0.25, place_quat))]
        back_offs += [Waypoint(np.array([block[0], block[1], z]), grasp_quat, gripper_open=True,
                               ignore_collisions=False) for z in (0.35, 0.45, 0.25)]
        pre_grasps = [Waypoint(block + [0, 0, h], grasp_quat, gripper_open=True, ignore_collisions=False)
                      for h in PRE_GRASP_HEIGHTS]
        back_off, pre_grasp = _choose_approach(world, back_offs, pre_grasps, tail)
        yield back_off
        yield pre_grasp
        yield from tail

    def success(self, world: World) -> bool:
        block, _ = world.body_pose("block")
        return self.cabinet.interior_contains(self.drawer, block) and not world.is_grasping("block")


def _choose_approach(world: World, back_offs: list[Waypoint], pre_grasps: list[Waypoint],
                     tail: list[Waypoint]) -> tuple[Waypoint, Waypoint]:
    """The first (back-off, pre-grasp) pair after which every motion of the demo is predicted to
    work; the preferred pair when none is.

    Why: after the handle the arm is folded near the base (elbow and wrist near their limits), and
    the executor's IK for the next targets descends from there, so it may land on a branch from
    which a later straight line (the block's lift, mostly) crosses the wrist singularity, or where
    the forearm hangs over the pulled-out drawer: ~2 % of scenes for any single fixed choice.

    Prediction mirrors the executor: a planned move goes to the IK solution that a descent seeded
    at the current joints finds (its first attempt, which needs no random restarts) and that goal
    must be collision-free; a straight move is ``cartesian_path``. The block is ignored for
    collisions once the fingers are around it. Only joint states are changed for the checks,
    inside save/restore, so the scene is left exactly as it was."""
    kin = _motion.kinematics()
    q_now, _ = world.arm_state()
    block_id = world.bodies["block"].body_id
    state = world.save_state()
    try:
        for back_off in back_offs:
            for pre in pre_grasps:
                try:
                    q = q_now
                    for wp in (back_off, pre):
                        q = kin.ik(wp.position, wp.quaternion, q, restarts=0)
                        if not world.config_is_free(q):
                            raise PlanningError("goal in collision")
                    for k, wp in enumerate(tail):
                        path = cartesian_path(kin, q, wp.position, wp.quaternion)
                        ignore = {block_id} if k < 3 else set()
                        if not all(world.config_is_free(c, ignore) for c in path[1:]):
                            raise PlanningError("line in collision")
                        q = path[-1]
                    return back_off, pre
                except (IKError, PlanningError):
                    continue
        return back_offs[0], pre_grasps[0]
    finally:
        world.restore_state(state)
        world.remove_state(state)
