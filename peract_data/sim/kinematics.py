"""Forward and inverse kinematics of the Franka Panda with Pinocchio.

The model is PyBullet's own ``franka_panda/panda.urdf`` so that Pinocchio and the simulator agree
on every joint offset. The tool frame is ``panda_grasptarget`` (the point between the fingers,
PyBullet link 11). The robot base sits at the world origin with identity orientation, so the base
frame *is* the world frame.

Only the 7 arm joints appear in the API. The Pinocchio model also has the two finger joints
(``nq == 9``; Pinocchio 4.1 does not fold the URDF ``<mimic>`` into one coordinate), but the
grasp-target frame hangs off ``panda_hand``, which is a fixed child of joint 7, so the finger values
do not move it; they are held at 0.04 (open).

Quaternions are xyzw (PyBullet's order) throughout.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from peract_data.sim.urdf import panda_urdf_path

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
TOOL_FRAME = "panda_grasptarget"
FINGER_HOLD = 0.04  # metres; irrelevant to the tool frame, any value in [0, 0.04] would do


def joint_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-joint difference |a - b| (rad).

    The infinity norm is what matters for execution and for spotting wrist flips: a single joint
    that swings 3 rad is a jump even when the other six stay put.
    """
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Geodesic angle (rad) between two rotation matrices."""
    # Clipped acos of the trace is inaccurate near 0; log3 is exact there.
    return float(np.linalg.norm(pin.log3(np.asarray(r_a).T @ np.asarray(r_b))))


def quat_to_matrix(quat_xyzw) -> np.ndarray:
    """(3, 3) rotation of an xyzw quaternion (normalised first)."""
    q = np.asarray(quat_xyzw, np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q} has no direction")
    x, y, z, w = q / n
    return pin.Quaternion(w, x, y, z).toRotationMatrix()


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """xyzw quaternion (unit, sign as Eigen returns it) of a rotation matrix."""
    return np.asarray(pin.Quaternion(np.asarray(rot, np.float64)).coeffs(), np.float64).copy()


class IKError(RuntimeError):
    """No joint configuration within tolerance was found; the message carries the best errors."""

    def __init__(self, message: str, pos_err: float = float("nan"), rot_err: float = float("nan")):
        super().__init__(message)
        self.pos_err = pos_err
        self.rot_err = rot_err


class PandaKinematics:
    """Panda FK/IK on the grasp-target frame, exposing the 7 arm joints only.

    ``lower`` / ``upper`` are the URDF limits of panda_joint1..7 (rad). Not thread safe: each
    instance owns one ``pin.Data`` workspace; make one instance per thread or process.
    """

    def __init__(self, urdf_path: str | None = None):
        self.urdf_path = urdf_path or panda_urdf_path()
        self.model = pin.buildModelFromUrdf(self.urdf_path)
        self.data = self.model.createData()
        if not self.model.existFrame(TOOL_FRAME):
            raise ValueError(f"{self.urdf_path} has no frame {TOOL_FRAME!r}")
        self.tool_frame_id = self.model.getFrameId(TOOL_FRAME)
        # Map the 7 arm joints to their q / v indices rather than assuming they come first.
        self._q_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINTS])
        self._v_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_v for n in ARM_JOINTS])
        self.lower = np.asarray(self.model.lowerPositionLimit, np.float64)[self._q_idx].copy()
        self.upper = np.asarray(self.model.upperPositionLimit, np.float64)[self._q_idx].copy()
        self._q_full = pin.neutral(self.model)
        for name in ("panda_finger_joint1", "panda_finger_joint2"):
            if self.model.existJointName(name):
                self._q_full[self.model.joints[self.model.getJointId(name)].idx_q] = FINGER_HOLD

    # -- forward kinematics -------------------------------------------------------------------

    def _full_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, np.float64).reshape(-1)
        if q.shape != (7,):
            raise ValueError(f"expected 7 arm joint values, got shape {q.shape}")
        full = self._q_full.copy()
        full[self._q_idx] = q
        return full

    def _tool_pose(self, full_q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, full_q)
        return self.data.oMf[self.tool_frame_id]

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grasp-target pose for arm joints ``q`` (7,): (position (3,) m, quaternion xyzw (4,))."""
        m = self._tool_pose(self._full_q(q))
        return np.array(m.translation, np.float64), matrix_to_quat(m.rotation)

    def fk_matrix(self, q: np.ndarray) -> np.ndarray:
        """Grasp-target pose as a (4, 4) homogeneous matrix."""
        return np.array(self._tool_pose(self._full_q(q)).homogeneous, np.float64)

    def pose_error(self, q: np.ndarray, pos, quat_xyzw) -> tuple[float, float]:
        """(position error m, rotation error rad) of FK(q) against a target pose."""
        m = self._tool_pose(self._full_q(q))
        pos_err = float(np.linalg.norm(m.translation - np.asarray(pos, np.float64)))
        return pos_err, rotation_angle(quat_to_matrix(quat_xyzw), m.rotation)

    # -- inverse kinematics -------------------------------------------------------------------

    def ik(
        self,
        pos,
        quat_xyzw,
        q_seed,
        *,
        rng: np.random.Generator | None = None,
        restarts: int = 20,
        pos_tol: float = 1e-3,
        rot_tol: float = 1e-2,
        max_iters: int = 150,
        damping: float = 1e-4,
    ) -> np.ndarray:
        """Arm joints (7,) that put the grasp target at ``pos`` / ``quat_xyzw``, within limits.

        Damped least squares on the SE(3) log error expressed in the tool (LOCAL) frame, with the
        joints clipped to their limits after every step. The first attempt starts at ``q_seed`` (so
        a nearby target yields a nearby solution, which is what continuous motions need); then up
        to ``restarts`` attempts from uniform random configurations drawn from ``rng`` (default
        ``np.random.default_rng(0)``, so the same inputs always give the same output). The first
        attempt within ``pos_tol`` (m) and ``rot_tol`` (rad) wins; it is re-checked by FK.

        Raises ``IKError`` (with the best errors reached) when no attempt succeeds, e.g. for an
        unreachable pose. Never returns a configuration outside tolerance.
        """
        target = pin.SE3(quat_to_matrix(quat_xyzw), np.asarray(pos, np.float64).reshape(3))
        seed = np.clip(np.asarray(q_seed, np.float64).reshape(-1), self.lower, self.upper)
        if seed.shape != (7,):
            raise ValueError(f"q_seed must have 7 values, got {np.shape(q_seed)}")
        if rng is None:
            rng = np.random.default_rng(0)
        best = (np.inf, np.inf)
        for attempt in range(restarts + 1):
            # Draw the restart lazily: a solve from the seed never consumes the caller's rng.
            q0 = seed if attempt == 0 else rng.uniform(self.lower, self.upper)
            q, pos_err, rot_err = self._dls(target, q0, pos_tol, rot_tol, max_iters, damping)
            if pos_err <= pos_tol and rot_err <= rot_tol:
                # Independent check through the public FK path: never trust the solver's own bookkeeping.
                pe, re = self.pose_error(q, pos, quat_xyzw)
                if pe <= pos_tol and re <= rot_tol and np.all(q >= self.lower) and np.all(q <= self.upper):
                    return q
            if (pos_err / pos_tol + rot_err / rot_tol) < (best[0] / pos_tol + best[1] / rot_tol):
                best = (pos_err, rot_err)
        raise IKError(
            f"IK failed after {restarts + 1} attempts: best position error {best[0] * 1000:.2f} mm "
            f"(tol {pos_tol * 1000:.2f} mm), rotation error {np.degrees(best[1]):.2f} deg "
            f"(tol {np.degrees(rot_tol):.2f} deg) for target pos={np.round(np.asarray(pos, float), 4).tolist()}",
            pos_err=best[0], rot_err=best[1],
        )

    def _dls(self, target: pin.SE3, q0: np.ndarray, pos_tol: float, rot_tol: float,
             max_iters: int, damping: float) -> tuple[np.ndarray, float, float]:
        """One damped-least-squares descent from ``q0``; returns (q, pos_err, rot_err)."""
        model, data, fid = self.model, self.data, self.tool_frame_id
        full = self._full_q(q0)
        qi, vi = self._q_idx, self._v_idx
        eye6 = np.eye(6)
        # Converge well past the tolerance: Newton steps are quadratic near the solution, so the
        # extra iteration is nearly free and leaves margin for the caller's own checks.
        pos_goal, rot_goal = 0.05 * pos_tol, 0.05 * rot_tol
        pos_err = rot_err = np.inf
        prev_cost, stall = np.inf, 0
        for _ in range(max_iters):
            pin.framesForwardKinematics(model, data, full)
            cur = data.oMf[fid]
            d_m = target.actInv(cur)  # current pose seen from the target
            pos_err = float(np.linalg.norm(cur.translation - target.translation))
            rot_err = float(np.linalg.norm(pin.log3(d_m.rotation)))
            if pos_err <= pos_goal and rot_err <= rot_goal:
                break
            cost = pos_err / pos_tol + rot_err / rot_tol
            # A descent stuck against a joint limit or in a local minimum wastes the budget that
            # a fresh restart could use; give up after a run of iterations with no real progress.
            if cost > 0.99 * prev_cost:
                stall += 1
                if stall >= 12:
                    break
            else:
                stall = 0
            prev_cost = min(prev_cost, cost)
            err = pin.log6(d_m).vector
            jac = pin.computeFrameJacobian(model, data, full, fid, pin.LOCAL)[:, vi]
            jac = pin.Jlog6(d_m) @ jac
            dq = -jac.T @ np.linalg.solve(jac @ jac.T + damping * eye6, err)
            # Cap the step: far from the target the linearisation is poor and a huge step would
            # just slam the joints into their limits.
            n = np.max(np.abs(dq))
            if n > 0.5:
                dq *= 0.5 / n
            full[qi] = np.clip(full[qi] + dq, self.lower, self.upper)
        else:
            pin.framesForwardKinematics(model, data, full)
            cur = data.oMf[fid]
            pos_err = float(np.linalg.norm(cur.translation - target.translation))
            rot_err = rotation_angle(target.rotation, cur.rotation)
        return full[qi].copy(), pos_err, rot_err
