"""The scene's constants that the data, the actions and the simulator share: the workspace box and
how the robot is drawn. Their own module, so that the data layer reads them without importing the
simulator (``peract_data.sim`` imports pybullet)."""
from __future__ import annotations

SCENE_BOUNDS = (-0.05, -0.5, -0.15, 0.95, 0.5, 0.85)
"""The 1 m^3 workspace box in the world (= robot base) frame: x, y, z min then x, y, z max, metres.
It covers the table top in front of the robot from 15 cm below its surface (so that the ±12.5 cm z
augmentation keeps the table in the grid; RLBench's bounds also leave ~15 cm), up to 85 cm above
it. The voxel grid of later stages covers exactly this box (100^3 voxels of 1 cm at the paper's
resolution)."""

ROBOT_VISUAL_MESHES = ("collision", "visual")
"""What the cameras can see of the Panda (``SimConfig.robot_visual_meshes``)."""
LEGACY_ROBOT_VISUAL_MESHES = "visual"
"""What demos, voxels and checkpoints made before ``SimConfig.robot_visual_meshes`` existed were drawn with."""

TABLE_BODY, ROBOT_BODY = 0, 1
"""PyBullet body ids in the cameras' segmentation masks: ``sim.world.World`` builds the table, then
the robot; every body a task adds has a larger id (-1: background)."""

__all__ = ["SCENE_BOUNDS", "ROBOT_VISUAL_MESHES", "LEGACY_ROBOT_VISUAL_MESHES", "TABLE_BODY", "ROBOT_BODY"]
