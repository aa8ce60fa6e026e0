"""C2F-ARM-BC: the paper's coarse-to-fine 3D ConvNet baseline (§4.1; James et al.'s C2F-ARM trained by
behaviour cloning with PerAct's cross-entropy losses, the reference's ``c2farm_lingunet_bc``).

Level 0 voxelizes the fused point cloud at 32^3 over the scene; its translation Q picks a voxel;
level 1 voxelizes a 0.15 m cube centred on that voxel at 32^3 (0.47 cm cells) and its Q picks the
action's position inside it. Each level is a 3D U-Net of Inception blocks (the reference's
``QattentionLingU3DNet``): the proprio tiled over the input features, four scales, the goal's
language features multiplied into the two deepest (LingUNet-style), a translation Q from the
full-resolution features; the last level also reads spatial-softmax keypoints and max-pools of
every scale into an MLP for the rotation bins, gripper and collide logits. In training each level
after the first is centred on the voxel of the previous level that holds the target (as the
reference); in the closed loop on the previous level's argmax.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peract_data.actions import ActionSpace, quaternion_to_rotation_bins, rotation_bins_to_quaternion
from peract_data.augmentation import augment_sample
from peract_data.observation import crop_bounds
from peract_data.voxels import (point_to_voxel_coordinate, point_to_voxel_index, points_from_cameras, voxel_center,
                                voxelize_points)
from peract_model import losses as L
from peract_model.c2farm.config import PRESETS, C2FARMConfig
from peract_model.fast_ops import upsample_trilinear
from peract_model.layers import grid_coordinates, masked_mean, spatial_softmax_keypoints
from peract_model.method import FramesMethod
from peract_model.policy import PointCloudPolicy


def _conv(cin: int, cout: int, k: int) -> nn.Conv3d:
    return nn.Conv3d(cin, cout, k, padding=k // 2)


class Inception3d(nn.Module):
    """The reference's ``Conv3DInceptionBlock``: [1x1 (out/2) ; 1x1 -> 3x3 (out/4) ; 1x1 -> 3x3 ->
    3x3 (out/4)] concatenated, every conv followed by a ReLU."""

    def __init__(self, cin: int, cout: int, latent: int):
        super().__init__()
        cs = cout // 4
        self.one = _conv(cin, 2 * cs, 1)
        self.three = nn.ModuleList([_conv(cin, latent, 1), _conv(latent, cs, 3)])
        self.five = nn.ModuleList([_conv(cin, latent, 1), _conv(latent, latent, 3), _conv(latent, cs, 3)])

    def forward(self, x):
        def chain(convs, y):
            for c in convs:
                y = F.relu(c(y))
            return y
        return torch.cat([F.relu(self.one(x)), chain(self.three, x), chain(self.five, x)], dim=1)


class _Up(nn.Module):
    """Inception, trilinear x2 upsampling, Inception (the reference's upsample block)."""

    def __init__(self, cin: int, cout: int, latent: int):
        super().__init__()
        self.a, self.b = Inception3d(cin, cout, latent), Inception3d(cout, cout, latent)

    def forward(self, x):
        return self.b(upsample_trilinear(self.a(x), 2))


class LingUNet3d(nn.Module):
    """One level: ``forward(grid (B, 10, n, n, n), proprio (B, 4), goal (B, lang_dim))`` -> dict with
    ``trans`` (B, 1, n, n, n) and, with ``heads``, ``rot`` (B, 3, bins), ``grip`` and ``collide`` (B, 2)."""

    def __init__(self, cfg: C2FARMConfig, n: int, heads: bool):
        super().__init__()
        k, lat = cfg.kernels, cfg.inception_latent
        self.cfg, self.n = cfg, n
        self.preprocess = Inception3d(cfg.in_channels, k, lat)
        self.proprio = nn.Linear(cfg.proprio_dim, k) if cfg.proprio_dim else None
        self.down = nn.ModuleList([Inception3d(k + (k if cfg.proprio_dim else 0), k, lat), Inception3d(k, 2 * k, lat),
                                   Inception3d(2 * k, 4 * k, lat), Inception3d(4 * k, k, lat)])
        self.lang = nn.ModuleList([nn.Linear(cfg.lang_dim, 4 * k), nn.Linear(cfg.lang_dim, k)])
        self.lang_dropout = nn.Dropout(cfg.lang_dropout)
        self.up = nn.ModuleList([_Up(k, 4 * k, lat), _Up(8 * k, k, lat), _Up(3 * k, k, lat)])
        self.final = _conv(2 * k, k, 3)
        self.trans = _conv(k, 1, 3)
        self.heads = heads
        if heads:
            widths = (k, 2 * k, 4 * k, k, k)                 # d0, d1, d2, d3, final
            for i, m in enumerate((n, n // 2, n // 4, n // 8, n)):
                self.register_buffer(f"coords{i}", grid_coordinates(m), persistent=False)
            d = cfg.dense_feats
            self.mlp = nn.Sequential(nn.Linear(4 * sum(widths), d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
            self.rot = nn.Linear(d, 3 * cfg.rotation_bins)
            self.grip = nn.Linear(d, 2)
            self.collide = nn.Linear(d, 2)
        for m in self.modules():
            if isinstance(m, (nn.Conv3d, nn.Linear)):
                nn.init.kaiming_uniform_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        for lin in [self.trans, *self.lang, *((self.rot, self.grip, self.collide) if heads else ())]:
            nn.init.xavier_uniform_(lin.weight)

    def forward(self, grid, proprio, goal):
        b, n = grid.shape[0], self.n
        x = self.preprocess(grid)
        if self.proprio is not None:
            p = F.relu(self.proprio(proprio.to(x.dtype)))
            x = torch.cat([x, p[:, :, None, None, None].expand(b, -1, n, n, n)], dim=1)
        d0 = self.down[0](x)
        d1 = self.down[1](F.max_pool3d(d0, 3, 2, padding=1))
        d2 = self.down[2](F.max_pool3d(d1, 3, 2, padding=1))
        d2 = self.lang_dropout(d2 * self.lang[0](goal).to(d2.dtype)[:, :, None, None, None])
        d3 = self.down[3](F.max_pool3d(d2, 3, 2, padding=1))
        d3 = self.lang_dropout(d3 * self.lang[1](goal).to(d3.dtype)[:, :, None, None, None])
        u = torch.cat([d2, self.up[0](d3)], dim=1)
        u = torch.cat([d1, self.up[1](u)], dim=1)
        f = F.relu(self.final(torch.cat([d0, self.up[2](u)], dim=1)))
        out = {"trans": self.trans(f)}
        if self.heads:
            feats = []
            for i, t in enumerate((d0, d1, d2, d3, f)):
                feats += [spatial_softmax_keypoints(t, getattr(self, f"coords{i}")), t.amax(dim=(2, 3, 4)).float()]
            h = self.mlp(torch.cat(feats, dim=-1).to(f.dtype))
            out.update(rot=self.rot(h).view(b, 3, self.cfg.rotation_bins), grip=self.grip(h), collide=self.collide(h))
        return out


class C2FARMBC(nn.Module):
    """The levels of C2F-ARM-BC. ``forward(grids, proprio, lang_tokens, lang_mask)`` runs every level
    on its own grid (training: the grids are centred by the targets) and returns ``trans{i}`` for
    each level ``i`` and the last level's ``rot``, ``grip``, ``collide``."""

    def __init__(self, cfg: C2FARMConfig):
        super().__init__()
        self.cfg = cfg.validate()
        last = len(cfg.voxel_sizes) - 1
        self.levels = nn.ModuleList([LingUNet3d(cfg, n, heads=i == last) for i, n in enumerate(cfg.voxel_sizes)])

    def forward(self, grids, proprio, lang_tokens, lang_mask=None):
        goal = masked_mean(lang_tokens, lang_mask)
        out = {}
        for i, (level, grid) in enumerate(zip(self.levels, grids)):
            res = level(grid, proprio, goal)
            out[f"trans{i}"] = res.pop("trans")
            out.update(res)
        return out


# ----------------------------------------------------------------------------------------------
# Grids: the same for training samples and the closed loop
# ----------------------------------------------------------------------------------------------

def level_bounds(cfg: C2FARMConfig, scene_bounds, centre=None, level: int = 0) -> tuple[float, ...]:
    """Bounds of ``level``: the scene, or the crop cube around ``centre`` (3,)."""
    return tuple(float(b) for b in scene_bounds) if level == 0 else crop_bounds(centre, cfg.crop_size)


def voxel_grid(points: torch.Tensor, rgb: torch.Tensor, bounds, n: int) -> torch.Tensor:
    """(1, 10, n, n, n) grid of one sample's points (P, 3) and uint8 RGB (P, 3) over ``bounds``."""
    return voxelize_points(points[None].float(), rgb[None], bounds, n)


def next_centre(index, bounds, n: int) -> np.ndarray:
    """Centre (3,) of voxel ``index`` of an n^3 grid over ``bounds``: where the next level zooms in."""
    return voxel_center(np.asarray(index), bounds, n)


class C2FARMPolicy(PointCloudPolicy):
    """C2F-ARM-BC in the closed loop: level by level, each zooming in on the previous argmax."""

    def __init__(self, model: C2FARMBC, *, contract: dict, no_language: bool = False, subvoxel_sigma: float = 0.0):
        super().__init__(model, contract, no_language)
        self.subvoxel_sigma = float(subvoxel_sigma)

    @torch.no_grad()
    def act_on_goal(self, cloud, proprio, goal: str) -> dict:
        pts, rgb = cloud
        tokens, mask = self.language(goal)
        self.model.eval()
        dev = next(self.model.parameters()).device      # the network's device; decoding on the CPU
        g = masked_mean(tokens, mask).to(dev)
        proprio = proprio.to(dev)
        centre, out, bounds = None, {}, None
        for i, (level, n) in enumerate(zip(self.model.levels, self.cfg.voxel_sizes)):
            bounds = level_bounds(self.cfg, self.contract["scene_bounds"], centre, i)
            out = level(voxel_grid(pts, rgb, bounds, n).to(dev), proprio, g)
            out = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in out.items()}
            q = out["trans"][:, 0].float()
            index = L.unflatten_voxel_index(q.reshape(1, -1).argmax(dim=1), n)
            centre = next_centre(index[0].numpy(), bounds, n)
        coord = L.subvoxel_refine(q, index, self.subvoxel_sigma) if self.subvoxel_sigma > 0 else index.float()
        position = voxel_center(coord.double().numpy(), bounds, n)
        rot, grip, coll = out["rot"].argmax(-1), out["grip"].argmax(-1), out["collide"].argmax(-1)
        quat = rotation_bins_to_quaternion(rot[0].numpy(), ActionSpace(rotation_bins=self.cfg.rotation_bins))
        return {"position": position, "quaternion": quat[None], "gripper_open": grip.numpy(),
                "ignore_collisions": coll.numpy(), "trans_index": index, "rot_bins": rot, "q_trans": q,
                "bounds": bounds}


# ----------------------------------------------------------------------------------------------
# The method: trained on frames, each batch voxelized level by level
# ----------------------------------------------------------------------------------------------

class C2FARMMethod(FramesMethod):
    name, title = "c2farm_bc", "C2F-ARM-BC"
    config_class, presets = C2FARMConfig, PRESETS

    def build(self, cfg):
        return C2FARMBC(cfg)

    def batch(self, data, indices, cfg, augment, rng):
        """Every level's grid, centred (after the first) on the previous level's voxel holding the
        target; targets in each level's own voxel coordinates."""
        b = data.batch(indices)
        cams = data.cameras
        pts = points_from_cameras(*(torch.from_numpy(np.stack([b[f"{c}_{n}"] for c in cams], 1)).float()
                                    for n in ("depth", "intrinsics", "extrinsics")))
        rgb = torch.from_numpy(np.stack([b[f"{c}_rgb"] for c in cams], 1)).reshape(pts.shape[0], -1, 3)
        poses = b["target_pose"].numpy()
        levels = range(len(cfg.voxel_sizes))
        grids: list[list] = [[] for _ in levels]
        index = np.zeros((len(levels), len(poses), 3), np.int64)
        coord = np.zeros((len(levels), len(poses), 3), np.float32)
        quats = np.zeros((len(poses), 4))
        for s, pose in enumerate(poses):
            p, pos, quat = pts[s], pose[:3], pose[3:]
            if augment is not None:
                p, pos, quat, _ = augment_sample(p, pos, quat, rng, augment, data.bounds)
            quats[s] = quat
            centre = None
            for i, n in zip(levels, cfg.voxel_sizes):
                lb = level_bounds(cfg, data.bounds, centre, i)
                grids[i].append(voxel_grid(p, rgb[s], lb, n))
                index[i, s] = point_to_voxel_index(pos, lb, n)
                coord[i, s] = point_to_voxel_coordinate(pos, lb, n)
                centre = next_centre(index[i, s], lb, n)
        bins = quaternion_to_rotation_bins(quats, ActionSpace(rotation_bins=cfg.rotation_bins))
        out = {"grids": [torch.cat(g) for g in grids], "proprio": b["proprio"], "lang_tokens": b["lang_tokens"],
               "lang_mask": b["lang_mask"], "rot_bins": torch.from_numpy(bins), "grip": b["gripper_open"],
               "collide": b["ignore_collisions"], "index": b["index"]}
        for i in levels:
            out[f"trans_index{i}"] = torch.from_numpy(index[i])
            out[f"trans_coord{i}"] = torch.from_numpy(coord[i])
        return out

    def losses(self, net, batch, cfg, device, autocast, channels_last):
        fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
        with autocast():
            out = net([g.to(device).contiguous(memory_format=fmt) for g in batch["grids"]], batch["proprio"].to(device),
                      batch["lang_tokens"].to(device), batch["lang_mask"].to(device))
        last = len(batch["grids"]) - 1
        t = {k: batch[k].to(device) for k in ("rot_bins", "grip", "collide")}
        fine = L.peract_loss({"trans": out[f"trans{last}"], "rot": out["rot"], "grip": out["grip"],
                              "collide": out["collide"]},
                             {**t, "trans_index": batch[f"trans_index{last}"].to(device),
                              "trans_coord": batch[f"trans_coord{last}"].to(device)},
                             **cfg.targets.loss_options())
        res = dict(fine)
        res[f"loss_trans{last}"] = fine["loss_trans"]
        for i in range(last):
            logits, n = L._trans_logits(out[f"trans{i}"])
            target = batch[f"trans_index{i}"].to(device)
            centre = batch[f"trans_coord{i}"].to(device) if cfg.targets.subvoxel_targets else None
            li = L.soft_translation_loss(logits, L.flat_voxel_index(target, n), n, cfg.targets.trans_label_sigma, centre)
            res[f"loss_trans{i}"] = li
            res["loss"] = res["loss"] + li
            res["loss_trans"] = res["loss_trans"] + li
            with torch.no_grad():
                err = (L.unflatten_voxel_index(logits.argmax(1), n) - target).abs().amax(-1)
                res[f"acc_trans{i}_1vox"] = (err <= 1).float().mean()
        return res

    def policy(self, model, meta, no_language):
        return C2FARMPolicy(model, contract=meta["data_contract"], no_language=no_language,
                            subvoxel_sigma=model.cfg.targets.subvoxel_sigma)


__all__ = ["C2FARMBC", "C2FARMPolicy", "C2FARMMethod", "LingUNet3d", "Inception3d", "level_bounds", "voxel_grid",
           "next_centre"]
