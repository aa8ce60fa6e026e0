"""Captures the four cameras and the robot state every ``SimConfig.record_every`` physics steps of
a world (:class:`FrameRecorder`); ``peract_data.episodes.record_demo`` records an oracle demo with it."""
from __future__ import annotations

import numpy as np

from peract_data.sim.cameras import CameraRig
from peract_data.sim.executor import MotionExecutor
from peract_data.sim.world import HAND_LINK, World


class FrameRecorder:
    """Collects frames as lists and stacks them into time-major arrays at the end."""

    def __init__(self, world: World, executor: MotionExecutor, cameras: CameraRig | None):
        self.world = world
        self.executor = executor
        self.cameras = cameras
        self.columns: dict[str, list] = {}

    def __call__(self, world: World) -> None:
        if world.step_count % world.config.record_every == 0:
            self.capture()

    def capture(self) -> None:
        w = self.world
        q, dq = w.arm_state()
        pos, quat = w.tool_pose()
        row = {
            "joint_positions": q,
            "joint_velocities": dq,
            "gripper_open": np.uint8(w.gripper_open),
            "finger_positions": w.finger_positions(),
            "gripper_pose": np.concatenate([pos, quat]),
            "ignore_collisions": np.uint8(self.executor.ignore_collisions),
            "timestep": np.int32(len(self.columns.get("timestep", []))),
        }
        images = self.cameras.render(w.link_pose(HAND_LINK)) if self.cameras is not None else {}
        for name, image in images.items():
            row[f"{name}_rgb"] = image.rgb
            row[f"{name}_depth"] = image.depth
            row[f"{name}_mask"] = image.mask
            row[f"{name}_intrinsics"] = image.intrinsics
            row[f"{name}_extrinsics"] = image.extrinsics
        for k, v in row.items():
            self.columns.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.columns.items()}
