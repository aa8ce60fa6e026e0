"""RVT (Goyal et al. 2023) with RVT-2's action heads (Goyal et al. 2024): the point cloud rendered
into three orthographic views, a multi-view transformer, per-view translation heatmaps read back
in 3D, and rotation / gripper / collision read from the features at the target's projections.

Data: the frames artifact (C2F-ARM's), not the voxels one: the cameras' own points render views
without the holes one mean point per voxel leaves, and the closed loop renders the cloud it sees.

Data flow (``n = image_size``, ``p = patch_size``, ``g = n / p``, ``D = dim``)::

    fused cloud (B, P, 3) + RGB, after the sample's SE(3) augmentation
        --z-buffer (render_views)--> views (B, 3, 9, n, n): top, front, side
    views --p x p patches--> (B, 3, g^2, D) + learned positions + proprio features (tiled)
        --view_layers x self-attention within each view-->
        [language tokens (masked) ; all views' tokens] --joint_layers x self-attention-->
    heatmaps: tokens --linear, pixel shuffle x p--> + 1x1 conv of the views --ReLU, 1x1--> (B, 3, n, n)
    heads: the tokens bilinearly sampled at the point's 3 projections + each view's max-pool
        --MLP--> gripper, collision; roll -> pitch (| roll) -> yaw (| roll, pitch), 72 bins each

The point is the target in training and the readout when acting: the n^3 lattice of voxel
centres over the scene bounds, scored by the sum of the views' softmax probabilities at its
three projections (:func:`lattice_readout`).

With RVT-2's zoom (``RVTConfig.zoom``, :class:`CoarseToFineTransformer`) a first network's heatmaps
over the scene give only a point; a second renders the cloud inside a cube around it
(:func:`zoom_bounds`; training: around the target, offset) and gives the action as above, over the
cube. Deviations from RVT / RVT-2: docs/stages.md.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peract_data.actions import ActionSpace, quaternion_to_rotation_bins, rotation_bins_to_quaternion
from peract_data.augmentation import augment_sample
from peract_data.errors import ArtifactError
from peract_data.observation import fused_point_cloud
from peract_data.voxels import normalize_rgb, point_to_voxel_coordinate, point_to_voxel_index, voxel_center
from peract_model.attention import Block
from peract_model.losses import rotation_loss, unflatten_voxel_index
from peract_model.method import FramesMethod
from peract_model.policy import PointCloudPolicy
from peract_model.rvt.config import PRESETS, VIEW_CHANNELS, RVTConfig

VIEWS = (("top", (0, 1), 2), ("front", (1, 2), 0), ("side", (0, 2), 1))
"""Each view: its name, the workspace axes along its rows and columns (row axis first) and the axis
it looks along, from that axis's upper bound (top: from above; front: from +x; side: from +y)."""
DEPTH_LEVELS = 1 << 20
"""Depth quantisation of the z-buffer keys (about 1 um over a 1 m cube)."""
_EMPTY = torch.iinfo(torch.int64).max


# ----------------------------------------------------------------------------------------------
# Rendering and projection (pure tensor functions)
# ----------------------------------------------------------------------------------------------

