"""PerAct's Perceiver-Actor (Shridhar et al. 2022, §3.3 and Appendix B): the network, its greedy
policy and the method (batch and loss) the shared training loop drives.

Data flow (``C = voxel_channels``, ``P = patch_size``, ``G = voxel_size / P``, ``D = 2C``;
[brackets]: an extension, off in the paper's network)::

    voxels (B, 10, N, N, N) --1x1x1 conv [FiLM: goal (+ step)] + ReLU--> d0 (B, C, N, N, N) --+
        --conv kernel = stride = P + ReLU--> (B, C, G, G, G) -> G^3 tokens of C               |
    proprio (B, 4) [+ step] --linear + ReLU--> (B, C), tiled over the G^3 patch tokens, concat |
        -> voxel tokens (B, G^3, D) + learned voxel positional embedding                       |
    language (B, L, lang_dim) --linear--> (B, L, D) + learned language positional embedding    |
    input sequence = [language ; voxel]  (B, L + G^3, D), language padding masked out          |
                                                                                               |
    PerceiverIO: latents --cross-attn + MLP (keys: input)--> num_layers x [self-attn + MLP]    |
        --> voxel tokens cross-attend to the latents (+ MLP) --> patch features (B, G^3, D)    |
                                                                                               |
    decoder: patch features --conv (decoder_patch_kernel) + ReLU--> (B, C, G, G, G)            |
        --trilinear x P, conv (decoder_kernel) + ReLU--> u0 (B, C, N, N, N)                    |
        concat [d0, u0] --conv (fuse_kernel) + ReLU--> u (B, C, N, N, N) <--------------------+

    heads: translation Q = conv (trans_kernel) of u  [+ sub-patch logits]   (B, 1, N, N, N)
           rotation / gripper / collide = linear layers of the max-pool of u
               [+ keypoints and max-pool of the patch features] [+ proprio and step]
               [-> hidden ReLU layer]

"step" is the one-hot action index. Where we differ from the reference implementation
(``perceiver_lang_io.py``) by design: learned positions for the language tokens too, language
padding masked out of attention, the output cross-attention queries the voxel tokens only and has
a residual and an MLP, zero instead of replicate padding (docs/stages.md, "Where we deviate").
"""
from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peract_data.actions import ActionSpace, DiscreteAction, continuous
from peract_data.dataset import VoxelShards, loss_targets, voxels_contract
from peract_data.errors import ArtifactError
from peract_data.observation import EPISODE_LENGTH, observe_cameras, proprio_vector
from peract_data.voxels import VoxelGridBuffer, voxel_center
from peract_model.attention import Block
from peract_model.fast_ops import ConcatConv3d, SingleOutputConv3d, pixel_shuffle_3d, upsample_trilinear
from peract_model.layers import (action_index_one_hot, film, grid_coordinates, masked_mean,
                                 spatial_softmax_keypoints)
from peract_model.losses import peract_loss, subvoxel_refine, unflatten_voxel_index
from peract_model.method import Method
from peract_model.peract.config import PRESETS, PerceiverConfig
from peract_model.policy import GoalPolicy

