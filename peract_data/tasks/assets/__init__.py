"""The task scenes' objects: Python-generated URDFs and meshes, one module per kind of object."""
from __future__ import annotations

import numpy as np

from peract_data.geometry import YawFrame, quat_from_axis_angle, quat_to_matrix
from peract_data.sim.world import World


class FixedBody(YawFrame):
    """A fixed-base body loaded into ``world`` at ``pose`` (``position`` on the table, ``yaw``),
    with the frame queries of ``YawFrame``."""

    def __init__(self, world: World, pose, name: str, urdf: str):
        self.world = world
        self.name = name
        self.pose = pose
        quat = quat_from_axis_angle([0, 0, 1], pose.yaw)
        self.body = world.load_urdf(name, urdf, pose.position, quat, fixed=True)

    def to_local(self, point) -> np.ndarray:
        """A world point in the body's frame, from where the simulator has the body now."""
        pos, quat = self.world.body_pose(self.name)
        return quat_to_matrix(quat).T @ (np.asarray(point, np.float64) - pos)
