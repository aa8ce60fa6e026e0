"""Joint-space motion planning (OMPL 2.x RRTConnect) and straight Cartesian motions.

Everything here is deterministic for given inputs and seed, and nothing depends on the wall
clock: the planner stops after an iteration budget and the path simplifier runs a fixed sequence
of count-bounded passes. (A ``maxTime`` anywhere would make demo generation depend on how busy
the machine is.)

OMPL keeps one process-wide seed generator, so planning from several threads at once is not
deterministic; use one process per worker.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from peract_data.sim.kinematics import IKError, PandaKinematics, quat_to_matrix, rotation_angle

__all__ = [
    "PlanningError",
    "plan_joint_path",
    "interpolate_joint_path",
    "cartesian_path",
]


class PlanningError(RuntimeError):
    """No valid motion was found (invalid start/goal, exhausted budget, IK failure or jump)."""


def _ompl_seed(seed: int) -> int:
    # OMPL silently ignores seed 0 (keeps its time-based seed) and takes 32 bits: map any int
    # to [1, 2**32 - 1].
    return int(seed) % (2**32 - 1) + 1


def _set_ompl_seed(seed: int) -> None:
    # Re-seeding after the first planning call makes OMPL log an *error* ("Changing seed now will
    # not lead to deterministic sampling"). It is wrong for our use: every RNG the call needs
    # (samplers, simplifier) is created after this point, from the freshly seeded generator.
    prev = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(_ompl_seed(seed))
    finally:
        ou.setLogLevel(prev)


def _state_to_array(state, dim: int) -> np.ndarray:
    return np.array([state[i] for i in range(dim)], dtype=np.float64)


def _array_to_state(space: ob.RealVectorStateSpace, values: np.ndarray):
    state = space.allocState()
    for i, v in enumerate(values):
        state[i] = float(v)
    return state


def _checked_query(q_start, q_goal, is_valid, lower, upper, resolution: float):
    """``(q_start, q_goal, lower, upper)`` as float64 vectors; ValueError for inconsistent shapes,
    bounds or resolution, PlanningError for a start or goal out of bounds or in collision."""
    lower = np.asarray(lower, np.float64).reshape(-1)
    upper = np.asarray(upper, np.float64).reshape(-1)
    q_start = np.asarray(q_start, np.float64).reshape(-1)
    q_goal = np.asarray(q_goal, np.float64).reshape(-1)
    dim = lower.shape[0]
    if not (upper.shape == (dim,) and q_start.shape == (dim,) and q_goal.shape == (dim,)):
        raise ValueError(f"shape mismatch: lower {lower.shape}, upper {upper.shape}, "
                         f"start {q_start.shape}, goal {q_goal.shape}")
    if not np.all(upper > lower):
        raise ValueError("every upper bound must exceed its lower bound")
    if not 0.0 < resolution <= 1.0:
        raise ValueError(f"resolution must be in (0, 1], got {resolution}")
    for name, q in (("start", q_start), ("goal", q_goal)):
        if np.any(q < lower) or np.any(q > upper):
            bad = np.flatnonzero((q < lower) | (q > upper)).tolist()
            raise PlanningError(f"{name} configuration is outside the joint limits (joints {bad}): {q.tolist()}")
        if not is_valid(q.copy()):
            raise PlanningError(f"{name} configuration is invalid (in collision): {np.round(q, 4).tolist()}")
    return q_start, q_goal, lower, upper


def _simplify(simplifier, path, rounds: int, errors: list[BaseException]) -> None:
    """Count-bounded shortcutting of ``path`` in place (``PathSimplifier.simplify(path, maxTime)`` is
    time-bound); each pass is bounded by the path's vertex count, and a pass that changes nothing ends it."""
    for _ in range(max(0, rounds)):
        changed = simplifier.reduceVertices(path)
        changed = simplifier.partialShortcutPath(path) or changed
        changed = simplifier.collapseCloseVertices(path) or changed
        if errors:
            raise errors[0]
        if not changed:
            break


