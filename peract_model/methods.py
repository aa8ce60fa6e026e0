"""The registry of methods ``peract train --method NAME`` trains and ``peract eval`` evaluates, in the
paper's Table 1 order: ``image_bc_cnn``, ``image_bc_vit``, ``c2farm_bc``, ``peract``.

A method names its network class and config presets (``peract_model.presets``), the artifact it
trains on (PerAct: ``voxels``; the baselines: ``frames``, from which each builds its own input when a
batch is drawn), its loss and its closed-loop policy. The training loop (``stages.train``),
checkpoints, data contract, resume, evaluation and results files are the same for every method.

    method = get_method("c2farm_bc")
    data = method.open_data("runs/frames"); cfg = method.model_config("cpu", method.contract(data))
    model = method.build(cfg)
    batch = method.batch(data, indices, cfg, augment, rng)        # one training batch
    losses = method.losses(model, batch, train_config, device, autocast)   # losses["loss"].backward()
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import torch

from peract_data.errors import ArtifactError

PAPER_ORDER = ("image_bc_cnn", "image_bc_vit", "c2farm_bc", "peract")
"""Table 1's rows (PerAct w/o Lang is PerAct evaluated with ``--no-language``, before PerAct)."""


class Method:
    """How one method plugs into the shared training loop and evaluation."""

    name: str = ""
    title: str = ""
    """Its row in the results tables (the paper's name)."""
    data_kind: str = ""
    """The artifact kind it trains on, and the stage that writes it."""
    data_stage: str = ""

    @property
    def presets(self) -> dict:
        raise NotImplementedError

    def preset(self, name: str):
        if name not in self.presets:
            raise ArtifactError(f"unknown model preset {name!r} for --method {self.name}; known: "
                                f"{', '.join(sorted(self.presets))}")
        return self.presets[name]

    def config_from_dict(self, d: dict):
        raise NotImplementedError

    def build(self, cfg) -> torch.nn.Module:
        raise NotImplementedError

    def open_data(self, path, device=None):
        """The training data at ``path``; ``device``: where the training runs (a hint: the data may
        be placed there)."""
        raise NotImplementedError

    def contract(self, data) -> dict:
        raise NotImplementedError

    def model_config(self, preset: str, contract: dict):
        """The preset fitted to the data contract (language width, image size...); ArtifactError when
        the data cannot feed it."""
        raise NotImplementedError

    def batch(self, data, indices: np.ndarray, cfg, augment, rng: np.random.Generator) -> dict:
        """One training batch: the model's inputs and targets, augmented with ``augment`` (an
        ``AugmentConfig`` or None) drawing from ``rng``; ``lang_tokens`` and ``lang_mask`` among them."""
        raise NotImplementedError

    def losses(self, net, batch: dict, config, device, autocast: Callable) -> dict[str, torch.Tensor]:
        """Forward (under ``autocast()``) and loss: ``loss`` with grad and detached metrics."""
        raise NotImplementedError

    def policy(self, model, meta: dict, no_language: bool):
        """The closed-loop policy of a loaded checkpoint (``peract_model.policy.GoalPolicy``)."""
        raise NotImplementedError


# ----------------------------------------------------------------------------------------------
# PerAct
# ----------------------------------------------------------------------------------------------

