"""Size and cost of a :class:`~peract_model.peract.modeling.PerceiverActor` without allocating it."""
from __future__ import annotations

import torch

from peract_model.peract.config import PerceiverConfig
from peract_model.peract.modeling import PerceiverActor, head_input_dim


def count_parameters(cfg: PerceiverConfig) -> int:
    """Exact number of trainable parameters, built on the meta device (nothing is allocated)."""
    with torch.device("meta"):
        model = PerceiverActor(cfg)
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def estimate_macs(cfg: PerceiverConfig, lang_len: int | None = None) -> dict[str, int]:
    """Multiply-accumulates of one forward pass for one sample, by component (by hand, exact for
    convs / linears / attention matmuls; elementwise ops, norms, softmax and upsampling are left
    out). Backward costs about twice the forward for every component, so the split carries over.

    Keys: ``voxel_encoder``, ``patchify``, ``perceiver`` (all attention + MLPs), ``decoder_patch``
    (convs on the patch grid, the kernel-1 post-upsampling conv and the sub-patch layer among them), ``decoder_full_res``
    (the dense full-resolution convs: post-upsampling conv when its kernel is > 1 + fusion conv +
    translation head), ``heads``, ``total``.
    """
    cfg.validate()
    ext = cfg.extensions
    c, d, n3, p3 = cfg.voxel_channels, cfg.token_dim, cfg.voxel_size ** 3, cfg.num_patches
    lang = cfg.lang_tokens if lang_len is None else lang_len
    nl, dl = cfg.num_latents, cfg.latent_dim

    def attn(lq, lk, qd, kd, heads, hd):
        inner = heads * hd
        return lq * qd * inner + lk * kd * 2 * inner + 2 * lq * lk * inner + lq * inner * qd

    def ff(l, dim):
        return l * dim * dim * cfg.ff_mult * 2 + l * dim * cfg.ff_mult * dim

    perceiver = (attn(nl, lang + p3, dl, d, cfg.cross_heads, cfg.cross_head_dim) + ff(nl, dl)
                 + cfg.num_layers * (attn(nl, nl, dl, dl, cfg.num_heads, cfg.head_dim) + ff(nl, dl))
                 + attn(p3, nl, d, dl, cfg.cross_heads, cfg.cross_head_dim) + ff(p3, d)
                 + lang * cfg.lang_dim * d)
    # a kernel-1 post-upsampling conv runs on the patch grid
    post_up = (p3 if cfg.decoder_kernel == 1 else n3) * c * c * cfg.decoder_kernel ** 3
    full = (post_up if cfg.decoder_kernel > 1 else 0) + n3 * 2 * c * c * cfg.fuse_kernel ** 3 \
        + n3 * c * cfg.trans_kernel ** 3
    pool = head_input_dim(cfg)
    hid = ext.head_hidden or pool
    heads = (pool * ext.head_hidden if ext.head_hidden else 0) + \
        hid * (3 * cfg.rotation_bins + cfg.grip_classes + cfg.collide_classes)
    film_in = cfg.lang_dim + (cfg.episode_length if ext.action_index_conditioning else 0)
    out = {
        "voxel_encoder": n3 * cfg.in_channels * c + (film_in * 2 * c if ext.lang_film else 0),
        "patchify": p3 * c * c * cfg.patch_size ** 3,
        "perceiver": perceiver,
        "decoder_patch": p3 * d * c * cfg.decoder_patch_kernel ** 3 + (post_up if cfg.decoder_kernel == 1 else 0)
        + (p3 * c * cfg.patch_size ** 3 if ext.subpatch_logits else 0),
        "decoder_full_res": full,
        "heads": heads,
    }
    out["total"] = sum(out.values())
    return out


def flop_split_text(cfg: PerceiverConfig) -> str:
    """One line per component: GMAC per sample forward and share of the total."""
    m = estimate_macs(cfg)
    tot = m["total"]
    return "\n".join(f"{k:>17s} {v / 1e9:9.2f} GMAC {100 * v / tot:6.2f} %" for k, v in m.items())


__all__ = ["count_parameters", "estimate_macs", "flop_split_text"]