def _guarded(is_valid, dim: int, errors: list[BaseException]):
    """OMPL's state validity checker around ``is_valid``. An exception escaping into OMPL's C++ would
    abort the process or be lost: it is parked in ``errors`` and the state reported invalid, so
    OMPL unwinds normally and the caller re-raises it once control is back."""

    def checker(state) -> bool:
        if errors:
            return False
        try:
            return bool(is_valid(_state_to_array(state, dim)))
        except BaseException as exc:  # noqa: BLE001 - re-raised by the caller
            errors.append(exc)
            return False
    return checker


def _space_information(lower: np.ndarray, upper: np.ndarray, checker, resolution: float):
    """``(state space, space information)`` of the joint box ``lower`` .. ``upper`` with ``checker``
    validating states every ``resolution`` (a fraction of the box's diagonal) along a motion."""
    dim = lower.shape[0]
    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for i in range(dim):
        bounds.setLow(i, float(lower[i]))
        bounds.setHigh(i, float(upper[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(checker)
    si.setStateValidityCheckingResolution(float(resolution))
    si.setup()
    return space, si


def plan_joint_path(
    q_start,
    q_goal,
    is_valid: Callable[[np.ndarray], bool],
    lower,
    upper,
    *,
    seed: int,
    max_iterations: int = 1000,
    resolution: float = 0.001,
    simplify_rounds: int = 3,
) -> list[np.ndarray]:
    """Collision-free joint-space path from ``q_start`` to ``q_goal`` (RRTConnect + shortcutting).

    ``is_valid(q)`` gets a (n,) float64 array and returns True when the configuration is free.
    ``lower`` / ``upper`` bound the joint space. ``resolution`` is OMPL's state validity checking
    resolution: the largest step between checked states along a motion, as a *fraction of the
    space's maximum extent* (the diagonal of the joint box). For the Panda's limits that diagonal
    is ~13 rad, so 0.001 checks every ~0.013 rad (L2); coarser than ~0.001 lets paths clip thin
    obstacles. ``max_iterations`` bounds the number of termination-condition evaluations,
    i.e. RRTConnect loop iterations (each extends one tree towards a random sample and tries to
    connect the other tree to it); a failing query runs the whole budget. ``simplify_rounds``
    bounds the shortcutting passes.

    If the straight segment start→goal is valid at the same resolution it is returned directly
    (two waypoints). Otherwise the returned waypoints start at ``q_start``, end at ``q_goal``, and
    every segment between them passed the same discretised check. Same inputs and ``seed`` →
    identical path.

    Raises ``PlanningError`` when the start or goal is invalid or out of bounds, or when no path
    is found within ``max_iterations``.
    """
    q_start, q_goal, lower, upper = _checked_query(q_start, q_goal, is_valid, lower, upper, resolution)
    dim = lower.shape[0]
    prev_level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_WARN)
    try:
        _set_ompl_seed(seed)
        errors: list[BaseException] = []
        checker = _guarded(is_valid, dim, errors)  # held here while OMPL calls it
        space, si = _space_information(lower, upper, checker, resolution)
        start = _array_to_state(space, q_start)
        goal = _array_to_state(space, q_goal)

        # Fast path: the same discretised motion check OMPL itself applies to every edge.
        straight = si.checkMotion(start, goal)
        if errors:
            raise errors[0]
        if straight:
            return [q_start.copy(), q_goal.copy()]

        pdef = ob.ProblemDefinition(si)
        pdef.setStartAndGoalStates(start, goal)
        planner = og.RRTConnect(si)
        planner.setProblemDefinition(pdef)
        planner.setup()

        iterations = [0]

        def out_of_budget() -> bool:
            iterations[0] += 1
            return iterations[0] > max_iterations or bool(errors)

        # The one-argument constructor evaluates the callable synchronously; the (fn, period)
        # variant polls it from a timer thread, which would reintroduce timing dependence.
        status = planner.solve(ob.PlannerTerminationCondition(out_of_budget))
        if errors:
            raise errors[0]
        if not pdef.hasExactSolution():
            raise PlanningError(
                f"RRTConnect found no path within {max_iterations} iterations "
                f"(status: {status.asString() if hasattr(status, 'asString') else status})")
        path = pdef.getSolutionPath()

        _simplify(og.PathSimplifier(si), path, simplify_rounds, errors)
        waypoints = [_state_to_array(path.getState(i), dim) for i in range(path.getStateCount())]
    finally:
        ou.setLogLevel(prev_level)

    # The simplifier keeps the end points, but pin them exactly so callers can compare with ==.
    waypoints[0] = q_start.copy()
    waypoints[-1] = q_goal.copy()
    return waypoints


def interpolate_joint_path(path: Sequence[np.ndarray], max_step: float) -> list[np.ndarray]:
    """Densify ``path`` so consecutive configurations differ by at most ``max_step`` in every joint.

    Linear in joint space, keeping every original waypoint (the segments are what the planner
    validated). The first and last configurations are the path's own.
    """
    if max_step <= 0:
        raise ValueError(f"max_step must be positive, got {max_step}")
    pts = [np.asarray(q, np.float64).reshape(-1) for q in path]
    if not pts:
        return []
    out = [pts[0].copy()]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, math.ceil(float(np.max(np.abs(b - a))) / max_step - 1e-12))
        for k in range(1, n + 1):
            out.append(a + (b - a) * (k / n))
        out[-1] = b.copy()
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Shortest-arc spherical interpolation between unit xyzw quaternions."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # q and -q are the same rotation: take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    s = math.sin(theta)
    return (math.sin((1.0 - t) * theta) * q0 + math.sin(t * theta) * q1) / s


def cartesian_path(
    kin: PandaKinematics,
    q_start,
    pos_goal,
    quat_goal,
    *,
    step: float = 0.01,
    rot_step: float = 0.05,
    max_joint_step: float = 0.3,
    pos_tol: float = 1e-3,
    rot_tol: float = 1e-2,
) -> list[np.ndarray]:
    """Joint configurations that move the grasp target along a straight line (collisions ignored).

    The tool position is interpolated linearly and its orientation by slerp, from FK(``q_start``)
    to the goal, in ``ceil(max(distance / step, angle / rot_step))`` equal steps (``step`` m,
    ``rot_step`` rad). Each step is solved by IK seeded with the previous solution and *no random
    restarts*: a restart would land on another IK branch, which is not a straight-line motion.
    The result starts with ``q_start`` and ends at a configuration that reaches the goal.

    Raises ``PlanningError`` when a step has no IK solution near the previous one, or when some
    joint moves more than ``max_joint_step`` rad between consecutive steps (a wrist flip or
    singularity crossing, which would sweep the arm far off the line during execution).
    """
    q_start = np.clip(np.asarray(q_start, np.float64).reshape(7), kin.lower, kin.upper)
    p0, quat0 = kin.fk(q_start)
    p1 = np.asarray(pos_goal, np.float64).reshape(3)
    quat1 = np.asarray(quat_goal, np.float64).reshape(4)
    quat1 = quat1 / np.linalg.norm(quat1)
    dist = float(np.linalg.norm(p1 - p0))
    angle = rotation_angle(quat_to_matrix(quat0), quat_to_matrix(quat1))
    n = max(1, math.ceil(max(dist / step, angle / rot_step) - 1e-9))

    path = [q_start.copy()]
    q_prev = q_start
    for k in range(1, n + 1):
        t = k / n
        pos = p1 if k == n else p0 + t * (p1 - p0)
        quat = quat1 if k == n else _slerp(quat0, quat1, t)
        try:
            q = kin.ik(pos, quat, q_prev, restarts=0, pos_tol=pos_tol, rot_tol=rot_tol)
        except IKError as exc:
            raise PlanningError(f"straight-line motion: no IK at step {k}/{n} (t={t:.3f}): {exc}") from exc
        jump = float(np.max(np.abs(q - q_prev)))
        if jump > max_joint_step:
            raise PlanningError(
                f"straight-line motion: joint {int(np.argmax(np.abs(q - q_prev)))} jumps {jump:.3f} rad "
                f"at step {k}/{n} (limit {max_joint_step} rad); the line crosses a singularity or limit")
        path.append(q)
        q_prev = q
    return path
