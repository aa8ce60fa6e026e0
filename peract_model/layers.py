"""Small functions of the forward passes that several methods share (pure tensor functions)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

KEYPOINT_TEMPERATURE = 0.01
"""Softmax temperature of the spatial keypoints (the reference's ``SpatialSoftmax3D``)."""

def action_index_one_hot(proprio: torch.Tensor, episode_length: int) -> torch.Tensor:
    """(B, proprio_dim) with the normalised time last -> (B, episode_length) one-hot of the action index
    ``t`` (the inverse of time = (1 - t / (episode_length - 1)) * 2 - 1, rounded and clipped)."""
    if proprio.shape[-1] == 0:
        return proprio.new_zeros(proprio.shape[0], episode_length)
    t = torch.round((1.0 - (proprio[:, -1].float() + 1.0) / 2.0) * (episode_length - 1))
    return F.one_hot(t.clamp(0, episode_length - 1).long(), episode_length).float()


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """(B, L, D) token features, (B, L) bool mask (True = valid; None = all) -> (B, D) mean of the
    valid tokens (zeros where a row has none)."""
    if mask is None:
        return tokens.mean(dim=1)
    w = mask.to(tokens.dtype)[..., None]
    return (tokens * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)


def film(x: torch.Tensor, scale_shift: torch.Tensor) -> torch.Tensor:
    """Feature-wise affine modulation of (B, C, ...) features by (B, 2C) = [scale ; shift] as
    ``x * (1 + scale) + shift`` (so zero parameters leave x unchanged)."""
    b, c = x.shape[:2]
    scale, shift = scale_shift.view(b, 2, c, *([1] * (x.dim() - 2))).unbind(1)
    return torch.addcmul(shift, x, 1 + scale)


def grid_coordinates(n: int) -> torch.Tensor:
    """(n^3, 3) float32 coordinates in [-1, 1] of the cells of an n^3 grid, flattened in the
    grid convention (i along x slowest, k fastest)."""
    t = torch.linspace(-1.0, 1.0, n)
    return torch.stack(torch.meshgrid(t, t, t, indexing="ij"), dim=-1).reshape(n ** 3, 3)


def spatial_softmax_keypoints(x: torch.Tensor, coords: torch.Tensor,
                              temperature: float = KEYPOINT_TEMPERATURE) -> torch.Tensor:
    """(B, C, n, n, n) features -> (B, 3C): per channel, the softmax-weighted mean grid position
    (``coords`` from :func:`grid_coordinates`), channel-major (x, y, z of channel 0 first).
    Computed in float32: at temperature 0.01 bf16 logits lose the position information."""
    b, c = x.shape[:2]
    p = torch.softmax(x.flatten(2).float() / temperature, dim=-1)     # (B, C, n^3)
    return (p @ coords.to(p.device)).reshape(b, 3 * c)


__all__ = ["action_index_one_hot", "masked_mean", "film", "grid_coordinates", "spatial_softmax_keypoints",
           "KEYPOINT_TEMPERATURE"]
