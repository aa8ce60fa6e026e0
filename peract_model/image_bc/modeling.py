"""Image-BC (CNN) and Image-BC (ViT): the paper's image-to-action baselines (§4.1, like BC-Z).

Both read one camera's RGB-D image as RGB plus the world point map of its depth
(``peract_data.observation.image_observation``, the reference's rgb + point-cloud inputs), tile the
proprio over the feature map, condition on the goal with FiLM and regress the next keyframe's
continuous action with a mean squared error (the reference's loss)::

    action (9) = position scaled to [-1, 1] over the scene bounds (3), quaternion xyzw (4),
                 gripper open (1), ignore collisions (1)

The quaternion target is kept on the hemisphere of the top-down grasp (x >= 0) and normalised when
decoded; the flags are thresholded at 0.5.

CNN (``bc_lang``): RGB and point map each through a 5x5 conv (siamese streams), a 1x1 fusion conv,
three FiLM-conditioned 3x3 stride-2 convs, a global max-pool and an MLP.
ViT (``vit_bc_lang``): the 6-channel image cut into patches, a pre-norm transformer, its patch
tokens as a feature map, three FiLM-conditioned 1x1 convs, a global max-pool and an MLP.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peract_data.actions import ActionSpace, quaternion_to_rotation_bins
from peract_data.errors import ArtifactError
from peract_data.frames import FrameSamples, frames_contract
from peract_data.observation import EPISODE_LENGTH, image_observation, proprio_vector
from peract_model.attention import Block
from peract_model.image_bc.config import CNN_PRESETS, VIT_PRESETS, ImageBCCNNConfig, ImageBCViTConfig
from peract_model.layers import film, masked_mean
from peract_model.method import Method, fit_config
from peract_model.policy import GoalPolicy

ACTION_DIM = 9
TOP_DOWN = (1.0, 0.0, 0.0, 0.0)
"""xyzw of the top-down grasp: the regressed quaternion keeps a non-negative dot product with it
(w >= 0, the usual rule, flips the sign of every top-down target, whose w is ~0, at random)."""


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths, widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _tile(proprio: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``x`` (B, C, H, W) with the proprio vector tiled over it as extra channels."""
    b, _, h, w = x.shape
    return torch.cat([x, proprio.to(x.dtype)[:, :, None, None].expand(b, proprio.shape[1], h, w)], dim=1)


