"""What the agent observes, computed one way for training samples (``stages.voxelize``) and for
the closed loop (``peract_model.policy``): the cameras' fused point cloud voxelized over the
scene bounds, and the proprioception. The baselines' inputs are here too: Image-BC's one-camera
image (:func:`image_observation`) and C2F-ARM's zoomed cube (:func:`crop_bounds`).

Proprioception (4 floats, PerAct's low-dim state): ``[gripper_open, finger_0, finger_1, time]``:
``gripper_open`` 0/1, the two finger joint positions in metres (0 ... 0.04), and
``time = (1 - t / (episode_length - 1)) * 2 - 1`` where ``t`` is the number of actions already
executed (for a training sample: the position of its target keyframe in the episode's keyframe
list). ``episode_length`` is the evaluation's action budget, as in the reference: part of the data
contract (a voxels or frames artifact records it, a checkpoint keeps it), :data:`EPISODE_LENGTH`
unless a stage sets another.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

PROPRIO_FIELDS = ("gripper_open", "finger_0", "finger_1", "time")
EPISODE_LENGTH = 25
"""Actions per episode: the paper's budget, the proprio time's scale and the data contract's default."""


def proprio_time(step, episode_length: int):
    """PerAct's normalised time of action index ``step``: ``(1 - t / (episode_length - 1)) * 2 - 1``."""
    return (1.0 - np.asarray(step, np.float64) / float(episode_length - 1)) * 2.0 - 1.0


def proprio_vector(gripper_open, finger_positions, step, episode_length: int) -> np.ndarray:
    """(4,) float32 ``[gripper_open, finger_0, finger_1, time]``; ``step``: actions already executed."""
    f = np.asarray(finger_positions, np.float64).reshape(2)
    return np.array([float(gripper_open), f[0], f[1], float(proprio_time(step, episode_length))], np.float32)


def fused_point_cloud(depth: Sequence[np.ndarray], intrinsics: Sequence[np.ndarray],
                      extrinsics: Sequence[np.ndarray], rgb: Sequence[np.ndarray]):
    """World points (P, 3) float32 and their RGB (P, 3) uint8 (torch tensors) from one frame of
    every camera: metric depth (H, W), K (3, 3), camera-to-world T (4, 4), RGB (H, W, 3)."""
    import torch

    from peract_data.voxels import points_from_cameras  # lazy, like torch: the constants' readers need neither

    d = torch.from_numpy(np.stack(depth))[None]
    K = torch.from_numpy(np.stack(intrinsics))[None]
    T = torch.from_numpy(np.stack(extrinsics))[None]
    pts = points_from_cameras(d, K, T)[0]
    colours = torch.from_numpy(np.ascontiguousarray(np.stack(rgb).reshape(-1, 3)))
    return pts, colours


def observe_cameras(images: dict, cameras: Sequence[str], bounds, voxel_size: int):
    """Sparse voxels of the rendered ``images`` (``CameraRig.render``: name -> image with
    ``depth``, ``intrinsics``, ``extrinsics``, ``rgb``) of ``cameras``, in that order."""
    from peract_data.voxels import sparse_from_points  # lazy: torch

    pts, rgb = fused_point_cloud([images[n].depth for n in cameras], [images[n].intrinsics for n in cameras],
                                 [images[n].extrinsics for n in cameras], [images[n].rgb for n in cameras])
    return sparse_from_points(pts, rgb, tuple(bounds), int(voxel_size))


def image_observation(rgb, depth, intrinsics, extrinsics, bounds):
    """What Image-BC sees of one camera: (B, 6, H, W) float32 of RGB in [-1, 1] and the world point
    map (each pixel's back-projected xyz, the reference's "point cloud" image) scaled to [-1, 1]
    over ``bounds`` and clamped to [-2, 2] (sky pixels are far away). Inputs are batches: rgb
    (B, H, W, 3) uint8, metric depth (B, H, W), K (B, 3, 3), camera-to-world T (B, 4, 4)."""
    import torch

    from peract_data.voxels import normalize_rgb, points_from_cameras  # lazy: torch

    d = torch.as_tensor(np.asarray(depth, np.float32))
    b, h, w = d.shape
    pts = points_from_cameras(d[:, None], torch.as_tensor(np.asarray(intrinsics, np.float32))[:, None],
                              torch.as_tensor(np.asarray(extrinsics, np.float32))[:, None]).view(b, h, w, 3)
    lo = torch.tensor(bounds[:3], dtype=torch.float32)
    hi = torch.tensor(bounds[3:], dtype=torch.float32)
    xyz = ((pts - lo) / (hi - lo) * 2 - 1).clamp(-2, 2)
    colour = normalize_rgb(np.ascontiguousarray(rgb))
    return torch.cat([colour, xyz], dim=-1).permute(0, 3, 1, 2).contiguous()


def crop_bounds(centre, size: float) -> tuple[float, ...]:
    """The bounds of the cube of side ``size`` metres centred on ``centre`` (3,): C2F-ARM's zoom."""
    c = np.asarray(centre, np.float64).reshape(3)
    return tuple(float(x) for x in np.concatenate([c - size / 2, c + size / 2]))


__all__ = ["PROPRIO_FIELDS", "EPISODE_LENGTH", "proprio_time", "proprio_vector", "fused_point_cloud", "observe_cameras",
           "image_observation", "crop_bounds"]
