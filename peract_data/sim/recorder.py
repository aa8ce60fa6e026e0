"""Captures the four cameras and the robot state every ``SimConfig.record_every`` physics steps of
a world (:class:`FrameRecorder`); ``peract_data.episodes.record_demo`` records an oracle demo with it."""
from __future__ import annotations

from collections.abc import Collection

import numpy as np

from peract_data.sim.cameras import CameraRig
from peract_data.sim.executor import MotionExecutor
from peract_data.sim.world import HAND_LINK, World


class FrameRecorder:
    """Collects frames as lists and stacks them into time-major arrays at the end. ``render_only``
    (frame indices) renders the cameras at those frames alone and leaves the others' images zero:
    a replay that needs a few frames' images skips most of the rendering."""

    def __init__(self, world: World, executor: MotionExecutor, cameras: CameraRig | None,
                 render_only: Collection[int] | None = None):
        self.world = world
        self.executor = executor
        self.cameras = cameras
        self.render_only = None if render_only is None else frozenset(int(i) for i in render_only)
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
        rendered = self.cameras is not None and (self.render_only is None or int(row["timestep"]) in self.render_only)
        images = self.cameras.render(w.link_pose(HAND_LINK)) if rendered else {}
        for name, image in images.items():
            row[f"{name}_rgb"] = image.rgb
            row[f"{name}_depth"] = image.depth
            row[f"{name}_mask"] = image.mask
            row[f"{name}_intrinsics"] = image.intrinsics
            row[f"{name}_extrinsics"] = image.extrinsics
        for k, v in row.items():
            self.columns.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        if self.render_only is not None and self.cameras is not None:
            return self._arrays_with_zero_images()
        return {k: np.stack(v) for k, v in self.columns.items()}

    def _arrays_with_zero_images(self) -> dict[str, np.ndarray]:
        """The arrays of a recording that rendered ``render_only``: zero images at the other frames."""
        steps = self.columns["timestep"]
        out = {k: np.stack(v) for k, v in self.columns.items() if len(v) == len(steps)}
        shown = [int(t) for t in steps if int(t) in self.render_only]
        for k, v in self.columns.items():
            if k in out:
                continue
            full = np.zeros((len(steps),) + np.shape(v[0]), np.asarray(v[0]).dtype)
            full[shown] = np.stack(v)
            out[k] = full
        return out