def _conv(cin: int, cout: int, k: int, stride: int = 1, padding: int | None = None) -> nn.Conv3d:
    return nn.Conv3d(cin, cout, k, stride=stride, padding=k // 2 if padding is None else padding)


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------

class PerceiverActor(nn.Module):
    """PerAct's Q-network. ``forward`` returns a dict of raw logits (Q-values):

    ``trans`` (B, 1, N, N, N), ``rot`` (B, 3, rotation_bins), ``grip`` (B, grip_classes),
    ``collide`` (B, collide_classes).

    Grid convention (``peract_data.voxels``): ``voxels[b, :, i, j, k]`` is voxel (i, j, k) with i
    along x; the flat translation index is ``(i * N + j) * N + k``.
    """

    def __init__(self, cfg: PerceiverConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        c, d, g = cfg.voxel_channels, cfg.token_dim, cfg.grid_size

        # preprocessing
        self.voxel_encoder = _conv(cfg.in_channels, c, 1)
        ext = cfg.extensions
        steps = cfg.episode_length if ext.action_index_conditioning else 0
        self.lang_film = nn.Linear(cfg.lang_dim + steps, 2 * c) if ext.lang_film else None
        self.patchify = _conv(c, c, cfg.patch_size, stride=cfg.patch_size, padding=0)
        self.proprio_encoder = nn.Linear(cfg.proprio_dim + steps, c) if cfg.proprio_dim > 0 else None
        if self.proprio_encoder is None:
            # keep the token width at 2C: learned constant instead of proprio features
            self.proprio_const = nn.Parameter(torch.zeros(c))
        self.lang_proj = nn.Linear(cfg.lang_dim, d)
        self.voxel_pos = nn.Parameter(torch.empty(g ** 3, d))
        self.lang_pos = nn.Parameter(torch.empty(cfg.lang_tokens, d))

        # PerceiverIO
        self.latents = nn.Parameter(torch.empty(cfg.num_latents, cfg.latent_dim))
        self.encoder_cross = Block(cfg.latent_dim, d, cfg.cross_heads, cfg.cross_head_dim,
                                   cfg.ff_mult, cfg.dropout)
        self.layers = nn.ModuleList([
            Block(cfg.latent_dim, None, cfg.num_heads, cfg.head_dim, cfg.ff_mult, cfg.dropout)
            for _ in range(cfg.num_layers)])
        self.decoder_cross = Block(d, cfg.latent_dim, cfg.cross_heads, cfg.cross_head_dim,
                                   cfg.ff_mult, 0.0)

        # decoder
        self.up_conv = _conv(d, c, cfg.decoder_patch_kernel)
        self.full_conv = _conv(c, c, cfg.decoder_kernel)
        # A 1x1x1 conv only mixes channels and the trilinear weights of every output voxel sum to
        # 1, so it commutes with the upsampling: run it on the patch grid (P^3 x fewer MACs).
        # False runs it at full resolution as the reference does (same function; tests compare).
        self.conv_before_upsample = cfg.decoder_kernel == 1
        self.subpatch = _conv(c, cfg.patch_size ** 3, 1) if ext.subpatch_logits else None
        self.fuse = ConcatConv3d(2 * c, c, cfg.fuse_kernel)
        self.trans_head = SingleOutputConv3d(c, cfg.trans_kernel)

        # global heads
        pool_dim = head_input_dim(cfg)
        if ext.patch_keypoints:  # not persistent: derived from the config, not a weight
            self.register_buffer("patch_coords", grid_coordinates(g), persistent=False)
        if ext.head_hidden > 0:
            self.head_mlp = nn.Sequential(nn.Linear(pool_dim, ext.head_hidden), nn.ReLU())
            head_in = ext.head_hidden
        else:
            self.head_mlp = nn.Identity()
            head_in = pool_dim
        self.rot_head = nn.Linear(head_in, 3 * cfg.rotation_bins)
        self.grip_head = nn.Linear(head_in, cfg.grip_classes)
        self.collide_head = nn.Linear(head_in, cfg.collide_classes)

        self.reset_parameters()

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def reset_parameters(self):
        if self.latents.is_meta:
            return
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_uniform_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # conv / linear layers followed by no ReLU: linear-gain init
        nn.init.xavier_uniform_(self.trans_head.weight)
        if self.subpatch is not None:   # starts as the trilinear decoder
            nn.init.zeros_(self.subpatch.weight)
            nn.init.zeros_(self.subpatch.bias)
        for p in (self.voxel_pos, self.lang_pos, self.latents):
            nn.init.trunc_normal_(p, std=0.02)
        if self.proprio_encoder is not None:
            nn.init.kaiming_uniform_(self.proprio_encoder.weight, nonlinearity="relu")

    # ------------------------------------------------------------------------------------------
    def forward(self, voxels: torch.Tensor, proprio: torch.Tensor, lang_tokens: torch.Tensor,
                lang_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``voxels`` (B, in_channels, N, N, N), ``proprio`` (B, proprio_dim), ``lang_tokens``
        (B, L, lang_dim) with L <= lang_tokens, ``lang_mask`` (B, L) bool, True = valid token
        (None = all valid). Returns the dict of logits described in the class docstring."""
        lang_mask = self._check_inputs(voxels, lang_tokens, lang_mask)
        step = self._action_index(proprio)
        d0 = self._encode_voxels(voxels, lang_tokens, lang_mask, step)       # (B, C, N, N, N)
        vox_tok = self._voxel_tokens(d0, proprio, step)                       # (B, G^3, 2C)
        out_tok = self._perceive(vox_tok, lang_tokens, lang_mask)             # (B, G^3, 2C)
        pf, u, fine = self._decode(out_tok, d0, channels_last=_is_channels_last(voxels))
        trans = self.trans_head(u)                                            # (B, 1, N, N, N)
        if fine is not None:
            trans = trans + fine.to(trans.dtype)
        hidden = self.head_mlp(self._pooled_features(u, pf, out_tok, proprio))
        b, bins = voxels.shape[0], self.cfg.rotation_bins
        return {
            "trans": trans,
            "rot": self.rot_head(hidden).view(b, 3, bins),
            "grip": self.grip_head(hidden),
            "collide": self.collide_head(hidden),
        }

    def _check_inputs(self, voxels, lang_tokens, lang_mask):
        cfg = self.cfg
        n = cfg.voxel_size
        if voxels.dim() != 5 or voxels.shape[1] != cfg.in_channels or tuple(voxels.shape[2:]) != (n, n, n):
            raise ValueError(f"voxels must be (B, {cfg.in_channels}, {n}, {n}, {n}), got {tuple(voxels.shape)}")
        b = voxels.shape[0]
        if lang_tokens.dim() != 3 or lang_tokens.shape[0] != b or lang_tokens.shape[2] != cfg.lang_dim \
                or lang_tokens.shape[1] > cfg.lang_tokens:
            raise ValueError(f"lang_tokens must be (B={b}, L<={cfg.lang_tokens}, {cfg.lang_dim}), "
                             f"got {tuple(lang_tokens.shape)}")
        if lang_mask is None:
            return None
        if tuple(lang_mask.shape) != (b, lang_tokens.shape[1]):
            raise ValueError(f"lang_mask must be ({b}, {lang_tokens.shape[1]}), got {tuple(lang_mask.shape)}")
        return lang_mask.to(device=voxels.device, dtype=torch.bool)

    def _action_index(self, proprio):
        """The one-hot action index for the translation path, or an empty (B, 0) tensor."""
        if self.cfg.extensions.action_index_conditioning:
            return action_index_one_hot(proprio, self.cfg.episode_length)
        return proprio.new_zeros(proprio.shape[0], 0)

    def _encode_voxels(self, voxels, lang_tokens, lang_mask, step):
        d0 = self.voxel_encoder(voxels)
        if self.lang_film is not None:
            goal = masked_mean(lang_tokens, lang_mask)
            d0 = film(d0, self.lang_film(torch.cat([goal, step.to(goal.dtype)], -1)).to(d0.dtype))
        return F.relu(d0)

    def _voxel_tokens(self, d0, proprio, step):
        """Patch features with the proprio features tiled on them, plus the positional embedding."""
        b, c, g = d0.shape[0], self.cfg.voxel_channels, self.cfg.grid_size
        patches = F.relu(self.patchify(d0))                                   # (B, C, G, G, G)
        vox_tok = patches.flatten(2).transpose(1, 2)                          # (B, G^3, C)
        if self.proprio_encoder is not None:
            prop_in = torch.cat([proprio.float(), step.float()], -1)
            prop = F.relu(self.proprio_encoder(prop_in.to(vox_tok.dtype)))     # (B, C)
        else:
            prop = self.proprio_const.expand(b, c)
        prop = prop.to(vox_tok.dtype)
        vox_tok = torch.cat([vox_tok, prop[:, None, :].expand(b, g ** 3, c)], dim=-1)
        return vox_tok + self.voxel_pos

    def _perceive(self, vox_tok, lang_tokens, lang_mask):
        """PerceiverIO: latents read [language ; voxel tokens], think, and are read back by the voxel tokens."""
        b, n_lang = vox_tok.shape[0], lang_tokens.shape[1]
        lang = self.lang_proj(lang_tokens) + self.lang_pos[:n_lang]          # (B, L, 2C)
        seq = torch.cat([lang.to(vox_tok.dtype), vox_tok], dim=1)            # (B, L + G^3, 2C)
        mask = None
        if lang_mask is not None:
            mask = torch.cat([lang_mask, lang_mask.new_ones(b, vox_tok.shape[1])], dim=1)
        x = self.latents.expand(b, -1, -1)
        x = self.encoder_cross(x, seq, mask)
        for layer in self.layers:
            x = layer(x)
        return self.decoder_cross(vox_tok, x)

    def _decode(self, out_tok, d0, channels_last: bool):
        """(patch features as a grid, per-voxel features u, sub-patch logits or None)."""
        b, g, p = out_tok.shape[0], self.cfg.grid_size, self.cfg.patch_size
        fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
        pf = out_tok.view(b, g, g, g, -1).permute(0, 4, 1, 2, 3).contiguous(memory_format=fmt)
        u = F.relu(self.up_conv(pf))                                          # (B, C, G, G, G)
        fine = None if self.subpatch is None else pixel_shuffle_3d(self.subpatch(u), p)  # (B, 1, N, N, N)
        if self.conv_before_upsample:
            u = F.relu(upsample_trilinear(self.full_conv(u), p))              # = conv of the upsampled u
        else:
            u = F.relu(self.full_conv(upsample_trilinear(u, p)))              # (B, C, N, N, N)
        u = F.relu(self.fuse(d0, u.to(d0.dtype)))                             # conv of cat([d0, u])
        return pf, u, fine

    def _pooled_features(self, u, pf, out_tok, proprio):
        """What the rotation / gripper / collide heads read (width :func:`head_input_dim`)."""
        ext = self.cfg.extensions
        pooled = u.amax(dim=(2, 3, 4))
        if ext.patch_keypoints:
            kp = [spatial_softmax_keypoints(pf, self.patch_coords), out_tok.amax(dim=1).float(), pooled.float()]
            pooled = torch.cat(kp, dim=-1).to(u.dtype)
        if ext.head_proprio:
            pooled = torch.cat([pooled, proprio.to(pooled.dtype),
                                action_index_one_hot(proprio, self.cfg.episode_length).to(pooled.dtype)], dim=-1)
        return pooled


def _is_channels_last(x: torch.Tensor) -> bool:
    return not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last_3d)


def head_input_dim(cfg: PerceiverConfig) -> int:
    """Width of the pooled feature vector the global heads read."""
    ext = cfg.extensions
    pooled = cfg.voxel_channels + (4 * cfg.token_dim if ext.patch_keypoints else 0)
    return pooled + (cfg.proprio_dim + cfg.episode_length if ext.head_proprio else 0)


# ----------------------------------------------------------------------------------------------
# The policy: observe -> act -> decode, greedy over each Q-function (§3.3)
# ----------------------------------------------------------------------------------------------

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
        c = self.contract
        bounds, V = tuple(c["scene_bounds"]), int(c["voxel_size"])
        sparse = observe_cameras(images, c["cameras"], bounds, V)
        if self._grid is None:   # on the model's device: the torch path builds the grid on a GPU
            self._grid = VoxelGridBuffer(1, V, bounds, device=self.device)
        voxels = self._grid.densify([sparse])  # the buffer is reused: act before the next observe
        proprio = proprio_vector(gripper_open, finger_positions, step, int(c.get("episode_length", EPISODE_LENGTH)))
        return voxels, torch.from_numpy(proprio)[None], sparse

    def act_on_goal(self, voxels, proprio, goal: str) -> dict:
        """:meth:`act_continuous` for the goal sentence, over the contract's scene bounds."""
        tokens, mask = self.language(goal)
        return self.act_continuous(voxels, proprio, tokens, mask, bounds=self.contract["scene_bounds"])


# ----------------------------------------------------------------------------------------------
# The method: data, batch and loss for the shared training loop
# ----------------------------------------------------------------------------------------------

class PerActMethod(Method):
    name, title, data_kind, data_stage = "peract", "PerAct (peract)", "voxels", "voxelize"
    config_class, presets = PerceiverConfig, PRESETS

    def build(self, cfg):
        return PerceiverActor(cfg)

    def open_data(self, path, device=None):
        return VoxelShards(path, device=device)

    def contract(self, data):
        return voxels_contract(data)

    def model_config(self, preset, contract):
        cfg = self.preset(preset)
        if cfg.voxel_size != contract["voxel_size"]:
            raise ArtifactError(f"model {preset!r} expects {cfg.voxel_size}^3 voxels but the shards have "
                                f"{contract['voxel_size']}^3; voxelize with --voxel-size {cfg.voxel_size} "
                                f"--patch-size {cfg.patch_size} (or --recipe with this model)")
        return cfg.replace(lang_dim=contract["language_dim"], episode_length=contract["episode_length"])

    def batch(self, data, indices, cfg, augment, rng):
        return data.batch(indices, augment=augment, rng=rng)

    def losses(self, net, batch, cfg, device, autocast, channels_last):
        voxels = batch["voxels"].to(device)
        if channels_last:
            voxels = voxels.contiguous(memory_format=torch.channels_last_3d)
        with autocast():
            out = net(voxels, batch["proprio"].to(device), batch["lang_tokens"].to(device),
                      batch["lang_mask"].to(device))
        return peract_loss(out, {k: v.to(device) for k, v in loss_targets(batch).items()}, **cfg.targets.loss_options())

    def policy(self, model, meta, no_language):
        return PerActPolicy(model, contract=meta["data_contract"], no_language=no_language,
                            subvoxel_sigma=model.cfg.targets.subvoxel_sigma)


__all__ = ["PerceiverActor", "PerActPolicy", "PerActMethod", "head_input_dim"]
