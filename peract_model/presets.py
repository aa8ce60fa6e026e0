"""Named model configurations (data only). Pick one with :func:`get_preset`.

Parameter counts are exact (``count_parameters``, built on the meta device); times are one train
step (forward + backward + LAMB) from ``bench/train_step.py``, best of several steps, on this
project's 2-core machines, whose CPU varies between sessions: an AMD EPYC with AVX-512 BF16, and
an Intel Xeon (2.0 GHz, AVX-512 without BF16) that is 2.2x slower in fp32 and has no fast bf16.

``paper``  — Appendix B: 100^3 grid, 5^3 patches (20^3 = 8000 voxel tokens + 77 CLIP tokens of
    512-d), 2048 latents x 512, 6 self-attention layers (8 heads x 64), 1-head cross-attentions,
    GEGLU MLPs x4, dropout 0.1. Decoder as the reference for the upsampling (kernel-5 conv on the
    patch grid, trilinear x5, kernel-5 conv at full resolution) and as the paper's text for the
    fusion and translation head (1x1x1). **33,036,829 parameters** (paper / reference ~33.2 M).
    ~623 GMAC per sample forward, 83 % of it in the dense 100^3 convs.
``reference`` — ``paper`` with the reference's kernel-3 fusion conv and translation head:
    33,251,485 parameters (with the default global heads), ~838 GMAC per sample forward, 87.7 % in
    the dense 100^3 convs (the field notes' 836 GMAC / 87 %).
``cpu``    — the default on a 2-core CPU: 40^3 grid with 4^3 patches (10^3 = 1000 voxel tokens),
    32-channel voxel features, 128 latents x 256, 2 layers (8 heads x 32), MiniLM language
    features (384-d), light decoder (kernel-3 conv on the patch grid, kernel-1 conv at full
    resolution, kernel-3 translation head as the reference), no attention dropout, keypoint
    features of the patch grid for the global heads (``head_pool="patch-keypoints"``) plus the
    proprioception (``head_proprio``), the goal FiLMing the voxel encoding (``lang_film``; the
    last two since 2026-12-16, 3,409,213 parameters before) and sub-patch translation logits
    (``subpatch_logits``, since 2026-12-16 too; 3,441,277 parameters before), the one-hot action
    index into the proprio features and the FiLM (``action_index_conditioning``, since 2026-12-16
    too; 3,443,389 parameters before). **3,445,789 parameters.** Train step at batch 4,
    2 threads, tcmalloc + channels_last_3d, fp32, on an Intel Xeon without native bf16:
    0.55-0.60 s (median inside ``make pipeline``, data excluded; up to 0.85 s while the host was
    loaded); since the decoder's upsampling became three matmuls, its kernel-1 conv moved before
    the upsampling and the fusion conv lost its concatenation, 1.08x less (inference at batch 1,
    one thread: 1.42x; ``bench/decoder.py``). Earlier on 2026-12-16 (``head_pool="keypoints"``
    with the keypoints of the full-resolution features, and the translation head through oneDNN)
    0.72-0.90 s; the full-resolution keypoints cost ~0.2 s of that and oneDNN's 32 -> 1 kernel-3
    conv 0.15 s forward + backward (``SingleOutputConv3d``: 0.046 s, ``bench/translation_head.py``). Until 2026-12-16
    (``head_pool="voxel+patch"``, kernel-1 head) 0.42-0.48 s, 3.2x less than ``cpu_large`` there
    (1.33 s). The
    dense 40^3 convolutions dominate an fp32 step on such a CPU: 64 -> 32 voxel channels alone cut
    it 1.33 -> 0.86 s, 4 -> 2 layers 1.33 -> 1.09 s, 256 -> 128 latents 1.33 -> 1.18 s.
    Choices that differ from the paper's constants, all measured (docs/stages.md, "Where we
    deviate"):

    * 4^3 patches: on a 40^3 grid the paper's 5^3 patches are 12.5 cm wide (the paper's are 5 cm)
      and trilinear upsampling makes the decoded features smooth inside a patch, so translation
      predictions in free space (pre-grasp, above-button poses) snapped to patch centres. 4^3
      patches cost the same step time here (0.45 s vs 0.46 s, 1 thread) and gave lower training
      loss at equal steps.
    * keypoint heads: max-pools are blind to *where* things are, so the rotation head could not
      tell a cabinet's yaw or a block's push direction. With the reference's keypoints of the
      full-resolution features too (``"keypoints"``; together with the centred rotation bins,
      which may explain it alone) pitch went from 0.73 to 1.00 exact on training batches. The
      ``cpu`` preset keeps only the patch grid's keypoints: the 40^3 spatial softmax cost ~0.2 s
      a step, and over steps 251-500 of the default pipeline the training-batch accuracies of
      the two matched (translation within 1 voxel 0.135 vs 0.128, yaw exact 0.463 vs 0.466; the
      patch-grid run had a cosine lr there, 0.9x to 0.63x of the other's).
    * kernel-3 translation head (paper text 1, reference 3): the Q of a voxel in free space (a
      pre-grasp) otherwise sees only its own features and the smooth upsampled patch features;
      +6 % of the forward MACs, training-batch translation within 1 voxel 0.40 -> 0.52 at steps
      1750-2000 of the default pipeline.
    * ``lang_film``: in the paper's wiring the goal reaches the voxels only through the latents,
      and at this budget the model read it as the task's name (another variation's goal left
      held-out translation unchanged on push buttons and slide block). FiLM of the voxel encoding
      by the mean goal token: training-batch translation within 1 voxel over steps 451-500 0.40
      where the model without it had 0.25 (0.36 over steps 751-800), same voxels, same seed.
    * ``head_proprio``: the gripper head with the proprio only inside the voxel tokens answered the
      current gripper state on every open-drawer grasp sample (p(open) 0.81 for a "close" label,
      training samples included, after 1600 steps); the heads now read it directly too, with the
      one-hot of the action index (the raw vector alone: still 0.69 at step 800; with the one-hot
      0.29 at step 400).
    * ``subpatch_logits``: the decoded features are a trilinear ramp inside a 4^3 patch, and the
      model hit the exact voxel of held-out keyframes 4-9 % of the time (within one voxel
      38-62 %); a per-patch linear layer giving each of the patch's 64 voxels its own logit
      (zero-initialised) raised held-out translation within 1 voxel from 0.45 to 0.53 at 1600
      steps (same voxels, seed and sub-voxel targets), for 2,112 parameters and ~5 % of the step.
      Adding the same pixel shuffle to the decoded *features* (32 channels per voxel) matched it
      (0.53) but cost 1.33x the step.
    * ``action_index_conditioning``: with the action index reaching the translation path only as
      the raw time (0.083 between consecutive actions), after 1600 steps the model put open
      drawer's grasp 2.5 cm short of the handle towards the pre-grasp on its own training
      keyframes (mean error along x) and the third action of push buttons and slide block 20 cm
      off; with the one-hot in the proprio features and the FiLM (2,400 parameters) training
      keyframes of open drawer were all within 1 voxel and the test scores went 60 / 10 / 10 ->
      80 / 20 / 20 (same voxels, seed and lr schedule; docs/stages.md).
    * dropout 0 (paper 0.1): with dropout, ``scaled_dot_product_attention`` on CPU falls back to
      the unfused path and draws a Bernoulli mask, 27 % of the step (0.345 s vs 0.251 s at
      2 threads); at this budget the model underfits, so the regulariser buys nothing.
``cpu_large`` — ``cpu`` with 64-channel voxel features, 256 latents and 4 layers (the default
    until 2026-12-16). **6,151,709 parameters**, ~3.0 GMAC per sample forward. Train step at
    batch 4, 2 threads: 0.28-0.30 s with tcmalloc + bf16 + channels_last_3d on an AMD EPYC with
    AVX-512 BF16; 1.33 s in fp32 on an Intel Xeon without native bf16, where bf16 (emulated) is
    2.1x *slower* (2.78 s). In the closed-loop runs so far (3000 steps on the EPYC, against
    ``cpu`` on the Xeon; not a controlled comparison) it did no better than ``cpu``
    (docs/stages.md, "What the default preset gives today").
``smoke``  — tiny, for tests: 20^3 grid, 16-channel voxel features, 32 latents x 64, 1 layer,
    64-d language features (the test hash encoder). 158,765 parameters; a train step at batch 4
    takes ~15 ms.
"""
from __future__ import annotations

