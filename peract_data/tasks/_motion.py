"""What the task oracles share (not a task module: the leading underscore keeps it out of
discovery): one kinematics model per process, the gripper's half-turn symmetry, the least joint
motion that makes a keyframe, the retreat after a release, rejection-sampled layouts, and the
prediction of how the executor will carry out a list of waypoints, for oracles that choose among
candidate waypoints (put_money_in_safe, place_wine_at_rack_location, put_groceries_in_cupboard).

Why predict: which IK branch the arm ends up on depends on where it comes from, and from some branches a
later straight line crosses a singularity, runs into a joint limit, or swings a link into the
scenery. An oracle that predicts the executor can pick, among equivalent choices (a higher lift,
a longer pre-grasp), one after which every motion of the demo works.

The prediction mirrors ``MotionExecutor``: a planned move goes to the IK solution that a descent
seeded at the current joints finds (its first attempt, which needs no random restarts), and the
straight joint-space path there must be collision-free, so that the planner returns it as it is
rather than a detour (whose fast swings can shake a held object loose); a straight move is ``cartesian_path`` from the current joints and
every configuration on it must be collision-free (bodies in ``ignore`` excepted). An object held
in the hand can be carried along and must then clear the scenery too. Only joint states (and the
carried object's pose) change during the checks, inside save/restore, so the scene is left
exactly as it was.
"""
from __future__ import annotations

import itertools
from typing import Callable, Sequence, TypeVar

import numpy as np
import pybullet as p

from peract_data.demos import Waypoint
from peract_data.geometry import quat_to_matrix
from peract_data.sim.kinematics import IKError, PandaKinematics, matrix_to_quat
from peract_data.sim.planning import PlanningError, cartesian_path
from peract_data.sim.world import World

LINE_MAX_JOINT_STEP = 0.2
"""rad: predicted straight lines must not jump more than this per 1 cm step (the executor allows
0.3): a margin, since the arm starts each line from slightly off its predicted configuration."""
LIMIT_MARGIN = 0.02
"""rad: predicted configurations keep this far from every joint limit, for the same reason."""
SEGMENT_STEP = 0.02
"""rad: spacing of the configurations checked along a planned move's straight joint-space path."""
CARRY_MARGIN = 0.005
"""m: how far a carried object must stay from the scenery along a predicted motion."""
MIN_FREE_MOTION = 0.5
"""rad: the least largest-joint motion of a move that must give its own keyframe (1 rad/s joint
speed: 0.5 s, more than the heuristic's 4-frame refractory window)."""
RETREAT_RISES = (0.10, 0.15, 0.20, 0.25)
"""m: how far the hand may rise straight up after a release, tried in turn (``retreat_height``)."""
PRE_GRASP_ABOVE = 0.10
"""m: the tool above a top-down grasp before the straight descent to it."""
POINT_TRIES = 200
"""Draws of one object's position before a layout counts as jammed (``sample_points``)."""
LAYOUT_ATTEMPTS = 50
"""Layouts drawn before a scene counts as impossible (``sample_layout``)."""

_KIN: PandaKinematics | None = None
T = TypeVar("T")


def kinematics() -> PandaKinematics:
    """The arm's kinematics, shared by every oracle of the process."""
    global _KIN
    if _KIN is None:  # built once per process (parses the URDF)
        _KIN = PandaKinematics()
    return _KIN


# ---- orientation -------------------------------------------------------------------------------
def half_turn_yaw(yaw: float) -> float:
    """``yaw`` modulo a half turn, in [-pi/2, pi/2): the parallel-jaw gripper is the same under a
    half turn about its axis, and the yaw nearest 0 spares the wrist."""
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def quat_yaw(quat) -> float:
    """The yaw (about world z) of the x axis of orientation ``quat``."""
    m = quat_to_matrix(quat)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def wrist_estimate(yaw: float, xy) -> float:
    """Joint 7 of a top-down tool pose at ``yaw`` over ``xy`` (measured: 0.79 - yaw + the azimuth)."""
    return 0.79 - yaw + float(np.arctan2(xy[1], xy[0]))


# ---- keyframe-length moves -------------------------------------------------------------------
def ik_chain(q_seed: np.ndarray, *poses) -> list[np.ndarray] | None:
    """The executor's IK (first attempt, no restarts) of each (position, quaternion) of ``poses``
    in turn, each seeded at the one before (the first at ``q_seed``); None where one has none."""
    q, out = q_seed, []
    for position, quat in poses:
        try:
            q = kinematics().ik(position, quat, q, restarts=0)
        except IKError:
            return None
        out.append(q)
    return out


