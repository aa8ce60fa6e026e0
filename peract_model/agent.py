"""PerAct's greedy agent: argmax of each Q-function (§3.3).

``act`` returns the discrete action and the raw Q-maps / logits (for visualisation);
``act_continuous`` converts it to poses with ``peract_data.actions`` (voxel centre, bin-centre
quaternion), imported lazily so this module has no hard dependency on the data package.
"""
from __future__ import annotations

from contextlib import nullcontext

import torch

from peract_model.losses import subvoxel_refine, unflatten_voxel_index
from peract_model.perceiver import PerceiverActor


class PerActAgent:
    """Wraps a :class:`PerceiverActor`; ``act`` runs it in eval mode without grad (and restores
    the previous train/eval mode). ``autocast_dtype`` (e.g. ``torch.bfloat16``) runs the forward
    under CPU/CUDA autocast."""

    def __init__(self, model: PerceiverActor, autocast_dtype: torch.dtype | None = None):
        self.model = model
        self.cfg = model.cfg
        self.autocast_dtype = autocast_dtype

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def q_values(self, voxels, proprio, lang_tokens, lang_mask=None) -> dict[str, torch.Tensor]:
        """The model's raw outputs (float32), in eval mode."""
        was_training = self.model.training
        self.model.eval()
        dev = self.device
        ctx = (torch.autocast(dev.type, dtype=self.autocast_dtype) if self.autocast_dtype
               else nullcontext())
        try:
            with ctx:
                out = self.model(voxels.to(dev), proprio.to(dev), lang_tokens.to(dev),
                                 None if lang_mask is None else lang_mask.to(dev))
        finally:
            self.model.train(was_training)
        return {k: v.float() for k, v in out.items()}

    @torch.no_grad()
    def act(self, voxels, proprio, lang_tokens, lang_mask=None) -> dict[str, torch.Tensor]:
        """Greedy discrete action for a batch.

        Returns
          ``trans_index`` (B, 3) long, voxel (i, j, k), i along x (``peract_data.voxels``);
          ``trans_coord`` (B, 3) float, the position in voxel coordinates (voxel i's centre at i):
          the index itself, or its sub-voxel refinement when ``cfg.subvoxel_sigma`` > 0;
          ``rot_bins`` (B, 3) long, Euler bins (roll, pitch, yaw) (``peract_data.actions``);
          ``grip`` (B,) long, 1 = open; ``collide`` (B,) long, 1 = ignore collisions;
          ``q_trans`` (B, N, N, N), ``rot_logits`` (B, 3, bins), ``grip_logits`` (B, 2),
          ``collide_logits`` (B, 2) — float32 raw Q-values.
        """
        out = self.q_values(voxels, proprio, lang_tokens, lang_mask)
        q = out["trans"][:, 0]
        b, n = q.shape[0], q.shape[-1]
        trans_index = unflatten_voxel_index(q.reshape(b, -1).argmax(dim=1), n)
        sigma = float(self.cfg.subvoxel_sigma)
        coord = subvoxel_refine(q, trans_index, sigma) if sigma > 0 else trans_index.float()
        return {
            "trans_index": trans_index,
            "trans_coord": coord,
            "rot_bins": out["rot"].argmax(dim=-1),
            "grip": out["grip"].argmax(dim=-1),
            "collide": out["collide"].argmax(dim=-1),
            "q_trans": q,
            "rot_logits": out["rot"],
            "grip_logits": out["grip"],
            "collide_logits": out["collide"],
        }

    def action_space(self, bounds=None):
        """``peract_data.actions.ActionSpace`` matching the model (voxel_size, rotation_bins);
        ``bounds`` defaults to the scene bounds of ``peract_data``."""
        from peract_data.actions import ActionSpace  # lazy: optional dependency
        kw = {} if bounds is None else {"bounds": tuple(float(x) for x in bounds)}
        return ActionSpace(voxel_size=self.cfg.voxel_size, rotation_bins=self.cfg.rotation_bins, **kw)

    @torch.no_grad()
    def act_continuous(self, voxels, proprio, lang_tokens, lang_mask=None, bounds=None,
                       space=None) -> dict:
        """``act`` plus the continuous poses (numpy): ``position`` (B, 3) metres = voxel centre
        (or, with ``cfg.subvoxel_sigma`` > 0, the refined position within the argmax voxel),
        ``quaternion`` (B, 4) xyzw of the bin centres (w >= 0), ``gripper_open`` (B,) and
        ``ignore_collisions`` (B,) int; and ``discrete``: list of ``DiscreteAction``.

        ``bounds`` (xmin, ymin, zmin, xmax, ymax, zmax) must be the bounds the voxel grid was
        built with (default: ``peract_data``'s scene bounds), or pass ``space`` directly.
        """
        import numpy as np
        from peract_data.actions import DiscreteAction, continuous  # lazy: optional dependency
        from peract_data.voxels import voxel_center

        space = space if space is not None else self.action_space(bounds)
        if space.voxel_size != self.cfg.voxel_size or space.rotation_bins != self.cfg.rotation_bins:
            raise ValueError(f"action space ({space.voxel_size}^3, {space.rotation_bins} bins) does not "
                             f"match the model ({self.cfg.voxel_size}^3, {self.cfg.rotation_bins} bins)")
        res = self.act(voxels, proprio, lang_tokens, lang_mask)
        t = res["trans_index"].cpu().numpy()
        # voxel coordinates -> metres: the voxel centre, or the refined point inside the voxel
        pos = voxel_center(res["trans_coord"].cpu().double().numpy(), space.bounds, space.voxel_size)
        r = res["rot_bins"].cpu().numpy()
        g = res["grip"].cpu().numpy()
        c = res["collide"].cpu().numpy()
        discrete = [DiscreteAction(tuple(int(v) for v in t[i]), tuple(int(v) for v in r[i]), int(g[i]), int(c[i]))
                    for i in range(t.shape[0])]
        quat = np.stack([continuous(a, space)[1] for a in discrete])
        res.update(position=pos, quaternion=quat, gripper_open=g.astype(np.int64),
                   ignore_collisions=c.astype(np.int64), discrete=discrete)
        return res


__all__ = ["PerActAgent"]