class PerActMethod(Method):
    name, title, data_kind, data_stage = "peract", "PerAct (peract)", "voxels", "voxelize"

    @property
    def presets(self):
        from peract_model.presets import MODEL_PRESETS

        return MODEL_PRESETS

    def config_from_dict(self, d):
        from peract_model.perceiver import PerceiverConfig

        return PerceiverConfig.from_dict(d)

    def build(self, cfg):
        from peract_model.perceiver import PerceiverActor

        return PerceiverActor(cfg)

    def open_data(self, path, device=None):
        from peract_data.dataset import VoxelShards

        return VoxelShards(path, device=device)

    def contract(self, data):
        from peract_model.checkpoint import data_contract

        return data_contract(data)

    def model_config(self, preset, contract):
        cfg = self.preset(preset)
        if cfg.voxel_size != contract["voxel_size"]:
            raise ArtifactError(f"model {preset!r} expects {cfg.voxel_size}^3 voxels but the shards have "
                                f"{contract['voxel_size']}^3; voxelize with --voxel-size {cfg.voxel_size} "
                                f"--patch-size {cfg.patch_size} (or --recipe with this model)")
        return cfg.replace(lang_dim=contract["language_dim"], episode_length=contract["episode_length"])

    def batch(self, data, indices, cfg, augment, rng):
        return data.batch(indices, augment=augment, rng=rng)

    def losses(self, net, batch, config, device, autocast):
        from peract_data.dataset import loss_targets
        from peract_model import losses as L

        voxels = batch["voxels"].to(device)
        if config.channels_last:
            voxels = voxels.contiguous(memory_format=torch.channels_last_3d)
        with autocast():
            out = net(voxels, batch["proprio"].to(device), batch["lang_tokens"].to(device),
                      batch["lang_mask"].to(device))
        return L.peract_loss(out, {k: v.to(device) for k, v in loss_targets(batch).items()},
                             trans_sigma=config.trans_label_sigma, rot_sigma=config.rot_label_sigma,
                             subvoxel=config.subvoxel_targets)

    def policy(self, model, meta, no_language):
        from peract_model.policy import PerActPolicy, subvoxel_sigma_of

        return PerActPolicy(model, contract=meta["data_contract"], no_language=no_language,
                            subvoxel_sigma=subvoxel_sigma_of(meta.get("train_config", {})))


# ----------------------------------------------------------------------------------------------
# The baselines: trained on frames
# ----------------------------------------------------------------------------------------------

class _FramesMethod(Method):
    data_kind, data_stage = "frames", "frames"

    def open_data(self, path, device=None):
        from peract_data.frames import FrameSamples

        return FrameSamples(path)

    def contract(self, data):
        from peract_data.frames import frames_contract

        return frames_contract(data)

    def _fit(self, cfg, **changes):
        try:
            return dataclasses.replace(cfg, **changes).validate()
        except ValueError as e:
            raise ArtifactError(str(e)) from None


class ImageBCMethod(_FramesMethod):
    def __init__(self, name: str, title: str, vit: bool):
        self.name, self.title, self.vit = name, title, vit

    @property
    def presets(self):
        from peract_model import presets

        return presets.IMAGE_BC_VIT_PRESETS if self.vit else presets.IMAGE_BC_CNN_PRESETS

    def config_from_dict(self, d):
        from peract_model.baselines.image_bc import ImageBCCNNConfig, ImageBCViTConfig

        return (ImageBCViTConfig if self.vit else ImageBCCNNConfig).from_dict(d)

    def build(self, cfg):
        from peract_model.baselines.image_bc import ImageBCCNN, ImageBCViT

        return (ImageBCViT if self.vit else ImageBCCNN)(cfg)

    def model_config(self, preset, contract):
        cfg = self.preset(preset)
        if cfg.camera not in contract["cameras"]:
            raise ArtifactError(f"{self.title} sees the {cfg.camera} camera but the frames hold "
                                f"{', '.join(contract['cameras'])}; rerun peract frames with --cameras {cfg.camera}")
        return self._fit(cfg, lang_dim=contract["language_dim"], image_size=contract["image_size"])

    def batch(self, data, indices, cfg, augment, rng):
        from peract_data.observation import image_observation
        from peract_model.baselines.image_bc import action_targets

        b = data.batch(indices, cameras=[cfg.camera])
        c = cfg.camera
        image = image_observation(b[f"{c}_rgb"], b[f"{c}_depth"], b[f"{c}_intrinsics"], b[f"{c}_extrinsics"],
                                  data.bounds)
        return {"image": image, "proprio": b["proprio"], "lang_tokens": b["lang_tokens"], "lang_mask": b["lang_mask"],
                "target": action_targets(b["target_pose"], b["gripper_open"], b["ignore_collisions"], data.bounds),
                "bounds": data.bounds, "index": b["index"]}

    def losses(self, net, batch, config, device, autocast):
        from peract_model.baselines.image_bc import image_bc_loss

        with autocast():
            pred = net(batch["image"].to(device), batch["proprio"].to(device), batch["lang_tokens"].to(device),
                       batch["lang_mask"].to(device))
        return image_bc_loss(pred, batch["target"].to(device), batch["bounds"])

    def policy(self, model, meta, no_language):
        from peract_model.baselines.image_bc import ImageBCPolicy

        return ImageBCPolicy(model, contract=meta["data_contract"], no_language=no_language)