def retreat_height(world: World, place: np.ndarray, quat: np.ndarray, next_pose,
                   rises: Sequence[float] = RETREAT_RISES) -> float:
    """How far to rise straight up from ``place`` after a release: the first of ``rises`` after
    which the free move to ``next_pose`` (position, quaternion; None at the end of the demo) is
    long enough for a keyframe of its own (``MIN_FREE_MOTION``, estimated by IK from where the
    arm is), the last when none is."""
    if next_pose is None:
        return rises[0]
    q_now, _ = world.arm_state()
    for rise in rises:
        qs = ik_chain(q_now, (place + [0, 0, rise], quat), next_pose)
        if qs is not None and joint_motion(qs[1], qs[0]) >= MIN_FREE_MOTION:
            return rise
    return rises[-1]


# ---- layouts ---------------------------------------------------------------------------------
def uniform_xy(rng: np.random.Generator, region) -> Callable[[], np.ndarray]:
    """A draw of a point uniformly in ``region`` ((x0, x1), (y0, y1)), x drawn first."""
    (x0, x1), (y0, y1) = region
    return lambda: np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])


def sample_points(count: int, draw: Callable[[], np.ndarray], accept, tries: int | None = POINT_TRIES
                  ) -> list[np.ndarray] | None:
    """``count`` points placed one by one, each ``draw()`` again until ``accept(xy, placed)``
    holds (at most ``tries`` times; no limit when None); None when one cannot be placed."""
    placed: list[np.ndarray] = []
    for _ in range(count):
        for _ in (itertools.count() if tries is None else range(tries)):
            xy = draw()
            if accept(xy, placed):
                placed.append(xy)
                break
        else:
            return None
    return placed


def first_accepted(draw: Callable[[], T], accept: Callable[[T], bool], tries: int = 100) -> T:
    """The first of up to ``tries`` draws that ``accept`` holds for; the last draw when none does."""
    for _ in range(tries):
        value = draw()
        if accept(value):
            break
    return value


def sample_layout(task: str, attempt: Callable[[], T | None], attempts: int = LAYOUT_ATTEMPTS) -> T:
    """The first layout that ``attempt()`` draws (None: rejected, draw again), at most ``attempts``
    times: rejection sampling, deterministic given the rng that ``attempt`` draws from."""
    for _ in range(attempts):
        layout = attempt()
        if layout is not None:
            return layout
    raise RuntimeError(f"{task}: no layout found in {attempts} attempts")


def beside_the_robot(rng: np.random.Generator, distances, bearings, yaw_noise: float
                     ) -> tuple[float, np.ndarray, float]:
    """(side, position, yaw) of a body off to the robot's left or right (``side`` +1 or -1, drawn
    first): a distance in ``distances`` from the base at a bearing in ``bearings`` from straight
    ahead, turned to that bearing give or take ``yaw_noise``."""
    side = 1.0 if rng.random() < 0.5 else -1.0
    r = rng.uniform(*distances)
    bearing = side * rng.uniform(*bearings)
    yaw = float(bearing + rng.uniform(-yaw_noise, yaw_noise))
    return side, np.array([r * np.cos(bearing), r * np.sin(bearing), 0.0]), yaw


def segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from ``point`` to the segment from ``a`` to ``b``."""
    ab = b - a
    t = float(np.clip(np.dot(point - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + t * ab)))


class Unworkable(RuntimeError):
    """A predicted motion fails (no IK on the branch, a jump, or a collision)."""


def _pose_matrix(pos, quat) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quat)
    m[:3, 3] = pos
    return m


def origin_in_tool_frame(world: World, name: str) -> np.ndarray:
    """Where body ``name``'s origin is in the tool frame now: where it hangs in the hand."""
    tool_p, tool_q = world.tool_pose()
    held, _ = world.body_pose(name)
    return quat_to_matrix(tool_q).T @ (held - tool_p)


def in_tool_frame(world: World, name: str, tool_pos=None, tool_quat=None) -> np.ndarray:
    """(4, 4) pose of body ``name`` in the tool frame (the tool where it is now, unless given)."""
    if tool_pos is None:
        tool_pos, tool_quat = world.tool_pose()
    return np.linalg.inv(_pose_matrix(tool_pos, tool_quat)) @ _pose_matrix(*world.body_pose(name))


