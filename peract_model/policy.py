"""The PerAct policy: observe -> act -> decode, greedy over each Q-function (§3.3).

``PerActPolicy`` wraps a :class:`PerceiverActor`: ``act`` returns the discrete action with the
raw Q-maps and logits; ``act_continuous`` decodes it into poses (the voxel centre, or with
sub-voxel decoding a position within the argmax voxel; bin-centre quaternions). Loaded from a
checkpoint it also encodes goals and observes rendered cameras exactly as the voxelize stage did.
"""
from __future__ import annotations

import os
from contextlib import nullcontext

import numpy as np
import torch

from peract_model.losses import _box_cells, _gaussian_offsets, unflatten_voxel_index
from peract_model.perceiver import PerceiverActor


def subvoxel_sigma_of(train_config: dict) -> float:
    """Sub-voxel decoding of a model trained with ``train_config``: the std of its Gaussian
    translation targets when they were centred on the continuous target, else 0 (voxel centres)."""
    return float(train_config.get("trans_label_sigma", 0.0)) if train_config.get("subvoxel_targets") else 0.0


class GoalPolicy:
    """What every method's policy shares (``stages.evaluate`` drives them all the same way): the
    checkpoint's data contract and the goal's language features, encoded once per goal. A policy
    adds ``observe(images, gripper_open, finger_positions, step) -> (observation, proprio,
    sparse voxels or None)`` and ``act_on_goal(observation, proprio, goal) -> dict`` with
    ``position`` (1, 3), ``quaternion`` (1, 4) xyzw, ``gripper_open``, ``ignore_collisions`` (1,),
    and where the method has them ``trans_index``, ``rot_bins``, ``q_trans``."""

    def __init__(self, contract: dict | None, no_language: bool):
        self.contract = contract
        self.no_language = no_language
        self.meta: dict = {}
        self._encoder = None
        self._lang: dict[str, tuple] = {}

    @property
    def encoder(self):
        """The contract's language encoder, loaded on first use: workers handed the goal
        features (:meth:`language` with ``features``) never load it."""
        if self._encoder is None:
            from peract_data.language import get_encoder

            self._encoder = get_encoder(self.contract["language_encoder"])
        return self._encoder

    def language(self, goal: str, features: tuple | None = None):
        """(tokens (1, L, D), mask (1, L)) of ``goal``; ``features``: the encoder's (tokens, mask)
        for it when already computed. With ``no_language``: one neutral token, as in training."""
        if goal not in self._lang:
            tokens, mask = features if features is not None else self.encoder.encode([goal])[:2]
            tokens, mask = torch.from_numpy(np.asarray(tokens, np.float32)), torch.from_numpy(np.asarray(mask, bool))
            if self.no_language:
                tokens, mask = torch.zeros_like(tokens), torch.zeros_like(mask)
                mask[:, 0] = True
            self._lang[goal] = (tokens, mask)
        return self._lang[goal]