class C2FARMMethod(_FramesMethod):
    name, title = "c2farm_bc", "C2F-ARM-BC"

    @property
    def presets(self):
        from peract_model.presets import C2FARM_PRESETS

        return C2FARM_PRESETS

    def config_from_dict(self, d):
        from peract_model.baselines.c2farm import C2FARMConfig

        return C2FARMConfig.from_dict(d)

    def build(self, cfg):
        from peract_model.baselines.c2farm import C2FARMBC

        return C2FARMBC(cfg)

    def model_config(self, preset, contract):
        return self._fit(self.preset(preset), lang_dim=contract["language_dim"],
                         rotation_bins=contract["rotation_bins"])

    def batch(self, data, indices, cfg, augment, rng):
        """Every level's grid, centred (after the first) on the previous level's voxel holding the
        target; targets in each level's own voxel coordinates."""
        from peract_data.actions import ActionSpace, quaternion_to_rotation_bins
        from peract_data.augmentation import augment_sample
        from peract_data.voxels import point_to_voxel_coordinate, point_to_voxel_index, points_from_cameras
        from peract_model.baselines.c2farm import level_bounds, next_centre, voxel_grid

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

    def losses(self, net, batch, config, device, autocast):
        from peract_model import losses as L

        fmt = torch.channels_last_3d if config.channels_last else torch.contiguous_format
        with autocast():
            out = net([g.to(device).contiguous(memory_format=fmt) for g in batch["grids"]], batch["proprio"].to(device),
                      batch["lang_tokens"].to(device), batch["lang_mask"].to(device))
        last = len(batch["grids"]) - 1
        t = {k: batch[k].to(device) for k in ("rot_bins", "grip", "collide")}
        fine = L.peract_loss({"trans": out[f"trans{last}"], "rot": out["rot"], "grip": out["grip"],
                              "collide": out["collide"]},
                             {**t, "trans_index": batch[f"trans_index{last}"].to(device),
                              "trans_coord": batch[f"trans_coord{last}"].to(device)},
                             trans_sigma=config.trans_label_sigma, rot_sigma=config.rot_label_sigma,
                             subvoxel=config.subvoxel_targets)
        res = dict(fine)
        res[f"loss_trans{last}"] = fine["loss_trans"]
        for i in range(last):
            logits, n = L._trans_logits(out[f"trans{i}"])
            target = batch[f"trans_index{i}"].to(device)
            centre = batch[f"trans_coord{i}"].to(device) if config.subvoxel_targets else None
            li = L.soft_translation_loss(logits, L.flat_voxel_index(target, n), n, config.trans_label_sigma, centre)
            res[f"loss_trans{i}"] = li
            res["loss"] = res["loss"] + li
            res["loss_trans"] = res["loss_trans"] + li
            with torch.no_grad():
                err = (L.unflatten_voxel_index(logits.argmax(1), n) - target).abs().amax(-1)
                res[f"acc_trans{i}_1vox"] = (err <= 1).float().mean()
        return res

    def policy(self, model, meta, no_language):
        from peract_model.baselines.c2farm import C2FARMPolicy

        return C2FARMPolicy.from_meta(model, meta, no_language)


METHODS: dict[str, Method] = {m.name: m for m in (
    ImageBCMethod("image_bc_cnn", "Image-BC (CNN)", vit=False), ImageBCMethod("image_bc_vit", "Image-BC (ViT)", vit=True),
    C2FARMMethod(), PerActMethod())}


def get_method(name: str) -> Method:
    """The registered method ``name``; ArtifactError listing the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ArtifactError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None


def method_title(name: str, no_language: bool = False) -> str:
    """The results-table row of ``name`` (``PerAct w/o Lang`` for PerAct without language)."""
    if name == "peract" and no_language:
        return "PerAct w/o Lang"
    return get_method(name).title + (" w/o Lang" if no_language else "")


def count_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["METHODS", "PAPER_ORDER", "Method", "get_method", "method_title", "count_parameters"]
