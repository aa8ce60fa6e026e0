"""put_money_in_safe: put the stack of money on the top, middle or bottom shelf of the safe
(3 variations).

Paper (Appendix A): 1 stack of money and 1 safe; "put the money away in the safe on the ___
shelf"; success when the stack of money is on the specified shelf inside the safe. Here the safe
(``assets/safe.py``) stands on the table off to one side, facing the robot, its door open; the
money, a 13 x 6.6 x 3 cm bundle of notes lying flat, starts on the table in front of it, its long
axis within 15 degrees of the safe's.

Grasp: the hand pitched 60 degrees down from horizontal (RLBench's waypoint grasps the money
tilted too, ~42 degrees from vertical), the fingers closing across the bundle's 6.6 cm width 3 cm
from its near end, so that most of the bundle sticks out ahead of the fingers and can go into a
compartment while the hand, trailing up and back, stays below the shelf above. A rotation about
the vertical keeps the bundle flat, so the hand turns to face the safe while carrying it. The
grasp is by friction alone; the bundle (50 g) hangs 3.5 cm ahead of the fingers.

Oracle (5 waypoints for the bottom shelf, 6 for the others; the paper's RLBench oracle averages
5 keyframes): pre-grasp (planned), grasp, [lift straight up,] in front of the named compartment
with the bundle's front edge outside the front plane (planned after a lift, else a straight line
from the grasp: the bottom shelf is only 4 cm up), straight in and release (the bundle's centre
``INSERT_DEPTH`` inside), straight back out. The in-front and inside poses come from where the
bundle really hangs in the hand. Among equivalent candidates (pre-grasp, lift height, distance in
front, the hand's half turn about its axis) the oracle takes the first after which the executor
is predicted to carry out every motion on the arm's usual IK branch with the bundle clear of the
safe (``_motion``), and checks the distance in front again once the arm is there.

Success: the bundle's centre is inside the named compartment (between its walls, floor and
ceiling, at least ``SUCCESS_MARGIN`` behind the front plane), it lies flat and the gripper does
not hold it. On another shelf, on the table or held, it fails.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import quat_from_axis_angle, quat_to_matrix
from peract_data.sim.kinematics import matrix_to_quat
from peract_data.sim.world import World
from peract_data.tasks import _motion
from peract_data.tasks.assets import safe as safe_asset
from peract_data.tasks.assets.safe import SHELVES, Safe, SafePose, floor_z
from peract_data.tasks.base import Task

MONEY_HALF = (0.065, 0.033, 0.015)
"""Half extents of the bundle: along its long axis, across it (between the fingers), thickness."""
MONEY_RGBA = (0.45, 0.62, 0.38, 1.0)
MONEY_MASS = 0.05
PITCH = np.radians(60.0)
"""The hand's approach, down from horizontal, for the whole demo."""
GRASP_BACK = 0.035
"""The tool point is this far behind the bundle's centre (3 cm from its near end)."""
GRASP_RAISE = 0.006
"""...and this far above it (2.1 cm above the table): the fingertips' back edges, lowest with the
hand pitched, stay clear of the table."""
PRE_GRASPS = ((0.08, False), (0.11, False), (0.06, False), (0.08, True), (0.12, True))
"""Pre-grasp candidates, preferred first: (distance, vertical) back along the approach axis from
the grasp, or straight above it (each leads the arm's IK to a different configuration)."""
# Where the bundle starts, in the safe's frame (x into the safe, front plane at x = -0.10): its
# centre 10-12.5 cm in front of the front plane (its far end 3.5-6 cm out), up to 8 cm to either
# side of the safe's axis, its long axis within 15 degrees of the safe's.
MONEY_FRONT_GAP = (0.10, 0.125)
MONEY_SIDE = (-0.08, 0.08)
MONEY_YAW = np.radians(15.0)
MIN_REACH = 0.52
"""The grasp point at least this far from the robot base: nearer, the pitched grasp at table
height has no IK solution on the arm's usual branch (joint 6 at its limit)."""
LIFT_HEIGHTS = (0.10, 0.13, 0.07, 0.30, 0.40)
"""Candidate heights of the tool after the straight lift (middle and top shelf), preferred first:
low ones, before the shoulder passes the vertical (see ``_choose``), then high ones, past it."""
INSERT_DEPTH = 0.065
"""The bundle's centre ends this far behind the front plane (the tool point 3 cm, the bundle's
near end flush with the front)."""
INSERT_STARTS = (0.025, 0.06, 0.10)
"""Candidates, preferred first: before going in, the bundle's front edge this far in front of the
front plane."""
MIN_GRASP_MOTION = 0.15
"""rad: the least motion from the grasp straight to the front of the bottom compartment (the
gripper's 0.3 s closing already counts towards the keyframe heuristic's 0.4 s)."""
MAX_UPPER_ARM_ROLL = 1.3
"""rad: joint 3 (the upper arm's roll) stays within this of 0 on every predicted configuration;
past it the arm is on the mirrored branch (joints 1 and 3 turned by ~2.4 rad, joint 2 pitched
back), which runs into joint limits near the safe."""
MAX_CARRY_MOTION = 1.5
"""rad: the move from the lift to the front of the safe may swing no joint further than this (a
longer one is a change of IK branch, whose fast swing can turn the bundle in the fingers)."""
RELEASE_GAP = 0.006
"""The bundle's bottom above the shelf when the fingers open."""
RETREAT = 0.13
SUCCESS_MARGIN = 0.02
FLAT_TOLERANCE = np.radians(15.0)