def _near_carried(world: World, body: int, held: np.ndarray, q: np.ndarray) -> set[int]:
    """Put ``body`` where it is when held at ``held`` (its pose in the tool frame) with the arm at
    ``q``, and return the other bodies (the robot excepted) within ``CARRY_MARGIN`` of it."""
    pos, quat = kinematics().fk(q)
    m = _pose_matrix(pos, quat) @ held
    p.resetBasePositionAndOrientation(body, m[:3, 3].tolist(), matrix_to_quat(m[:3, :3]).tolist(),
                                      physicsClientId=world.client)
    return {info.body_id for info in world.bodies.values() if info.body_id not in (body, world.robot)
            and p.getClosestPoints(body, info.body_id, distance=CARRY_MARGIN, physicsClientId=world.client)}


def predict(world: World, waypoints: list[Waypoint], q_start: np.ndarray,
            ignore: list[set[int]] | None = None,
            carried: list[tuple[int, np.ndarray] | None] | None = None) -> list[np.ndarray]:
    """The joint configuration the arm reaches at each waypoint, starting from ``q_start``.

    ``ignore[k]``: body ids not treated as obstacles for waypoint k (a held object, say);
    ``carried[k]``: (body id, its pose in the tool frame) of an object held during the motion to
    waypoint k, which must then clear the scenery too (bodies it touches where that motion starts
    excepted). For a planned move that is checked along the straight joint-space segment, the
    path the planner returns when nothing is in its way. Raises ``Unworkable``. Call between
    motions only (it moves the arm with resetJointState, and a carried object, inside
    save/restore)."""
    kin = kinematics()
    state = world.save_state()
    try:
        q = np.asarray(q_start, np.float64)
        out = []
        for k, wp in enumerate(waypoints):
            skip = ignore[k] if ignore is not None else set()
            carry = carried[k] if carried is not None else None
            try:
                if wp.ignore_collisions:
                    path = cartesian_path(kin, q, wp.position, wp.quaternion, max_joint_step=LINE_MAX_JOINT_STEP)
                    if not all(world.config_is_free(c, skip) for c in path[1:]):
                        raise Unworkable(f"waypoint {k}: the line collides")
                    swept = path
                else:
                    path = [kin.ik(wp.position, wp.quaternion, q, restarts=0)]
                    n = max(1, int(np.ceil(joint_motion(q, path[0]) / SEGMENT_STEP)))
                    swept = [q + (path[0] - q) * (i / n) for i in range(n + 1)]
                    if not all(world.config_is_free(c, skip) for c in swept[1:]):
                        raise Unworkable(f"waypoint {k}: the straight joint-space path collides (the planner "
                                         "would take a detour)")
                if carry is not None:
                    body, held = carry
                    touching = _near_carried(world, body, held, swept[0])  # e.g. the table it is lifted off
                    if any(_near_carried(world, body, held, c) - touching - skip for c in swept[1:]):
                        raise Unworkable(f"waypoint {k}: the carried object collides")
                lo, hi = kin.lower + LIMIT_MARGIN, kin.upper - LIMIT_MARGIN
                if any(np.any(c < lo) or np.any(c > hi) for c in path[1:]):
                    raise Unworkable(f"waypoint {k}: within {LIMIT_MARGIN} rad of a joint limit")
                q = path[-1]
            except (IKError, PlanningError) as e:
                raise Unworkable(f"waypoint {k}: {e}") from e
            out.append(q)
        return out
    finally:
        world.restore_state(state)
        world.remove_state(state)


def joint_motion(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def first_workable(world: World, plans: list[list[Waypoint]], accept,
                   carried: tuple[int, np.ndarray] | None = None, carried_until: int | None = None) -> list[Waypoint]:
    """The first of ``plans`` (alternative remaining waypoint lists, preferred first) after which
    every motion is predicted to work from where the arm is now and ``accept(q_now, qs)`` holds
    for the predicted configurations; the first plan when none is.

    ``carried`` (body id, pose in the tool frame) is held for the first ``carried_until`` moves
    (all but the last when None) and must clear the scenery there; it is no obstacle anywhere.
    Re-planning from the arm at rest like this corrects a choice made before the motions that
    led here, which the arm tracks only approximately: the goal of a planned next move is then
    exactly what the executor's IK will find (the same seeded descent)."""
    q_now, _ = world.arm_state()
    for plan in plans:
        n = len(plan)
        until = n - 1 if carried_until is None else carried_until
        ignore = {carried[0]} if carried is not None else set()
        try:
            qs = predict(world, plan, q_now, ignore=[ignore] * n,
                         carried=[carried if k < until else None for k in range(n)])
        except Unworkable:
            continue
        if accept(q_now, qs):
            return plan
    return plans[0]
