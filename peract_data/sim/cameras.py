"""The four RGB-D cameras of the paper (front, left/right shoulder, wrist) rendered with PyBullet.

Conventions (also in docs/data-format.md):
- ``intrinsics`` K is the 3x3 pinhole matrix in pixels for the OpenCV camera frame
  (x right, y down, z forward).
- ``extrinsics`` T is the 4x4 camera-to-world transform of that OpenCV frame. PyBullet's view matrix
  is an OpenGL camera (x right, y up, z backwards), so we flip its y and z axes.
- ``depth`` is metric z-depth along the optical axis in metres (float32), linearised from the
  OpenGL depth buffer; pixels that see nothing read ``far``.
- TinyRenderer samples pixel *corners*, not centres, so the principal point is (W/2, H/2 - 1) and
  not the textbook (W/2 - 0.5, H/2 - 0.5); tests/test_cameras.py checks it by reprojection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

# OpenGL camera axes -> OpenCV camera axes.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CameraSpec:
    """A fixed camera looking from ``eye`` at ``target`` (world frame, metres), or the wrist camera
    when ``on_hand`` is True: then ``eye`` and ``target`` are in the hand link's frame."""

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 45.0
    near: float = 0.05
    far: float = 3.0
    on_hand: bool = False


# Placed like RLBench's: a front camera facing the robot across the table, two shoulder cameras
# behind and above the base looking at the workspace, and a camera on the hand looking along the
# approach axis (hand frame: z points out between the fingers, x across the fingers).
DEFAULT_CAMERAS: tuple[CameraSpec, ...] = (
    CameraSpec("front", eye=(1.15, 0.0, 0.60), target=(0.45, 0.0, 0.05), fov_deg=55.0),
    CameraSpec("left_shoulder", eye=(0.15, 0.65, 0.80), target=(0.55, -0.10, 0.0), fov_deg=55.0),
    CameraSpec("right_shoulder", eye=(0.15, -0.65, 0.80), target=(0.55, 0.10, 0.0), fov_deg=55.0),
    CameraSpec("wrist", eye=(0.06, 0.0, 0.02), target=(0.06, 0.0, 0.30), up=(1.0, 0.0, 0.0),
               fov_deg=70.0, near=0.01, far=2.0, on_hand=True),
)


def projection_matrix(spec: CameraSpec, size: int) -> np.ndarray:
    """PyBullet's OpenGL projection matrix as a row-major 4x4 array."""
    flat = p.computeProjectionMatrixFOV(fov=spec.fov_deg, aspect=1.0, nearVal=spec.near, farVal=spec.far)
    return np.asarray(flat, np.float64).reshape(4, 4).T


def intrinsics_from_projection(proj: np.ndarray, width: int, height: int) -> np.ndarray:
    """K for the OpenCV frame from an OpenGL projection matrix (corner-sampled principal point)."""
    fx = proj[0, 0] * width / 2.0
    fy = proj[1, 1] * height / 2.0
    return np.array([[fx, 0.0, width / 2.0], [0.0, fy, height / 2.0 - 1.0], [0.0, 0.0, 1.0]])


def look_at_view(eye, target, up) -> np.ndarray:
    """PyBullet's view matrix (world -> OpenGL camera) as a row-major 4x4 array."""
    flat = p.computeViewMatrix(cameraEyePosition=list(eye), cameraTargetPosition=list(target),
                               cameraUpVector=list(up))
    return np.asarray(flat, np.float64).reshape(4, 4).T


def linearize_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> metric z-depth."""
    return (far * near / (far - (far - near) * buffer)).astype(np.float32)


@dataclass
class CameraImage:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32, metres
    mask: np.ndarray | None  # (H, W) int32, PyBullet body unique id, -1 = background; None if not rendered
    intrinsics: np.ndarray   # (3, 3)
    extrinsics: np.ndarray   # (4, 4) camera-to-world, OpenCV axes


class CameraRig:
    """Renders every camera of ``specs`` with TinyRenderer (EGL is software-only here and slower)."""

    def __init__(self, client: int, specs: tuple[CameraSpec, ...] = DEFAULT_CAMERAS, image_size: int = 128):
        self.client = client
        self.specs = specs
        self.size = image_size
        self._proj = {s.name: projection_matrix(s, image_size) for s in specs}
        self._K = {s.name: intrinsics_from_projection(self._proj[s.name], image_size, image_size) for s in specs}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def view_matrix(self, spec: CameraSpec, hand_pose: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        if not spec.on_hand:
            return look_at_view(spec.eye, spec.target, spec.up)
        if hand_pose is None:
            raise ValueError(f"camera {spec.name!r} is on the hand: pass the hand pose")
        pos, quat = hand_pose
        R = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        eye = pos + R @ np.asarray(spec.eye)
        target = pos + R @ np.asarray(spec.target)
        up = R @ np.asarray(spec.up)
        return look_at_view(eye, target, up)

    def render(self, hand_pose: tuple[np.ndarray, np.ndarray] | None = None,
               with_mask: bool = True) -> dict[str, CameraImage]:
        """Every camera's image. ``with_mask=False`` skips the segmentation mask (``mask`` is None):
        TinyRenderer is faster without it, and the agent never reads it."""
        images = {}
        for spec in self.specs:
            view = self.view_matrix(spec, hand_pose)
            proj = self._proj[spec.name]
            _, _, rgba, depth_buf, seg = p.getCameraImage(
                self.size, self.size, viewMatrix=view.T.flatten().tolist(),
                projectionMatrix=proj.T.flatten().tolist(), renderer=p.ER_TINY_RENDERER,
                flags=0 if with_mask else p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
            rgba = np.asarray(rgba, np.uint8).reshape(self.size, self.size, 4)
            depth_buf = np.asarray(depth_buf, np.float64).reshape(self.size, self.size)
            seg = np.asarray(seg, np.int32).reshape(self.size, self.size) if with_mask else None
            T_world_cam = np.linalg.inv(view) @ _GL_TO_CV
            images[spec.name] = CameraImage(
                rgb=np.ascontiguousarray(rgba[..., :3]),
                depth=linearize_depth(depth_buf, spec.near, spec.far),
                mask=seg, intrinsics=self._K[spec.name].copy(), extrinsics=T_world_cam)
        return images