from peract_model.perceiver import PerceiverConfig

MODEL_PRESETS: dict[str, PerceiverConfig] = {
    "paper": PerceiverConfig(
        voxel_size=100, patch_size=5, voxel_channels=64,
        num_latents=2048, latent_dim=512, num_layers=6, num_heads=8, head_dim=64,
        cross_heads=1, cross_head_dim=64, ff_mult=4,
        lang_dim=512, lang_tokens=77, rotation_bins=72, dropout=0.1,
        decoder_patch_kernel=5, decoder_kernel=5, fuse_kernel=1, trans_kernel=1,
        head_pool="voxel+patch", head_hidden=256,
    ),
    "reference": PerceiverConfig(
        voxel_size=100, patch_size=5, voxel_channels=64,
        num_latents=2048, latent_dim=512, num_layers=6, num_heads=8, head_dim=64,
        cross_heads=1, cross_head_dim=64, ff_mult=4,
        lang_dim=512, lang_tokens=77, rotation_bins=72, dropout=0.1,
        decoder_patch_kernel=5, decoder_kernel=5, fuse_kernel=3, trans_kernel=3,
        head_pool="voxel+patch", head_hidden=256,
    ),
    "cpu": PerceiverConfig(
        voxel_size=40, patch_size=4, voxel_channels=32,
        num_latents=128, latent_dim=256, num_layers=2, num_heads=8, head_dim=32,
        cross_heads=1, cross_head_dim=64, ff_mult=4,
        lang_dim=384, lang_tokens=77, rotation_bins=72, dropout=0.0,
        decoder_patch_kernel=3, decoder_kernel=1, fuse_kernel=1, trans_kernel=3,
        head_pool="patch-keypoints", head_hidden=256, lang_film=True, head_proprio=True, subpatch_logits=True,
        action_index_conditioning=True,
    ),
    "smoke": PerceiverConfig(
        voxel_size=20, patch_size=5, voxel_channels=16,
        num_latents=32, latent_dim=64, num_layers=1, num_heads=2, head_dim=32,
        cross_heads=1, cross_head_dim=32, ff_mult=2,
        lang_dim=64, lang_tokens=77, rotation_bins=72, dropout=0.1,
        decoder_patch_kernel=3, decoder_kernel=1, fuse_kernel=1, trans_kernel=1,
        head_pool="voxel+patch", head_hidden=64,
    ),
}

# The cpu preset before 2026-12-16: wider voxel features, more latents and layers.
MODEL_PRESETS["cpu_large"] = MODEL_PRESETS["cpu"].replace(voxel_channels=64, num_latents=256, num_layers=4, trans_kernel=1,
                                                        head_pool="voxel+patch", lang_film=False, head_proprio=False,
                                                        subpatch_logits=False, action_index_conditioning=False)

DEFAULT_PRESET = "cpu"


def get_preset(name: str = DEFAULT_PRESET, **overrides) -> PerceiverConfig:
    """The named preset, with ``overrides`` applied (validated). Unknown names raise KeyError
    listing the known ones."""
    try:
        cfg = MODEL_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown model preset {name!r}; known: {sorted(MODEL_PRESETS)}") from None
    return cfg.replace(**overrides) if overrides else cfg.validate()


__all__ = ["MODEL_PRESETS", "DEFAULT_PRESET", "get_preset"]