def pitched_quat(yaw: float, pitch: float = PITCH, flip: bool = False) -> np.ndarray:
    """Tool orientation with the approach (hand z) pointing along ``yaw`` and ``pitch`` down
    from the horizontal, the fingers closing across (horizontally). At 90 degrees it equals
    ``top_down_quat(yaw)``. ``flip``: the same grasp with the hand turned half a turn about its
    approach axis (the two fingers swap sides; the wrist's last joint is pi further on)."""
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    lateral = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    a = np.cos(pitch) * u - np.sin(pitch) * np.array([0.0, 0.0, 1.0])
    y = lateral if flip else -lateral
    return matrix_to_quat(np.column_stack([np.cross(y, a), y, a]))


class PutMoneyInSafe(Task):
    name = "put_money_in_safe"
    template = "put the money away in the safe on the ___ shelf"
    variation_words = SHELVES
    paper_success_10_demos = 16
    paper_keyframes = 5.0

    @property
    def shelf(self) -> str:
        return SHELVES[self.variation]

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        self.safe = Safe(world, SafePose.sample(rng))

        def draw_money() -> tuple[np.ndarray, float]:  # (centre, yaw)
            local = np.array([safe_asset.FRONT_X - rng.uniform(*MONEY_FRONT_GAP),
                              rng.uniform(*MONEY_SIDE), MONEY_HALF[2] + 0.001])
            yaw = self.safe.pose.yaw + rng.uniform(-MONEY_YAW, MONEY_YAW)
            return self.safe.to_world(local), yaw

        def reachable(money: tuple[np.ndarray, float]) -> bool:
            centre, yaw = money
            return bool(np.linalg.norm(centre[:2] - GRASP_BACK * np.array([np.cos(yaw), np.sin(yaw)])) >= MIN_REACH)

        centre, yaw = _motion.first_accepted(draw_money, reachable)
        world.add_box("money", list(MONEY_HALF), centre, quat_from_axis_angle([0, 0, 1], yaw),
                      rgba=MONEY_RGBA, mass=MONEY_MASS)

    def oracle(self, world: World) -> Iterator[Waypoint]:
        pos, quat = world.body_pose("money")
        axis = quat_to_matrix(quat)[:, 0]
        # The long axis, pointed away from the robot base: the hand grasps the near end.
        if np.dot(axis[:2], pos[:2]) < 0:
            axis = -axis
        yaw = float(np.arctan2(axis[1], axis[0]))
        grasp_at = pos + np.array([-GRASP_BACK * axis[0], -GRASP_BACK * axis[1], GRASP_RAISE])
        pre_grasp, grasp, lift, start, flip = self._choose(world, yaw, grasp_at)
        yield pre_grasp
        yield grasp
        if lift is not None:
            yield lift
        # Where the bundle really hangs in the hand now; the in-front distance checked again from
        # where the arm really is.
        held = _motion.in_tool_frame(world, "money")
        planned = lift is not None
        starts = [start] + [s for s in INSERT_STARTS if s != start]
        least = _motion.MIN_FREE_MOTION if planned else MIN_GRASP_MOTION
        yield from _motion.first_workable(
            world, [self._insertion(held, s, planned=planned, flip=flip) for s in starts],
            carried=(world.bodies["money"].body_id, held),
            accept=lambda q, qs: _motion.joint_motion(q, qs[0]) >= least)

    def _insertion(self, held: np.ndarray, start: float, planned: bool, flip: bool) -> list[Waypoint]:
        """In front of the compartment (planned from a lift, else a straight line), straight in
        and release, straight back out, for the bundle held at ``held`` (its pose in the tool
        frame), its front edge ``start`` in front of the front plane before going in."""
        safe = self.safe
        q_insert = pitched_quat(safe.pose.yaw, flip=flip)
        rot = quat_to_matrix(q_insert)
        centre_z = floor_z(self.shelf) + MONEY_HALF[2] + RELEASE_GAP
        target = safe.to_world([safe_asset.FRONT_X + INSERT_DEPTH, 0.0, centre_z])
        inside = target - rot @ held[:3, 3]
        # The bundle's extent ahead of its centre along the safe's axis, as it will be held.
        ahead = float(np.sum(np.abs((rot @ held[:3, :3]).T @ safe.inward) * np.array(MONEY_HALF)))
        travel = INSERT_DEPTH + ahead + start
        return [
            Waypoint(inside - travel * safe.inward, q_insert, gripper_open=False, ignore_collisions=not planned),
            Waypoint(inside, q_insert, gripper_open=True, ignore_collisions=True),
            Waypoint(inside - RETREAT * safe.inward + np.array([0, 0, 0.01]), q_insert, gripper_open=True,
                     ignore_collisions=True),
        ]

    def _choose(self, world: World, yaw: float,
                grasp_at: np.ndarray) -> tuple[Waypoint, Waypoint, Waypoint | None, float, bool]:
        """(pre-grasp, grasp, lift or None, insertion start, flip): the first candidates after
        which every motion is predicted to work on the arm's usual IK branch, the bundle clearing
        the safe, and the move to the front of the safe is long enough for a keyframe of its own
        but no swing to another branch; the preferred ones when none is (see ``_motion``).

        The bottom compartment is entered straight from the grasp (its floor is 4 cm up); for the
        others the bundle is first lifted straight up, preferably only as far as the shoulder
        stays pitched forward (joint 2 > 0): where the upper arm passes the vertical, joints 1
        and 3 line up and a straight line may swing them round."""
        lifted = self.shelf != "bottom"
        money_id = world.bodies["money"].body_id
        q_now, _ = world.arm_state()
        first = None
        for flip in (False, True):
            q_grasp = pitched_quat(yaw, flip=flip)
            grasp = Waypoint(grasp_at, q_grasp, gripper_open=False, ignore_collisions=True)
            # The bundle in the tool frame as it will be grasped.
            held = _motion.in_tool_frame(world, "money", grasp_at, q_grasp)
            approach = quat_to_matrix(q_grasp)[:, 2]
            pre_grasps = [Waypoint(grasp_at + (np.array([0.0, 0.0, d]) if up else -d * approach), q_grasp,
                                   gripper_open=True, ignore_collisions=False) for d, up in PRE_GRASPS]
            lifts = [Waypoint(np.array([grasp_at[0], grasp_at[1], z]), q_grasp, gripper_open=False,
                              ignore_collisions=True) for z in LIFT_HEIGHTS] if lifted else [None]
            first = first or (pre_grasps[0], grasp, lifts[0], INSERT_STARTS[0], flip)
            for start in INSERT_STARTS:
                tail = self._insertion(held, start, planned=lifted, flip=flip)
                for lift in lifts:
                    for pre in pre_grasps:
                        wps = [pre, grasp] + ([lift] if lifted else []) + tail
                        n = len(wps)
                        try:
                            qs = _motion.predict(world, wps, q_now, ignore=[set()] + [{money_id}] * (n - 1),
                                                 carried=[None, None] + [(money_id, held)] * (n - 3) + [None])
                        except _motion.Unworkable:
                            continue
                        if max(abs(q[2]) for q in qs) > MAX_UPPER_ARM_ROLL:
                            continue
                        k = n - 3  # the move to the front of the safe
                        least = _motion.MIN_FREE_MOTION if lifted else MIN_GRASP_MOTION
                        if least <= _motion.joint_motion(qs[k - 1], qs[k]) <= MAX_CARRY_MOTION:
                            return pre, grasp, lift, start, flip
        return first

    def success(self, world: World) -> bool:
        if world.is_grasping("money"):
            return False
        pos, quat = world.body_pose("money")
        up = quat_to_matrix(quat)[:, 2]
        if abs(up[2]) < np.cos(FLAT_TOLERANCE):
            return False
        return self.safe.compartment_contains(self.shelf, pos, front_margin=SUCCESS_MARGIN)

