"""The PyBullet world: a table, the Franka Panda with a real parallel gripper, and task objects.

One DIRECT client per ``World``; one world per process (PyBullet's renderer is process-global).

Physics settings (documented in docs/tasks.md): fixed time step ``SimConfig.time_step`` (1/240 s),
``SimConfig.solver_iterations`` solver iterations, ``deterministicOverlappingPairs=1`` so that a
saved and restored state replays bit for bit. The world frame is the robot base frame: the Panda's
base sits at the origin on the table top (z = 0), facing +x.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pybullet_data

from peract_data.scene import LEGACY_ROBOT_VISUAL_MESHES, ROBOT_VISUAL_MESHES
from peract_data.sim.urdf import low_poly_panda_urdf, panda_urdf_path

ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
TOOL_LINK = 11  # panda_grasptarget: the point between the fingertips' pads
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_OPEN = 0.04
# A ready pose with the gripper pointing down above the table.
HOME_JOINTS = (0.0, -0.35, 0.0, -2.3, 0.0, 1.95, 0.785)


@dataclass
class SimConfig:
    """Physics, control and recording settings shared by demos and evaluation."""

    time_step: float = 1.0 / 240.0
    """Physics step, seconds."""
    solver_iterations: int = 100
    """Constraint-solver iterations per step (grasps slip with fewer)."""
    record_every: int = 24
    """Physics steps between recorded frames: 24 -> 10 Hz. Rendering dominates cost, so render only here."""
    image_size: int = 128
    """Side of every camera image, pixels."""
    max_joint_speed: float = 1.0
    """Joint-space speed of executed paths, rad/s (the slowest joint moves proportionally slower)."""
    finger_force: float = 20.0
    """Force per finger joint, N (the Panda hand's continuous force is 70 N for both)."""
    gripper_steps: int = 72
    """Physics steps allowed for opening or closing the gripper (0.3 s)."""
    settle_steps: int = 120
    """Budget of physics steps to come to rest after a path, before giving up waiting."""
    grasp_assist: bool = False
    """Weld a grasped object to the hand with a fixed constraint. Off: grasps hold by friction alone."""
    lateral_friction: float = 1.0
    """Friction of the fingers and of task objects unless a task says otherwise."""
    robot_visual_meshes: str = "collision"
    """What the cameras see of the Panda: ``"collision"`` draws its low-poly collision meshes
    (faster rendering, which dominates generation), ``"visual"`` the detailed meshes of
    ``pybullet_data``. Physics is the same either way."""

    def __post_init__(self):
        if self.robot_visual_meshes not in ROBOT_VISUAL_MESHES:
            raise ValueError(f"robot_visual_meshes must be one of {ROBOT_VISUAL_MESHES}, "
                             f"got {self.robot_visual_meshes!r}")


@dataclass
class BodyInfo:
    name: str
    body_id: int
    movable: bool = True


class World:
    """A PyBullet client with the table and the robot; tasks add their bodies with ``add_*``."""

    def __init__(self, config: SimConfig | None = None):
        self.config = config or SimConfig()
        self.client = p.connect(p.DIRECT)
        c = self.client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=self.config.time_step,
                                    numSolverIterations=self.config.solver_iterations,
                                    deterministicOverlappingPairs=1, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        self.bodies: dict[str, BodyInfo] = {}
        self.step_count = 0
        self.step_hooks: list = []
        self._build_table()
        self._build_robot()

    # ---- scene construction -------------------------------------------------------------------
    def _build_table(self) -> None:
        half = (0.65, 0.75, 0.025)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=(0.62, 0.5, 0.38, 1),
                                  physicsClientId=self.client)
        self.table = p.createMultiBody(0, col, vis, basePosition=(0.45, 0.0, -half[2]),
                                       physicsClientId=self.client)
        self.bodies["table"] = BodyInfo("table", self.table, movable=False)

    def _build_robot(self) -> None:
        c = self.client
        visual = self.config.robot_visual_meshes == "visual"
        urdf = panda_urdf_path() if visual else low_poly_panda_urdf(panda_urdf_path())
        self.robot = p.loadURDF(urdf, basePosition=(0, 0, 0), useFixedBase=True,
                                flags=p.URDF_USE_SELF_COLLISION * 0, physicsClientId=c)
        # PyBullet ignores <mimic>: a gear constraint makes the two fingers one parallel gripper.
        gear = p.createConstraint(self.robot, FINGER_JOINTS[0], self.robot, FINGER_JOINTS[1], p.JOINT_GEAR,
                                  [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=c)
        for link in (FINGER_JOINTS[0], FINGER_JOINTS[1]):
            p.changeDynamics(self.robot, link, lateralFriction=self.config.lateral_friction,
                             spinningFriction=0.001, frictionAnchor=True, physicsClientId=c)
        self.bodies["robot"] = BodyInfo("robot", self.robot, movable=False)
        self.gripper_open = True
        self._assist_constraint = None
        self.reset_robot(HOME_JOINTS)

    def reset_robot(self, q, gripper_open: bool = True) -> None:
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.robot, j, v, 0.0, physicsClientId=self.client)
        w = FINGER_OPEN if gripper_open else 0.0
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, w, 0.0, physicsClientId=self.client)
        self.gripper_open = gripper_open
        self.arm_target = np.asarray(q, np.float64)
        self._apply_arm_target()
        self._apply_gripper_target()

    def add_body(self, name: str, body_id: int, movable: bool = True) -> int:
        if name in self.bodies:
            raise ValueError(f"body {name!r} already exists")
        self.bodies[name] = BodyInfo(name, body_id, movable)
        return body_id

    def add_box(self, name: str, half_extents, position, quaternion=(0, 0, 0, 1), rgba=(0.8, 0.1, 0.1, 1),
                mass: float = 0.1, friction: float | None = None, collision: bool = True) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=c) if collision else -1
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=c)
        body = p.createMultiBody(mass, col, vis, basePosition=position, baseOrientation=quaternion,
                                 physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.config.lateral_friction if friction is None else friction,
                         physicsClientId=c)
        return self.add_body(name, body, movable=mass > 0)

    def add_cylinder(self, name: str, radius: float, height: float, position, quaternion=(0, 0, 0, 1),
                     rgba=(0.8, 0.1, 0.1, 1), mass: float = 0.1, friction: float | None = None) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba, physicsClientId=c)
        body = p.createMultiBody(mass, col, vis, basePosition=position, baseOrientation=quaternion,
                                 physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.config.lateral_friction if friction is None else friction,
                         physicsClientId=c)
        return self.add_body(name, body, movable=mass > 0)

    def load_urdf(self, name: str, path: str, position, quaternion=(0, 0, 0, 1), fixed: bool = True) -> int:
        body = p.loadURDF(path, basePosition=position, baseOrientation=quaternion, useFixedBase=fixed,
                          physicsClientId=self.client)
        # Every URDF joint starts with a holding velocity motor: release it so parts move freely.
        for j in range(p.getNumJoints(body, physicsClientId=self.client)):
            p.setJointMotorControl2(body, j, p.VELOCITY_CONTROL, force=0, physicsClientId=self.client)
        return self.add_body(name, body, movable=True)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    # ---- state readout --------------------------------------------------------------------
    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = p.getBasePositionAndOrientation(self.bodies[name].body_id, physicsClientId=self.client)
        return np.asarray(pos), np.asarray(quat)

    def joint_position(self, name: str, joint: int) -> float:
        return float(p.getJointState(self.bodies[name].body_id, joint, physicsClientId=self.client)[0])

    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.robot, ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def finger_positions(self) -> np.ndarray:
        states = p.getJointStates(self.robot, FINGER_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        # [4:6] is the URDF link frame; [0:2] is the centre of mass, which differs.
        s = p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.asarray(s[4]), np.asarray(s[5])

    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.link_pose(TOOL_LINK)

    def contacts(self, body_a: int, body_b: int, link_a: int | None = None) -> list:
        kwargs = {} if link_a is None else {"linkIndexA": link_a}
        return p.getContactPoints(body_a, body_b, physicsClientId=self.client, **kwargs)

    def is_grasping(self, name: str) -> bool:
        """Both fingers touch the body: the friction grasp a parallel gripper makes."""
        b = self.bodies[name].body_id
        return all(self.contacts(self.robot, b, link) for link in FINGER_JOINTS)

    def grasped_bodies(self) -> list[str]:
        return [n for n, info in self.bodies.items() if info.movable and n != "robot" and self.is_grasping(n)]

    # ---- control ------------------------------------------------------------------------
    def _apply_arm_target(self) -> None:
        p.setJointMotorControlArray(self.robot, ARM_JOINTS, p.POSITION_CONTROL,
                                    targetPositions=self.arm_target.tolist(), forces=ARM_FORCES,
                                    positionGains=[0.3] * 7, velocityGains=[1.0] * 7,
                                    physicsClientId=self.client)

    def _apply_gripper_target(self) -> None:
        target = FINGER_OPEN if self.gripper_open else 0.0
        p.setJointMotorControlArray(self.robot, FINGER_JOINTS, p.POSITION_CONTROL,
                                    targetPositions=[target, target],
                                    forces=[self.config.finger_force] * 2, physicsClientId=self.client)

    def set_arm_target(self, q) -> None:
        self.arm_target = np.asarray(q, np.float64)
        self._apply_arm_target()

    def set_gripper(self, open_: bool) -> None:
        self.gripper_open = bool(open_)
        self._apply_gripper_target()
        if self.config.grasp_assist:
            self._update_grasp_assist()

    def _update_grasp_assist(self) -> None:
        if self.gripper_open and self._assist_constraint is not None:
            p.removeConstraint(self._assist_constraint, physicsClientId=self.client)
            self._assist_constraint = None

    def weld_grasped(self) -> None:
        """Grasp assist (config flag, off by default): fix a grasped body to the hand."""
        if not self.config.grasp_assist or self.gripper_open or self._assist_constraint is not None:
            return
        held = self.grasped_bodies()
        if not held:
            return
        b = self.bodies[held[0]].body_id
        hp, hq = self.link_pose(HAND_LINK)
        bp, bq = p.getBasePositionAndOrientation(b, physicsClientId=self.client)
        inv_p, inv_q = p.invertTransform(hp, hq)
        rel_p, rel_q = p.multiplyTransforms(inv_p, inv_q, bp, bq)
        self._assist_constraint = p.createConstraint(self.robot, HAND_LINK, b, -1, p.JOINT_FIXED, [0, 0, 0],
                                                     rel_p, [0, 0, 0], rel_q, physicsClientId=self.client)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
            self.step_count += 1
            for hook in self.step_hooks:
                hook(self)

    # ---- collision checking for the planner -----------------------------------------------
    def config_is_free(self, q, ignore: set[int] = frozenset(), margin: float = 0.0) -> bool:
        """Whether the arm at joint configuration q is clear of every other body.

        Moves the arm with resetJointState: call only between ``save_state``/``restore_state``.
        The robot base (link -1) rests on the table and is not checked.
        """
        c = self.client
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.robot, j, v, physicsClientId=c)
        for info in self.bodies.values():
            if info.body_id == self.robot or info.body_id in ignore:
                continue
            for pt in p.getClosestPoints(self.robot, info.body_id, distance=margin, physicsClientId=c):
                if pt[3] >= 0 and pt[8] < margin:
                    return False
        return True

    def save_state(self) -> int:
        return p.saveState(physicsClientId=self.client)

    def restore_state(self, state_id: int) -> None:
        p.restoreState(stateId=state_id, physicsClientId=self.client)
        self._apply_arm_target()
        self._apply_gripper_target()

    def remove_state(self, state_id: int) -> None:
        p.removeState(state_id, physicsClientId=self.client)


def sim_config_of(contract: dict) -> "SimConfig":
    """The simulator settings under which a checkpoint sees what its training demos showed: their
    image size and their way of drawing the robot (a contract without ``robot_visual_meshes``
    predates the low-poly robot: its demos drew the detailed meshes)."""
    return SimConfig(image_size=int(contract.get("image_size", 128)),
                     robot_visual_meshes=contract.get("robot_visual_meshes", LEGACY_ROBOT_VISUAL_MESHES))