class PerActPolicy(GoalPolicy):
    """A :class:`PerceiverActor` acting greedily. ``act`` runs it in eval mode without grad (and
    restores the previous mode); ``autocast_dtype`` (e.g. ``torch.bfloat16``) runs it under
    autocast. ``contract``: the checkpoint's data contract (needed by :meth:`observe` and goals)."""

    def __init__(self, model: PerceiverActor, *, contract: dict | None = None, subvoxel_sigma: float = 0.0,
                 no_language: bool = False, autocast_dtype: torch.dtype | None = None):
        super().__init__(contract, no_language)
        self.model = model
        self.cfg = model.cfg
        self.subvoxel_sigma = float(subvoxel_sigma)
        self.autocast_dtype = autocast_dtype
        self._grid = None

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike, *, no_language: bool = False,
                        device: str | torch.device = "cpu") -> "PerActPolicy":
        """The checkpoint's model on ``device`` (a ``torch.device`` or auto / cpu / cuda[:i])."""
        from peract_model.checkpoint import load_model, method_of
        from peract_data.errors import ArtifactError

        if method_of(checkpoint) != "peract":
            raise ArtifactError(f"{checkpoint} is a {method_of(checkpoint)} checkpoint, not PerAct's; "
                                "use stages.evaluate.load_policy for any method")
        if isinstance(device, str):
            from peract_model.device import resolve_device

            device = resolve_device(device)

        model, meta = load_model(checkpoint, device)
        policy = cls(model, contract=meta["data_contract"], no_language=no_language,
                     subvoxel_sigma=subvoxel_sigma_of(meta.get("train_config", {})))
        policy.meta = meta
        return policy

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # --- acting on tensors ---------------------------------------------------------------------
    @torch.no_grad()
    def q_values(self, voxels, proprio, lang_tokens, lang_mask=None) -> dict[str, torch.Tensor]:
        """The model's raw outputs (float32), in eval mode."""
        was_training = self.model.training
        self.model.eval()
        dev = self.device
        ctx = torch.autocast(dev.type, dtype=self.autocast_dtype) if self.autocast_dtype else nullcontext()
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

        Returns ``trans_index`` (B, 3) long, voxel (i, j, k), i along x (``peract_data.voxels``);
        ``trans_coord`` (B, 3) float, the position in voxel coordinates (voxel i's centre at i):
        the index itself, or its sub-voxel refinement; ``rot_bins`` (B, 3) long, Euler bins;
        ``grip`` (B,) long, 1 = open; ``collide`` (B,) long, 1 = ignore collisions; and the raw
        float32 ``q_trans`` (B, N, N, N), ``rot_logits`` (B, 3, bins), ``grip_logits``,
        ``collide_logits`` (B, 2).
        """
        out = self.q_values(voxels, proprio, lang_tokens, lang_mask)
        q = out["trans"][:, 0]
        b, n = q.shape[0], q.shape[-1]
        trans_index = unflatten_voxel_index(q.reshape(b, -1).argmax(dim=1), n)
        sigma = self.subvoxel_sigma
        coord = subvoxel_refine(q, trans_index, sigma) if sigma > 0 else trans_index.float()
        return {
            "trans_index": trans_index, "trans_coord": coord,
            "rot_bins": out["rot"].argmax(dim=-1), "grip": out["grip"].argmax(dim=-1),
            "collide": out["collide"].argmax(dim=-1),
            "q_trans": q, "rot_logits": out["rot"], "grip_logits": out["grip"], "collide_logits": out["collide"],
        }

    def action_space(self, bounds=None):
        """``peract_data.actions.ActionSpace`` of the model (voxel_size, rotation_bins) over
        ``bounds`` (default: the contract's, else ``peract_data``'s scene bounds)."""
        from peract_data.actions import ActionSpace

        if bounds is None and self.contract is not None:
            bounds = self.contract["scene_bounds"]
        kw = {} if bounds is None else {"bounds": tuple(float(x) for x in bounds)}
        return ActionSpace(voxel_size=self.cfg.voxel_size, rotation_bins=self.cfg.rotation_bins, **kw)

    @torch.no_grad()
    def act_continuous(self, voxels, proprio, lang_tokens, lang_mask=None, bounds=None, space=None) -> dict:
        """``act`` plus the decoded poses (numpy): ``position`` (B, 3) metres, ``quaternion``
        (B, 4) xyzw of the bin centres (w >= 0), ``gripper_open`` and ``ignore_collisions`` (B,)
        int, and ``discrete``: a list of ``DiscreteAction``. ``bounds`` must be those the voxel
        grid was built with (or pass ``space``)."""
        from peract_data.actions import DiscreteAction, continuous
        from peract_data.voxels import voxel_center

        space = space if space is not None else self.action_space(bounds)
        if space.voxel_size != self.cfg.voxel_size or space.rotation_bins != self.cfg.rotation_bins:
            raise ValueError(f"action space ({space.voxel_size}^3, {space.rotation_bins} bins) does not "
                             f"match the model ({self.cfg.voxel_size}^3, {self.cfg.rotation_bins} bins)")
        res = self.act(voxels, proprio, lang_tokens, lang_mask)
        t = res["trans_index"].cpu().numpy()
        pos = voxel_center(res["trans_coord"].cpu().double().numpy(), space.bounds, space.voxel_size)
        r, g, c = (res[k].cpu().numpy() for k in ("rot_bins", "grip", "collide"))
        discrete = [DiscreteAction(tuple(int(v) for v in t[i]), tuple(int(v) for v in r[i]), int(g[i]), int(c[i]))
                    for i in range(t.shape[0])]
        quat = np.stack([continuous(a, space)[1] for a in discrete])
        res.update(position=pos, quaternion=quat, gripper_open=g.astype(np.int64),
                   ignore_collisions=c.astype(np.int64), discrete=discrete)
        return res

    # --- the closed loop (needs the data contract) -----------------------------------------------
    def observe(self, images: dict, gripper_open: bool, finger_positions, step: int):
        """(voxels (1, 10, N, N, N) on the model's device, proprio (1, 4), sparse voxels) of rendered
        cameras and the robot's state, exactly as the voxelize stage stores a training sample."""
        from peract_data.observation import observe_cameras, proprio_vector
        from peract_data.voxels import VoxelGridBuffer

        c = self.contract
        bounds, V = tuple(c["scene_bounds"]), int(c["voxel_size"])
        sparse = observe_cameras(images, c["cameras"], bounds, V)
        if self._grid is None:   # on the model's device: the torch path builds the grid on a GPU
            self._grid = VoxelGridBuffer(1, V, bounds, device=self.device)
        voxels = self._grid.densify([sparse])  # the buffer is reused: act before the next observe
        proprio = proprio_vector(gripper_open, finger_positions, step, int(c.get("episode_length", 25)))
        return voxels, torch.from_numpy(proprio)[None], sparse

    def act_on_goal(self, voxels, proprio, goal: str) -> dict:
        """:meth:`act_continuous` for the goal sentence, over the contract's scene bounds."""
        tokens, mask = self.language(goal)
        return self.act_continuous(voxels, proprio, tokens, mask, bounds=self.contract["scene_bounds"])


def _truncated_gaussian_mean(delta: torch.Tensor, sigma: float, r: int) -> torch.Tensor:
    """Mean of ``k`` in -r..r under weights ``exp(-(k - delta)^2 / (2 sigma^2))``, elementwise."""
    k = torch.arange(-r, r + 1, dtype=torch.float64)
    w = torch.exp(-(k - delta.double()[..., None]) ** 2 / (2 * sigma ** 2))
    return (w * k).sum(-1) / w.sum(-1)


def subvoxel_refine(q: torch.Tensor, index: torch.Tensor, sigma: float) -> torch.Tensor:
    """Continuous voxel coordinates (B, 3) of a translation Q (B, N, N, N) trained against
    Gaussian targets of std ``sigma`` centred on continuous positions (``soft_translation_loss``
    with ``centre``): the softmax of Q over the ``ceil(2 sigma)`` box around ``index`` (B, 3), the
    argmax voxel, has per axis the mean of the target's truncated Gaussian; that mean is inverted
    (it is monotone in the offset) and the offset kept within half a voxel, so the result always
    lies in the argmax voxel. Where the grid's faces cut the box the inversion is approximate."""
    b, n = q.shape[0], q.shape[-1]
    offsets, _ = _gaussian_offsets(sigma, 3)                               # the loss's box
    offsets = offsets.to(q.device)
    r = int(offsets.max())
    _, flat, inside = _box_cells(index, offsets, n)
    logits = q.reshape(b, -1).float().gather(1, flat).masked_fill(~inside, float("-inf"))
    p = logits.softmax(-1).double()
    mean = (p[..., None] * offsets[None].double()).sum(1)                 # (B, 3), in (-r, r)
    # invert the monotone mean(delta) on a fine table of delta in [-0.5, 0.5]
    table_delta = torch.linspace(-0.5, 0.5, 1001, dtype=torch.float64)
    table_mean = _truncated_gaussian_mean(table_delta, sigma, r)
    pos = torch.searchsorted(table_mean, mean.cpu().contiguous().clamp(table_mean[0], table_mean[-1]))
    pos = pos.clamp(1, len(table_delta) - 1)
    lo_m, hi_m = table_mean[pos - 1], table_mean[pos]
    t = ((mean.cpu() - lo_m) / (hi_m - lo_m).clamp_min(1e-12)).clamp(0, 1)
    delta = table_delta[pos - 1] + t * (table_delta[pos] - table_delta[pos - 1])
    return (index.double().cpu() + delta).float().to(q.device)


__all__ = ["GoalPolicy", "PerActPolicy", "subvoxel_refine", "subvoxel_sigma_of"]