class _FiLMHead(nn.Module):
    """FiLM-conditioned convs on a feature map, a global max-pool and the action MLP."""

    def __init__(self, in_channels: int, filters, kernel: int, stride: int, fc, lang_dim: int):
        super().__init__()
        chans = [in_channels, *filters]
        self.convs = nn.ModuleList([nn.Conv2d(a, b, kernel, stride, padding=kernel // 2)
                                    for a, b in zip(chans, chans[1:])])
        self.films = nn.ModuleList([nn.Linear(lang_dim, 2 * b) for b in filters])
        self.mlp = _mlp([filters[-1], *fc, ACTION_DIM])

    def forward(self, x, goal):
        for conv, lin in zip(self.convs, self.films):
            x = F.relu(film(conv(x), lin(goal).to(x.dtype)))
        return self.mlp(x.amax(dim=(2, 3)))


def _init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_uniform_(m.weight, nonlinearity="relu")
            nn.init.zeros_(m.bias)


class ImageBCCNN(nn.Module):
    """Image-BC (CNN). ``forward(image (B, 6, H, W), proprio (B, 4), lang_tokens, lang_mask)`` ->
    (B, 9) action (module docstring)."""

    def __init__(self, cfg: ImageBCCNNConfig):
        super().__init__()
        self.cfg = cfg.validate()
        s, k = cfg.stem_channels, cfg.stem_kernel
        self.rgb_stem = nn.Conv2d(3, s, k, padding=k // 2)
        self.xyz_stem = nn.Conv2d(3, s, k, padding=k // 2)
        self.fuse = nn.Conv2d(2 * s, s, 1)
        self.head = _FiLMHead(s + cfg.proprio_dim, cfg.filters, 3, 2, cfg.fc, cfg.lang_dim)
        _init(self)
        for lin in self.head.films:                    # FiLM starts as the identity
            nn.init.trunc_normal_(lin.weight, std=0.02)
        nn.init.trunc_normal_(self.head.mlp[-1].weight, std=1e-3)   # starts near the zero action

    def forward(self, image, proprio, lang_tokens, lang_mask=None):
        goal = masked_mean(lang_tokens, lang_mask)
        x = torch.cat([F.relu(self.rgb_stem(image[:, :3])), F.relu(self.xyz_stem(image[:, 3:]))], dim=1)
        return self.head(_tile(proprio, F.relu(self.fuse(x))), goal)


class ImageBCViT(nn.Module):
    """Image-BC (ViT). ``forward`` as :class:`ImageBCCNN`."""

    def __init__(self, cfg: ImageBCViTConfig):
        super().__init__()
        self.cfg = cfg.validate()
        n = (cfg.image_size // cfg.patch_size) ** 2
        self.patchify = nn.Conv2d(6, cfg.dim, cfg.patch_size, stride=cfg.patch_size)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos = nn.Parameter(torch.zeros(1, n + 1, cfg.dim))
        self.emb_dropout = nn.Dropout(cfg.emb_dropout)
        self.layers = nn.ModuleList([Block(cfg.dim, None, cfg.heads, cfg.head_dim, cfg.ff_mult, cfg.dropout)
                                     for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.dim)
        self.head = _FiLMHead(cfg.dim + cfg.proprio_dim, cfg.filters, 1, 1, cfg.fc, cfg.lang_dim)
        _init(self.head)
        for lin in self.head.films:
            nn.init.trunc_normal_(lin.weight, std=0.02)
        nn.init.trunc_normal_(self.head.mlp[-1].weight, std=1e-3)   # starts near the zero action
        for p in (self.cls, self.pos):
            nn.init.trunc_normal_(p, std=0.02)

    def forward(self, image, proprio, lang_tokens, lang_mask=None):
        goal = masked_mean(lang_tokens, lang_mask)
        x = self.patchify(image)                                        # (B, dim, g, g)
        b, d, g, _ = x.shape
        x = torch.cat([self.cls.expand(b, -1, -1).to(x.dtype), x.flatten(2).transpose(1, 2)], dim=1)
        x = self.emb_dropout(x + self.pos.to(x.dtype))
        for layer in self.layers:
            x = layer(x)
        x = self.norm(x)[:, 1:].transpose(1, 2).reshape(b, d, g, g)   # the patch tokens as a map
        return self.head(_tile(proprio, x), goal)


# ----------------------------------------------------------------------------------------------
# Targets, loss, decoding
# ----------------------------------------------------------------------------------------------

def action_targets(target_pose: torch.Tensor, gripper_open, ignore_collisions, bounds) -> torch.Tensor:
    """(B, 9) float32 regression targets from the continuous target pose (B, 7) and the flags."""
    pose = torch.as_tensor(target_pose, dtype=torch.float64)
    lo = torch.tensor(bounds[:3], dtype=torch.float64)
    hi = torch.tensor(bounds[3:], dtype=torch.float64)
    pos = (pose[:, :3] - lo) / (hi - lo) * 2 - 1
    quat = F.normalize(pose[:, 3:], dim=-1)
    quat = torch.where((quat @ torch.tensor(TOP_DOWN, dtype=torch.float64) < 0)[:, None], -quat, quat)
    flags = torch.stack([torch.as_tensor(gripper_open), torch.as_tensor(ignore_collisions)], -1).double()
    return torch.cat([pos, quat, flags], dim=-1).float()


def image_bc_loss(pred: torch.Tensor, target: torch.Tensor, bounds) -> dict[str, torch.Tensor]:
    """The reference's MSE over the 9 action values (``loss``), its parts (``loss_pos``, ``loss_rot``:
    the quaternion, ``loss_grip``, ``loss_collide``; means over their values) and metrics:
    ``pos_err_cm`` (Euclidean), ``rot_err_deg`` (geodesic, of the normalised quaternion),
    ``acc_grip``, ``acc_collide``."""
    pred = pred.float()
    sq = (pred - target) ** 2
    out = {"loss": sq.mean(), "loss_pos": sq[:, :3].mean(), "loss_rot": sq[:, 3:7].mean(),
           "loss_grip": sq[:, 7].mean(), "loss_collide": sq[:, 8].mean()}
    with torch.no_grad():
        scale = (torch.tensor(bounds[3:]) - torch.tensor(bounds[:3])).float().to(pred.device) / 2
        out["pos_err_cm"] = (((pred[:, :3] - target[:, :3]) * scale).norm(dim=-1) * 100).mean()
        dot = (F.normalize(pred[:, 3:7], dim=-1) * target[:, 3:7]).sum(-1).abs().clamp(max=1)
        out["rot_err_deg"] = torch.rad2deg(2 * torch.acos(dot)).mean()
        out["acc_grip"] = ((pred[:, 7] > 0.5) == (target[:, 7] > 0.5)).float().mean()
        out["acc_collide"] = ((pred[:, 8] > 0.5) == (target[:, 8] > 0.5)).float().mean()
    return out


def decode_action(pred: torch.Tensor, bounds) -> dict[str, np.ndarray]:
    """(B, 9) network output -> ``position`` (B, 3) metres inside the bounds, unit ``quaternion``
    (B, 4) xyzw with w >= 0, ``gripper_open`` and ``ignore_collisions`` (B,) int."""
    p = pred.detach().double().cpu()
    lo, hi = torch.tensor(bounds[:3]).double(), torch.tensor(bounds[3:]).double()
    pos = lo + (p[:, :3].clamp(-1, 1) + 1) / 2 * (hi - lo)
    q = F.normalize(p[:, 3:7], dim=-1)
    q = torch.where(q[:, 3:4] < 0, -q, q)
    return {"position": pos.numpy(), "quaternion": q.numpy(), "gripper_open": (p[:, 7] > 0.5).long().numpy(),
            "ignore_collisions": (p[:, 8] > 0.5).long().numpy()}


class ImageBCPolicy(GoalPolicy):
    """Image-BC in the closed loop: observes its one camera as the frames stage stored it."""

    def __init__(self, model: nn.Module, *, contract: dict, no_language: bool = False):
        super().__init__(contract, no_language)
        self.model = model
        self.cfg = model.cfg

    def observe(self, images: dict, gripper_open: bool, finger_positions, step: int):
        im = images[self.cfg.camera]
        obs = image_observation(im.rgb[None], im.depth[None], im.intrinsics[None], im.extrinsics[None],
                                self.contract["scene_bounds"])
        proprio = proprio_vector(gripper_open, finger_positions, step, int(self.contract.get("episode_length", EPISODE_LENGTH)))
        return obs, torch.from_numpy(proprio)[None], None

    @torch.no_grad()
    def act_on_goal(self, obs, proprio, goal: str) -> dict:
        tokens, mask = self.language(goal)
        self.model.eval()
        dev = next(self.model.parameters()).device      # the network's device; decoding on the CPU
        pred = self.model(obs.to(dev), proprio.to(dev), tokens.to(dev), None if mask is None else mask.to(dev))
        pred = pred.float().cpu()
        out = decode_action(pred, self.contract["scene_bounds"])
        bins = quaternion_to_rotation_bins(out["quaternion"], ActionSpace(rotation_bins=self.contract["rotation_bins"]))
        return {**out, "rot_bins": torch.from_numpy(bins), "action": pred.float()}


# ----------------------------------------------------------------------------------------------
# The method: trained on frames, each batch built into its one camera's image
# ----------------------------------------------------------------------------------------------

class ImageBCMethod(Method):
    data_kind, data_stage = "frames", "frames"

    def __init__(self, name: str, title: str, vit: bool):
        self.name, self.title, self.vit = name, title, vit
        self.config_class = ImageBCViTConfig if vit else ImageBCCNNConfig
        self.presets = VIT_PRESETS if vit else CNN_PRESETS

    def build(self, cfg):
        return (ImageBCViT if self.vit else ImageBCCNN)(cfg)

    def open_data(self, path, device=None):
        return FrameSamples(path)

    def contract(self, data):
        return frames_contract(data)

    def model_config(self, preset, contract):
        cfg = self.preset(preset)
        if cfg.camera not in contract["cameras"]:
            raise ArtifactError(f"{self.title} sees the {cfg.camera} camera but the frames hold "
                                f"{', '.join(contract['cameras'])}; rerun peract frames with --cameras {cfg.camera}")
        return fit_config(cfg, lang_dim=contract["language_dim"], image_size=contract["image_size"])

    def batch(self, data, indices, cfg, augment, rng):
        b = data.batch(indices, cameras=[cfg.camera])
        c = cfg.camera
        image = image_observation(b[f"{c}_rgb"], b[f"{c}_depth"], b[f"{c}_intrinsics"], b[f"{c}_extrinsics"],
                                  data.bounds)
        return {"image": image, "proprio": b["proprio"], "lang_tokens": b["lang_tokens"], "lang_mask": b["lang_mask"],
                "target": action_targets(b["target_pose"], b["gripper_open"], b["ignore_collisions"], data.bounds),
                "bounds": data.bounds, "index": b["index"]}

    def losses(self, net, batch, cfg, device, autocast, channels_last):
        with autocast():
            pred = net(batch["image"].to(device), batch["proprio"].to(device), batch["lang_tokens"].to(device),
                       batch["lang_mask"].to(device))
        return image_bc_loss(pred, batch["target"].to(device), batch["bounds"])

    def policy(self, model, meta, no_language):
        return ImageBCPolicy(model, contract=meta["data_contract"], no_language=no_language)


__all__ = ["ImageBCCNN", "ImageBCViT", "ImageBCPolicy", "ImageBCMethod", "action_targets", "image_bc_loss",
           "decode_action", "ACTION_DIM"]