def render_views(points: torch.Tensor, rgb: torch.Tensor, bounds, n: int) -> torch.Tensor:
    """(B, P, 3) world points (NaN or outside ``bounds``: dropped) and their uint8 RGB (B, P, 3) ->
    (B, 3, 9, n, n) orthographic views (:data:`VIEWS`) of ``bounds`` (6 numbers, or (B, 6): a box
    per sample), each pixel the point nearest its camera:
    RGB in [-1, 1], workspace xyz in [-1, 1] over ``bounds``, depth from the view's face as a
    fraction of the cube (-1 where the pixel saw nothing; RGB and xyz 0 there) and the pixel's
    (row, column) centre in [-1, 1]. A ``scatter_reduce(amin)`` a view over the (depth, point) keys
    of the points inside alone (a zoom's cube holds few of the cloud's)."""
    b, p, _ = points.shape
    dev = points.device
    box = torch.as_tensor(bounds, dtype=torch.float32, device=dev).expand(b, 6)
    lo, hi = box[:, None, :3], box[:, None, 3:]
    u_all = (points.float() - lo) / (hi - lo)                               # [0, 1] inside the cube
    inside = ((u_all >= 0) & (u_all <= 1)).all(-1)                          # NaN -> False
    flat = inside.view(-1).nonzero().squeeze(1)                             # (M,) of B P, sample-major
    sample, point = flat // max(p, 1), flat % max(p, 1)
    u_all = u_all.view(-1, 3)
    u = u_all.index_select(0, flat)
    cell = (u * n).long().clamp_(0, n - 1)
    frame = sample * (len(VIEWS) * n * n)
    size = b * len(VIEWS) * n * n
    zbuf = torch.full((size,), _EMPTY, dtype=torch.int64, device=dev)
    for v, (_, (ra, ca), da) in enumerate(VIEWS):
        depth = ((1.0 - u[:, da]) * (DEPTH_LEVELS - 1)).round().long()
        zbuf.scatter_reduce_(0, frame + (v * n * n) + cell[:, ra] * n + cell[:, ca], depth * p + point, "amin")
    zbuf = zbuf.view(b, len(VIEWS) * n * n)
    hit = zbuf != _EMPTY
    winner = (torch.where(hit, zbuf % max(p, 1), 0) + torch.arange(b, device=dev)[:, None] * p).view(-1)  # of B P
    px = torch.cat([normalize_rgb(rgb.to(dev).reshape(-1, 3).index_select(0, winner)),
                    u_all.index_select(0, winner) * 2 - 1], -1).view(b, -1, 6)             # (B, 3 n^2, 6)
    px = torch.where(hit[..., None], px, torch.zeros((), device=dev))
    depth = torch.where(hit, (zbuf // max(p, 1)).float() / (DEPTH_LEVELS - 1), torch.full((), -1.0, device=dev))
    centres = (torch.arange(n, dtype=torch.float32, device=dev) + 0.5) / n * 2 - 1
    loc = torch.stack(torch.meshgrid(centres, centres, indexing="ij"), -1).reshape(1, n * n, 2)
    loc = loc.expand(b * len(VIEWS), -1, -1).reshape(b, len(VIEWS) * n * n, 2)
    out = torch.cat([px, depth[..., None], loc], -1).view(b, len(VIEWS), n, n, VIEW_CHANNELS)
    return out.permute(0, 1, 4, 2, 3).contiguous()


def view_coordinates(coord: torch.Tensor) -> torch.Tensor:
    """(..., 3) continuous lattice coordinates (cell i's centre at i; ``point_to_voxel_coordinate``)
    -> (..., 3, 2): the (row, column) pixel coordinates of the point in each view."""
    return torch.stack([coord[..., list(axes)] for _, axes, _ in VIEWS], -2)


def heatmap_target(coords: torch.Tensor, n: int, sigma: float, truncate: float) -> torch.Tensor:
    """(B, 3, 2) pixel coordinates -> (B, 3, n, n) Gaussian targets of std ``sigma`` pixels, zero
    beyond ``truncate`` sigmas, each view normalised to sum 1."""
    r = torch.arange(n, dtype=torch.float32, device=coords.device)
    c = coords.float()
    d2 = (r[:, None] - c[..., 0, None, None]) ** 2 + (r[None, :] - c[..., 1, None, None]) ** 2
    w = torch.exp(-d2 / (2 * sigma ** 2)) * (d2 <= (truncate * sigma) ** 2)
    return w / w.sum((-2, -1), keepdim=True).clamp(min=1e-12)


def heatmap_loss(heatmaps: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Softmax cross-entropy of each view's (B, 3, n, n) logits against its target, mean over views and batch."""
    logp = heatmaps.float().flatten(2).log_softmax(-1)
    return -(target.flatten(2) * logp).sum(-1).mean()


def lattice_readout(heatmaps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, n, n) logits -> (index (B, 3) long of the best n^3 lattice cell, scores (B, n, n, n)):
    each cell scored by the sum of the views' softmax probabilities at its projections."""
    b, v, n, _ = heatmaps.shape
    prob = heatmaps.float().flatten(2).softmax(-1).view(b, v, n, n)
    scores = None                                   # the planes broadcast: two n^3 sums, not three
    for i, (_, (ra, ca), _) in enumerate(VIEWS):
        shape = [b, 1, 1, 1]
        shape[1 + ra], shape[1 + ca] = n, n
        plane = prob[:, i].reshape(shape)
        scores = plane if scores is None else scores + plane
    return unflatten_voxel_index(scores.reshape(b, -1).argmax(1), n), scores


def zoom_bounds(centres: np.ndarray, size: float, bounds) -> np.ndarray:
    """(B, 3) world points -> (B, 6) cubes of side ``size`` around them, each moved inside the scene
    ``bounds``: the second stage sees what the first saw, and its lattice stays in the scene."""
    lo, hi = np.asarray(bounds[:3], np.float64), np.asarray(bounds[3:], np.float64)
    c = np.clip(np.asarray(centres, np.float64), lo + size / 2, hi - size / 2)
    return np.concatenate([c - size / 2, c + size / 2], -1)


def translation_loss(heatmaps: torch.Tensor, coord: torch.Tensor, cfg: RVTConfig) -> torch.Tensor:
    """:func:`heatmap_loss` of (B, 3, n, n) logits against the Gaussians at (B, 3) lattice coordinates."""
    target = heatmap_target(view_coordinates(coord), cfg.image_size, cfg.heatmap_sigma, cfg.heatmap_truncate)
    return heatmap_loss(heatmaps, target)


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------

def trim_language(tokens: torch.Tensor, mask: torch.Tensor | None):
    """(B, L, D) tokens and (B, L) mask cut after the batch's last valid token: the padding is
    masked out of attention, so only its cost goes (the view tokens' outputs are the same)."""
    if mask is None:
        return tokens, None
    mask = mask.to(torch.bool)
    valid = mask.any(0).nonzero()
    keep = int(valid[-1]) + 1 if len(valid) else 1
    return tokens[:, :keep], mask[:, :keep]


class HeatmapTransformer(nn.Module):
    """RVT's network up to its translation heatmaps (RVT-2's first stage with the zoom).
    ``forward(views, proprio, lang_tokens, lang_mask)`` returns ``heatmaps`` (B, 3, n, n) logits and
    their readout ``trans_index`` (B, 3) with its ``scores`` (B, n, n, n)."""

    def __init__(self, cfg: RVTConfig):
        super().__init__()
        self.cfg = cfg.validate()
        d, g, p, h = cfg.dim, cfg.grid_size, cfg.patch_size, cfg.decoder_channels
        self.patchify = nn.Conv2d(VIEW_CHANNELS, d, p, stride=p)
        self.view_pos = nn.Parameter(torch.randn(len(VIEWS), g * g, d) * 0.02)
        self.proprio = nn.Linear(cfg.proprio_dim, d) if cfg.proprio_dim else None
        self.lang_proj = nn.Linear(cfg.lang_dim, d)
        self.lang_pos = nn.Parameter(torch.randn(cfg.lang_tokens, d) * 0.02)
        heads = (d, None, cfg.heads, d // cfg.heads, cfg.ff_mult, 0.0)
        self.view_blocks = nn.ModuleList([Block(*heads) for _ in range(cfg.view_layers)])
        self.joint_blocks = nn.ModuleList([Block(*heads) for _ in range(cfg.joint_layers)])
        self.norm = nn.LayerNorm(d)
        self.upsample = nn.Linear(d, p * p * h)
        self.view_conv = nn.Conv2d(VIEW_CHANNELS, h, 1)
        self.heatmap = nn.Conv2d(h, 1, 1)

    def forward(self, views, proprio, lang_tokens, lang_mask=None):
        return _with_readout({"heatmaps": self.encode(views, proprio, lang_tokens, lang_mask)[1]})

    def encode(self, views, proprio, lang_tokens, lang_mask):
        """(token features (B, 3, D, g, g), heatmap logits (B, 3, n, n))."""
        cfg = self.cfg
        b, v, n, g, d = views.shape[0], len(VIEWS), cfg.image_size, cfg.grid_size, cfg.dim
        flat_views = views.flatten(0, 1)                                     # (B 3, 9, n, n)
        tok = self.patchify(flat_views).flatten(2).transpose(1, 2).reshape(b, v, g * g, d) + self.view_pos
        if self.proprio is not None:
            tok = tok + self.proprio(proprio.to(tok.dtype))[:, None, None, :]
        tok = tok.reshape(b * v, g * g, d)
        for block in self.view_blocks:
            tok = block(tok)
        lang_tokens, lang_mask = trim_language(lang_tokens, lang_mask)
        n_lang = lang_tokens.shape[1]
        lang = self.lang_proj(lang_tokens) + self.lang_pos[:n_lang]
        seq = torch.cat([lang.to(tok.dtype), tok.reshape(b, v * g * g, d)], 1)
        mask = None
        if lang_mask is not None:
            mask = torch.cat([lang_mask, lang_mask.new_ones(b, v * g * g)], 1)
        for block in self.joint_blocks:
            seq = block(seq, mask=mask)
        tok = self.norm(seq[:, n_lang:]).reshape(b * v, g * g, d)
        up = self.upsample(tok).transpose(1, 2).reshape(b * v, -1, g, g)
        up = F.pixel_shuffle(up, cfg.patch_size)                              # (B 3, h, n, n)
        fine = F.relu(up + self.view_conv(flat_views).to(up.dtype))
        heatmaps = self.heatmap(fine).view(b, v, n, n)
        features = tok.transpose(1, 2).reshape(b, v, d, g, g)
        return features, heatmaps


def _with_readout(out: dict) -> dict:
    """``out`` with the lattice readout of its ``heatmaps``: ``trans_index`` and ``scores`` (no grad)."""
    with torch.no_grad():
        out["trans_index"], out["scores"] = lattice_readout(out["heatmaps"])
    return out


class MultiViewTransformer(HeatmapTransformer):
    """RVT's network. ``forward(views, proprio, lang_tokens, lang_mask, point=None, rot_teacher=None)``
    returns ``heatmaps`` (B, 3, n, n) logits, ``rot`` (B, 3, bins), ``grip`` and ``collide`` (B, 2),
    the heads read at ``point`` (B, 3) lattice coordinates (training: the target's) or, when it is
    None, at the readout, returned as ``trans_index`` (B, 3) with its ``scores`` (B, n, n, n).
    ``rot_teacher`` (B, 3) bins: the roll and pitch the later rotation heads are conditioned on
    (teacher forcing); None: their own argmax. :meth:`act`: the action on point clouds."""

    def __init__(self, cfg: RVTConfig):
        super().__init__(cfg)
        bins, hid = cfg.rotation_bins, cfg.head_hidden
        self.head_mlp = nn.Sequential(nn.Linear(2 * len(VIEWS) * cfg.dim, hid), nn.ReLU(), nn.Linear(hid, hid),
                                      nn.ReLU())
        self.rot_heads = nn.ModuleList([nn.Linear(hid + i * bins, bins) for i in range(3)])
        self.grip = nn.Linear(hid, 2)
        self.collide = nn.Linear(hid, 2)

    def forward(self, views, proprio, lang_tokens, lang_mask=None, point=None, rot_teacher=None):
        features, heatmaps = self.encode(views, proprio, lang_tokens, lang_mask)
        out = {"heatmaps": heatmaps}
        if point is None:
            point = _with_readout(out)["trans_index"]
        out.update(self.action_heads(features, view_coordinates(point.float()), rot_teacher))
        return out

    @torch.no_grad()
    def act(self, points, rgb, bounds, proprio, lang_tokens, lang_mask, views=None) -> dict:
        """The action on (B, P, 3) clouds and their RGB in ``bounds`` (6 numbers or (B, 6));
        ``views``: their views, when already rendered. On the CPU: ``position`` (B, 3) float64
        world metres, the centre of the lattice cell ``trans_index`` (B, 3); ``rot_bins`` (B, 3),
        ``grip``, ``collide`` (B,) and the lattice ``scores`` (B, n, n, n)."""
        n = self.cfg.image_size
        out = self(render_views(points, rgb, bounds, n) if views is None else views, proprio, lang_tokens, lang_mask)
        index = out["trans_index"].cpu()
        return {"position": voxel_center(index.numpy(), bounds, n), "trans_index": index,
                "rot_bins": out["rot"].argmax(-1).cpu(), "grip": out["grip"].argmax(-1).cpu(),
                "collide": out["collide"].argmax(-1).cpu(), "scores": out["scores"].cpu()}

    def action_heads(self, features, coords, rot_teacher=None):
        """``rot``, ``grip``, ``collide`` from the (B, 3, D, g, g) features sampled at the point's
        (B, 3, 2) pixel coordinates (bilinear, on the token grid) and each view's max-pool."""
        b, v, d, g, _ = features.shape
        n = self.cfg.image_size
        grid = ((coords.flip(-1).float() + 0.5) / n * 2 - 1).reshape(b * v, 1, 1, 2)   # (x = column, y = row)
        flat = features.flatten(0, 1)
        local = F.grid_sample(flat, grid.to(flat.dtype), mode="bilinear", padding_mode="border", align_corners=False)
        pooled = features.amax(dim=(3, 4))
        h = self.head_mlp(torch.cat([local.reshape(b, v * d), pooled.reshape(b, v * d)], -1))
        bins = self.cfg.rotation_bins
        logits, given = [], []
        for axis, head in enumerate(self.rot_heads):
            logits.append(head(torch.cat([h, *given], -1)))
            chosen = rot_teacher[:, axis] if rot_teacher is not None else logits[-1].argmax(-1)
            given.append(F.one_hot(chosen.long(), bins).to(h.dtype))
        return {"rot": torch.stack(logits, 1), "grip": self.grip(h), "collide": self.collide(h)}


class CoarseToFineTransformer(nn.Module):
    """RVT-2's two stages, each its own weights: ``coarse`` (:class:`HeatmapTransformer`) on the
    views of the scene, ``fine`` (:class:`MultiViewTransformer`) on the views of a cube around a
    point. ``forward(views, fine_views, proprio, lang_tokens, lang_mask, point=None,
    rot_teacher=None)``: the fine stage's outputs (``point`` in the cube's lattice) and the coarse
    stage's ``coarse_heatmaps`` with their readout ``coarse_index``. :meth:`act` as
    :meth:`MultiViewTransformer.act`, its ``trans_index`` the acted position's cell of the scene's lattice."""

    def __init__(self, cfg: RVTConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.coarse = HeatmapTransformer(cfg)
        self.fine = MultiViewTransformer(cfg)

    def forward(self, views, fine_views, proprio, lang_tokens, lang_mask=None, point=None, rot_teacher=None):
        coarse = self.coarse(views, proprio, lang_tokens, lang_mask)
        out = self.fine(fine_views, proprio, lang_tokens, lang_mask, point, rot_teacher)
        return {**out, "coarse_heatmaps": coarse["heatmaps"], "coarse_index": coarse["trans_index"]}

    @torch.no_grad()
    def act(self, points, rgb, bounds, proprio, lang_tokens, lang_mask, views=None) -> dict:
        """Stage 1's readout over the scene ``bounds``, the cube around it, stage 2's action in it."""
        n = self.cfg.image_size
        views = render_views(points, rgb, bounds, n) if views is None else views
        coarse = self.coarse(views, proprio, lang_tokens, lang_mask)["trans_index"].cpu().numpy()
        cube = zoom_bounds(voxel_center(coarse, bounds, n), self.cfg.zoom.size, bounds)
        res = self.fine.act(points, rgb, cube, proprio, lang_tokens, lang_mask)
        res["trans_index"] = torch.from_numpy(point_to_voxel_index(res["position"], bounds, n))
        return res


# ----------------------------------------------------------------------------------------------
# The policy
# ----------------------------------------------------------------------------------------------

class RVTPolicy(PointCloudPolicy):
    """RVT in the closed loop: the model's ``act`` on the observed cloud (render the views, read
    the lattice point, then its heads; with the zoom, both stages)."""

    @torch.no_grad()
    def act_on_goal(self, cloud, proprio, goal: str) -> dict:
        pts, rgb = cloud
        tokens, mask = self.language(goal)
        self.model.eval()
        dev = next(self.model.parameters()).device
        bounds = tuple(float(x) for x in self.contract["scene_bounds"])
        res = self.model.act(pts[None].to(dev), rgb[None].to(dev), bounds, proprio.to(dev), tokens.to(dev),
                             mask.to(dev))
        quat = rotation_bins_to_quaternion(res["rot_bins"][0].numpy(),
                                           ActionSpace(rotation_bins=self.cfg.rotation_bins))
        return {"position": res["position"], "quaternion": quat[None], "gripper_open": res["grip"].numpy(),
                "ignore_collisions": res["collide"].numpy(), "trans_index": res["trans_index"],
                "rot_bins": res["rot_bins"], "q_trans": res["scores"]}


# ----------------------------------------------------------------------------------------------
# The method: trained on frames, each batch rendered after its augmentation
# ----------------------------------------------------------------------------------------------

def fused_clouds(b: dict, cameras) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each sample's fused point cloud (points (P, 3), RGB (P, 3)) of a frames batch ``b``."""
    return [fused_point_cloud(*([b[f"{c}_{k}"][s] for c in cameras]
                                for k in ("depth", "intrinsics", "extrinsics", "rgb"))) for s in range(len(b["index"]))]


def render_targets(points, rgb, positions: np.ndarray, bounds, cfg: RVTConfig, rng: np.random.Generator) -> dict:
    """The views and translation targets of clouds (B, P, 3) + RGB whose targets are at
    ``positions`` (B, 3) metres: ``views``, ``trans_coord`` and ``trans_index`` over the scene
    ``bounds``; with the zoom also ``fine_views``, ``fine_trans_coord`` and ``fine_bounds`` (B, 6)
    over each sample's cube, centred at its target plus a uniform offset of up to ``zoom.jitter``
    per axis (drawn from ``rng``), and the scene's ``bounds``."""
    n = cfg.image_size
    out = {"views": render_views(points, rgb, bounds, n),
           "trans_coord": torch.from_numpy(point_to_voxel_coordinate(positions, bounds, n).astype(np.float32)),
           "trans_index": torch.from_numpy(point_to_voxel_index(positions, bounds, n))}
    if cfg.zoom.size:
        cube = zoom_bounds(positions + rng.uniform(-cfg.zoom.jitter, cfg.zoom.jitter, positions.shape), cfg.zoom.size,
                           bounds)
        out |= {"fine_views": render_views(points, rgb, cube, n), "fine_bounds": torch.from_numpy(cube),
                "fine_trans_coord": torch.from_numpy(point_to_voxel_coordinate(positions, cube, n).astype(np.float32)),
                "bounds": tuple(bounds)}
    return out


class RVTMethod(FramesMethod):
    name, title = "rvt", "RVT"
    config_class, presets = RVTConfig, PRESETS

    def build(self, cfg):
        return CoarseToFineTransformer(cfg) if cfg.zoom.size else MultiViewTransformer(cfg)

    def model_config(self, preset, contract):
        cfg = super().model_config(preset, contract)
        lo, hi = np.asarray(contract["scene_bounds"][:3]), np.asarray(contract["scene_bounds"][3:])
        if cfg.zoom.size > float(np.min(hi - lo)):
            raise ArtifactError(f"RVTConfig.zoom.size ({cfg.zoom.size} m) exceeds the scene's smallest side "
                                f"({float(np.min(hi - lo))} m): use a smaller cube")
        return cfg

    def batch(self, data, indices, cfg, augment, rng):
        """The samples' fused clouds, each moved with its target by one SE(3) draw, rendered (with
        the zoom, also around the target: :func:`render_targets`); the target in lattice
        coordinates and its rotation bins."""
        b = data.batch(indices)
        poses = b["target_pose"].numpy()
        clouds, colours = [], []
        positions, quats = np.zeros((len(poses), 3)), np.zeros((len(poses), 4))
        for s, ((p, rgb), pose) in enumerate(zip(fused_clouds(b, data.cameras), poses)):
            pos, quat = pose[:3], pose[3:]
            if augment is not None:
                p, pos, quat, _ = augment_sample(p, pos, quat, rng, augment, data.bounds)
            clouds.append(p.float())
            colours.append(rgb)
            positions[s], quats[s] = pos, quat
        bins = quaternion_to_rotation_bins(quats, ActionSpace(rotation_bins=cfg.rotation_bins))
        return {**render_targets(torch.stack(clouds), torch.stack(colours), positions, data.bounds, cfg, rng),
                "proprio": b["proprio"], "lang_tokens": b["lang_tokens"], "lang_mask": b["lang_mask"],
                "rot_bins": torch.from_numpy(bins), "grip": b["gripper_open"], "collide": b["ignore_collisions"],
                "index": b["index"]}

    def losses(self, net, batch, cfg, device, autocast, channels_last):
        """The heatmap, rotation, gripper and collision losses; with the zoom the heatmaps are the
        fine stage's and the coarse stage's heatmap loss is added. ``acc_trans_1vox``: the acted
        cell within one of the target's on the scene's n^3 lattice (the zoom's fine readout too)."""
        zoom = bool(cfg.zoom.size)
        views = [batch[k].to(device) for k in (("views", "fine_views") if zoom else ("views",))]
        coord, rot_bins = batch["fine_trans_coord" if zoom else "trans_coord"].to(device), batch["rot_bins"].to(device)
        with autocast():
            out = net(*views, batch["proprio"].to(device), batch["lang_tokens"].to(device),
                      batch["lang_mask"].to(device), point=coord, rot_teacher=rot_bins)
        grip, collide = batch["grip"].to(device).long(), batch["collide"].to(device).long()
        res = {"loss_trans": translation_loss(out["heatmaps"], coord, cfg), "loss_rot": rotation_loss(out["rot"], rot_bins),
               "loss_grip": F.cross_entropy(out["grip"].float(), grip),
               "loss_collide": F.cross_entropy(out["collide"].float(), collide)}
        res["loss"] = res["loss_trans"] + res["loss_rot"] + res["loss_grip"] + res["loss_collide"]
        if zoom:
            res["loss_trans_coarse"] = translation_loss(out["coarse_heatmaps"], batch["trans_coord"].to(device), cfg)
            res["loss"] = res["loss"] + res["loss_trans_coarse"]
        with torch.no_grad():
            target = batch["trans_index"].to(device)
            index, _ = lattice_readout(out["heatmaps"])
            if zoom:                                   # the fine cell's centre on the scene's lattice
                n = cfg.image_size
                position = voxel_center(index.cpu().numpy(), batch["fine_bounds"].numpy(), n)
                index = torch.from_numpy(point_to_voxel_index(position, batch["bounds"], n)).to(device)
                res["acc_trans_coarse_1vox"] = ((out["coarse_index"] - target).abs().amax(-1) <= 1).float().mean()
            err = (index - target).abs()
            res["acc_trans_1vox"] = (err.amax(-1) <= 1).float().mean()
            res["trans_err_vox"] = err.float().norm(dim=-1).mean()
            res["acc_rot"] = (out["rot"].argmax(-1) == rot_bins).all(-1).float().mean()
            res["acc_grip"] = (out["grip"].argmax(-1) == grip).float().mean()
            res["acc_collide"] = (out["collide"].argmax(-1) == collide).float().mean()
        return res

    def policy(self, model, meta, no_language):
        return RVTPolicy(model, meta["data_contract"], no_language)


__all__ = ["HeatmapTransformer", "MultiViewTransformer", "CoarseToFineTransformer", "RVTPolicy", "RVTMethod", "VIEWS",
           "render_views", "view_coordinates", "heatmap_target", "heatmap_loss", "lattice_readout", "zoom_bounds",
           "translation_loss", "fused_clouds", "render_targets"]
