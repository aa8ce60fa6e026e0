"""PerAct's Perceiver-Actor network (Shridhar et al. 2022, §3.3 and Appendix B).

Data flow (``C = voxel_channels`` = 64, ``P = patch_size`` = 5, ``G = voxel_size / P``, ``D = 2C``)::

    voxels (B, 10, N, N, N) --1x1x1 conv [FiLM: goal (+ step)] + ReLU--> d0 (B, C, N, N, N) --+
        --conv kernel = stride = P + ReLU--> (B, C, G, G, G) -> G^3 tokens of C               |
    proprio (B, 4) [+ step] --linear + ReLU--> (B, C), tiled over the G^3 patch tokens, concat |
        -> voxel tokens (B, G^3, D) + learned voxel positional embedding                       |
    language (B, L, lang_dim) --linear--> (B, L, D) + learned language positional embedding    |
    input sequence = [language ; voxel]  (B, L + G^3, D), language padding masked out          |
                                                                                               |
    PerceiverIO                                                                                |
        latents (num_latents, latent_dim) --cross-attn + MLP (keys: input sequence)-->         |
        num_layers x [self-attn + MLP] on the latents                                          |
        voxel tokens --cross-attn + MLP (keys: latents)--> (B, G^3, D) = patch features        |
                                                                                               |
    decoder                                                                                    |
        patch features (B, D, G, G, G) --conv (decoder_patch_kernel) + ReLU--> (B, C, G, G, G) |
        --trilinear upsampling x P--> (B, C, N, N, N)                                          |
        --conv (decoder_kernel, full resolution; kernel 1: before the upsampling) + ReLU--> u0 |
        concat [d0, u0] (B, 2C, N, N, N) <---------------------------------------------------+
        --conv (fuse_kernel) + ReLU--> u (B, C, N, N, N)  = per-voxel features

    heads
        translation: conv (trans_kernel) u -> Q_trans (B, 1, N, N, N)  (SingleOutputConv3d)
        global: max-pool of u over the grid (C)  [+ max-pool of the patch features (D) when
                head_pool = "voxel+patch"; + spatial-softmax keypoints of the patch features
                and of u and the max-pool of d0 when "keypoints"; + max-pool and keypoints of
                the patch features when "patch-keypoints"] [+ proprio when head_proprio]
                -> (optional MLP of head_hidden, ReLU) ->
                independent linear layers: rotation (3 x rotation_bins), gripper (2), collide (2)

Every block of the transformer is pre-LayerNorm with a residual connection; the MLPs are GEGLU
(as in the reference, which follows lucidrains' perceiver-pytorch). Attention is
``torch.nn.functional.scaled_dot_product_attention`` with a boolean mask (True = attend).

Deviations from the reference implementation (peract ``perceiver_lang_io.py``), all deliberate:

* Optional (``lang_film``, ``head_proprio``, ``action_index_conditioning``; on in the ``cpu``
  preset, off in ``paper``): the goal FiLMs the 1x1x1 voxel encoding, the proprioception goes to
  the global heads too, and the one-hot of the action index ("step" above) joins the proprio
  features and the FiLM.

* Learned positional embeddings for both the voxel tokens and the language tokens (the reference
  added them to the voxel grid only, a bug its author notes in the code).
* Language padding is masked out of the encoder cross-attention (the reference passes no mask,
  so the zero-padded CLIP positions take part in attention).
* The output cross-attention queries only the voxel tokens (the reference queries language and
  voxel tokens and then crops the language part away: same result, less compute) and has a
  residual connection plus an MLP like every other block (the reference's has neither).
* Global heads: the paper's text max-pools the decoded voxel features and applies three
  independent linear layers. The reference concatenates spatial-softmax keypoints and max-pools of
  three feature maps and runs a 2-layer MLP. Here: max-pool of the decoded voxel features, plus by
  default (``head_pool="voxel+patch"``) the max-pool of the Perceiver's patch output features,
  or five of the reference's six features (``head_pool="keypoints"``), or those of the patch grid
  only (``head_pool="patch-keypoints"``); one hidden layer (``head_hidden``,
  0 = none) and three independent linear layers.
* Convolutions use zero padding (the reference uses replicate padding, an extra copy of every
  full-resolution tensor on CPU).
* The decoder's full-resolution convolution kernel is configurable (``decoder_kernel``): the
  reference uses a kernel-5 conv after the upsampling and kernel-3 convs for the fusion and the
  translation head; at 100^3 those two dense full-resolution convs are ~87 % of its compute. The
  paper's text says 1x1x1 for the fusion and the translation head. See ``presets.py``. With
  ``decoder_kernel=1`` that conv runs before the upsampling, on the patch grid: a 1x1x1 conv only
  mixes channels and the trilinear weights of every output voxel sum to 1, so conv and upsampling
  commute (the same function, P^3 = 64x fewer multiply-adds for the ``cpu`` preset).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

HEAD_POOLS = ("voxel", "voxel+patch", "keypoints", "patch-keypoints")
KEYPOINT_TEMPERATURE = 0.01
"""Softmax temperature of the spatial keypoints (the reference's ``SpatialSoftmax3D``: 0.01)."""


@dataclass(frozen=True)
class PerceiverConfig:
    """Architecture of :class:`PerceiverActor`. Defaults are the paper's (``presets.MODEL_PRESETS``)."""

    voxel_size: int = 100
    """N: voxels per side of the input grid (N^3 translation classes). Must divide by ``patch_size``."""
    in_channels: int = 10
    """Channels of the voxel grid (mean xyz, mean RGB, occupancy, normalised index)."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised timestep."""
    patch_size: int = 5
    """Kernel and stride of the patchify conv; (N / patch_size)^3 voxel tokens."""
    voxel_channels: int = 64
    """C: channels of the 1x1x1 voxel encoding, of the patch features, of the proprio features and
    of the decoded per-voxel features. Input tokens have 2C channels (patch + proprio)."""
    num_latents: int = 2048
    """Number of learned Perceiver latents."""
    latent_dim: int = 512
    """Width of each latent."""
    num_layers: int = 6
    """Self-attention layers on the latents."""
    num_heads: int = 8
    """Heads of the latent self-attention."""
    head_dim: int = 64
    """Width of each self-attention head (inner width num_heads * head_dim)."""
    cross_heads: int = 1
    """Heads of the input and output cross-attentions (reference: 1)."""
    cross_head_dim: int = 64
    """Width of each cross-attention head (reference: 64)."""
    ff_mult: int = 4
    """Hidden width of the GEGLU MLPs = ff_mult * block width."""
    lang_dim: int = 512
    """Width of the language token features: 512 CLIP, 384 MiniLM, 64 the test hash encoder."""
    lang_tokens: int = 77
    """Maximum number of language tokens (size of the language positional embedding)."""
    rotation_bins: int = 72
    """Bins per Euler axis (72 = 5 degrees)."""
    grip_classes: int = 2
    collide_classes: int = 2
    dropout: float = 0.1
    """Attention-probability dropout of the encoder cross-attention and of the latent
    self-attention (paper / reference 0.1). The output cross-attention has none (reference 0)."""
    decoder_patch_kernel: int = 5
    """Kernel of the conv on the patch grid before upsampling, 2C -> C (reference 5)."""
    decoder_kernel: int = 5
    """Kernel of the conv at full resolution after upsampling, C -> C: 5 as the reference,
    3 cheaper, 1 the light decoder, 0 none (the upsampled features go to the fusion conv)."""
    fuse_kernel: int = 1
    """Kernel of the conv fusing [skip, decoded] 2C -> C at full resolution (paper text 1,
    reference 3)."""
    trans_kernel: int = 1
    """Kernel of the translation head C -> 1 (paper text 1, reference 3)."""
    head_pool: str = "voxel+patch"
    """Features pooled for the rotation / gripper / collide heads: "voxel" (max-pool of the
    decoded per-voxel features, C, as in the paper's text), "voxel+patch" (plus the max-pool of
    the Perceiver's patch output features, C + 2C) or "keypoints" (close to the reference: spatial
    softmax keypoints - the expected grid position of each channel, 3 numbers - and max-pools of
    the patch output features and of the decoded features u, plus the max-pool of the encoded
    voxels d0, C + 4*2C + 4C; the reference also takes d0's keypoints: one
    40^3 keypoint call with its backward took 0.05-0.09 s on the 2-core CPU) or
    "patch-keypoints" (the keypoints and max-pool of the patch output features and the max-pool
    of u, C + 4*2C: the keypoints on the coarse patch grid only, which cost almost nothing, where
    those of u at full resolution cost ~0.2 s of a 0.75 s train step on the Xeon).
    Max-pools say *what* is in the scene, not *where*; an orientation such as the yaw of a
    cabinet or the direction from a block to its target needs the where."""
    head_hidden: int = 256
    """Hidden layer (ReLU) between the pooled features and the three linear heads; 0 = none
    (the paper's text)."""
    head_proprio: bool = False
    """Also feed the proprioception straight to the global heads (not in the paper, where it
    reaches them only through the voxel tokens): the vector itself and the one-hot of the action
    index it encodes (``time_steps`` classes). Whether to close the gripper at a pre-grasp pose is
    mostly "open, and the second action", yet with the paper's wiring the gripper head of the
    ``cpu`` model copied the current gripper state on every open-drawer grasp sample after 1600
    steps, training samples included, and the policy hovered at the handle. The raw time alone
    did not fix it: consecutive actions differ by 2 / (time_steps - 1) = 0.083 in it, a signal
    that small linear weights need many steps to separate; the one-hot separates them at once."""
    time_steps: int = 25
    """Actions per episode that the proprio time is normalised by (the data contract's
    ``episode_length``): time = (1 - t / (time_steps - 1)) * 2 - 1 for action index t."""
    subpatch_logits: bool = False
    """Add a learned sub-patch term to the translation Q (not in the paper or the reference): one
    linear layer per patch maps its decoded features to a logit for each of its ``patch_size^3``
    voxels (a 3-D pixel shuffle, Shi et al. 2016), added to the translation head's output;
    zero-initialised, so training starts from the plain decoder. The decoded features are a
    trilinear ramp inside a patch: a target in free space (a pre-grasp 8 cm from the handle, the
    pose above a button), where the per-voxel skip features are empty, can only be placed by that
    ramp and the small convs after it, and the ``cpu`` model hit the exact voxel of held-out
    keyframes 4-9 % of the time while within one voxel 38-62 %."""
    subvoxel_sigma: float = 0.0
    """Not an architecture setting but how to read the translation Q (not in the paper): 0 = act
    at the argmax voxel's centre (the paper); > 0 = the model was trained against Gaussian targets
    of this std (voxels) centred on the continuous target (``TrainConfig.subvoxel_targets``), and
    the agent refines the argmax voxel to a continuous position within it
    (``peract_model.losses.subvoxel_refine``). On a coarse grid the voxel centre alone can be half
    a voxel off (1.25 cm per axis at 40^3 over 1 m), which is the whole grasp tolerance of some
    handles."""
    action_index_conditioning: bool = False
    """Give the translation path the one-hot of the action index too (not in the paper): it joins
    the proprio encoder's input (the proprio features tiled over the voxel tokens) and, with
    ``lang_film``, the FiLM's input, so the per-voxel features a translation Q is read from know
    which action is asked for. With only the raw time (consecutive actions 0.083 apart) the ``cpu``
    model placed open drawer's grasp 2.5 cm short of the handle towards the pre-grasp on its own
    *training* keyframes after 1600 steps, and the third action of push buttons and slide block
    20 cm off, at a neighbouring action's target: ``head_proprio``'s fix for the global heads,
    carried to the translation."""
    lang_film: bool = False
    """Also condition the per-voxel features on the goal (not in the paper): the mean of the valid
    language token features, through one linear layer, scales and shifts each channel of the 1x1x1
    voxel encoding before its ReLU (FiLM, Perez et al. 2018; CLIPort fuses language into its
    decoder features in the same spirit). In the paper's network the goal reaches the voxels only
    through the latents, whose one cross-attention over ~8 word tokens and G^3 voxel tokens learns
    to weight the words slowly; with FiLM the encoding a translation Q is read from can select,
    say, red voxels for "red" from the first steps. Zero goal features (``--no-language``) give the
    same scale and shift for every goal."""

    # ------------------------------------------------------------------------------------------
    @property
    def grid_size(self) -> int:
        """Patches per side, N / patch_size."""
        return self.voxel_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size ** 3

    @property
    def token_dim(self) -> int:
        """Width of the input tokens (patch features + proprio features)."""
        return 2 * self.voxel_channels

    def validate(self) -> "PerceiverConfig":
        """Raise ValueError with a clear message if the configuration cannot be built."""
        def positive(name):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PerceiverConfig.{name} must be a positive int, got {v!r}")

        for name in ("voxel_size", "in_channels", "patch_size", "voxel_channels", "num_latents",
                     "latent_dim", "num_heads", "head_dim", "cross_heads", "cross_head_dim",
                     "ff_mult", "lang_dim", "lang_tokens", "rotation_bins", "grip_classes",
                     "collide_classes", "decoder_patch_kernel", "fuse_kernel", "trans_kernel"):
            positive(name)
        if not isinstance(self.time_steps, int) or isinstance(self.time_steps, bool) or self.time_steps < 2:
            raise ValueError(f"PerceiverConfig.time_steps must be an int >= 2, got {self.time_steps!r}")
        if isinstance(self.subvoxel_sigma, bool) or not isinstance(self.subvoxel_sigma, (int, float)) \
                or not self.subvoxel_sigma >= 0:
            raise ValueError(f"PerceiverConfig.subvoxel_sigma must be a number >= 0, got {self.subvoxel_sigma!r}")
        for name in ("num_layers", "proprio_dim", "decoder_kernel", "head_hidden"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"PerceiverConfig.{name} must be a non-negative int, got {v!r}")
        if self.voxel_size % self.patch_size != 0:
            raise ValueError(
                f"PerceiverConfig.voxel_size ({self.voxel_size}) must be divisible by patch_size "
                f"({self.patch_size}); e.g. voxel_size "
                f"{max(self.patch_size, self.voxel_size // self.patch_size * self.patch_size)} or "
                f"{(self.voxel_size // self.patch_size + 1) * self.patch_size}")
        for name in ("decoder_patch_kernel", "decoder_kernel", "fuse_kernel", "trans_kernel"):
            k = getattr(self, name)
            if k > 0 and k % 2 == 0:
                raise ValueError(f"PerceiverConfig.{name} must be odd (same padding), got {k}")
        if not (0.0 <= float(self.dropout) < 1.0):
            raise ValueError(f"PerceiverConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if self.head_pool not in HEAD_POOLS:
            raise ValueError(f"PerceiverConfig.head_pool must be one of {HEAD_POOLS}, got {self.head_pool!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PerceiverConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError (catches stale configs)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown PerceiverConfig fields: {unknown}")
        return cls(**dict(d)).validate()

    def replace(self, **changes) -> "PerceiverConfig":
        return dataclasses.replace(self, **changes).validate()


# ----------------------------------------------------------------------------------------------
# Transformer blocks
# ----------------------------------------------------------------------------------------------

class GEGLU(nn.Module):
    def forward(self, x):
        x, gates = x.chunk(2, dim=-1)
        return x * F.gelu(gates)


class FeedForward(nn.Module):
    """Pre-LayerNorm GEGLU MLP (residual added by the caller)."""

    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.net = nn.Sequential(nn.Linear(dim, dim * mult * 2), GEGLU(), nn.Linear(dim * mult, dim))

    def forward(self, x):
        return self.net(self.norm(x))


class Attention(nn.Module):
    """Multi-head (cross-)attention with pre-LayerNorm on queries and context.

    ``mask``: (B, L_context) bool, True = the context token takes part.
    """

    def __init__(self, query_dim: int, context_dim: int | None, heads: int, head_dim: int,
                 dropout: float = 0.0):
        super().__init__()
        self.self_attention = context_dim is None
        context_dim = query_dim if context_dim is None else context_dim
        inner = heads * head_dim
        self.heads, self.head_dim, self.dropout = heads, head_dim, float(dropout)
        self.norm = nn.LayerNorm(query_dim)
        self.norm_context = None if self.self_attention else nn.LayerNorm(context_dim)
        self.to_q = nn.Linear(query_dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, query_dim)

    def forward(self, x, context=None, mask=None):
        x = self.norm(x)
        context = x if self.self_attention else self.norm_context(context)
        b, lq, _ = x.shape
        lk = context.shape[1]
        h, d = self.heads, self.head_dim
        q = self.to_q(x).view(b, lq, h, d).transpose(1, 2)
        k, v = self.to_kv(context).view(b, lk, 2, h, d).permute(2, 0, 3, 1, 4).unbind(0)
        attn_mask = None if mask is None else mask[:, None, None, :]
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(out.transpose(1, 2).reshape(b, lq, h * d))


class Block(nn.Module):
    """x = x + attn(x, context); x = x + mlp(x)."""

    def __init__(self, dim: int, context_dim: int | None, heads: int, head_dim: int, ff_mult: int,
                 dropout: float):
        super().__init__()
        self.attn = Attention(dim, context_dim, heads, head_dim, dropout)
        self.ff = FeedForward(dim, ff_mult)

    def forward(self, x, context=None, mask=None):
        x = x + self.attn(x, context, mask)
        return x + self.ff(x)


def action_index_one_hot(proprio: torch.Tensor, time_steps: int) -> torch.Tensor:
    """(B, proprio_dim) with the normalised time last -> (B, time_steps) one-hot of the action index
    ``t`` (the inverse of time = (1 - t / (time_steps - 1)) * 2 - 1, rounded and clipped)."""
    if proprio.shape[-1] == 0:
        return proprio.new_zeros(proprio.shape[0], time_steps)
    t = torch.round((1.0 - (proprio[:, -1].float() + 1.0) / 2.0) * (time_steps - 1))
    return F.one_hot(t.clamp(0, time_steps - 1).long(), time_steps).float()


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


def _conv(cin: int, cout: int, k: int, stride: int = 1, padding: int | None = None) -> nn.Conv3d:
    return nn.Conv3d(cin, cout, k, stride=stride, padding=k // 2 if padding is None else padding)


def _shift_ranges(d: int, n: int) -> tuple[slice, slice]:
    """Output positions x in the first slice read input position x + d (the second slice); the
    rest of the input lies in the zero padding."""
    return slice(max(0, -d), n - max(0, d)), slice(max(0, d), n - max(0, -d))


def _tap_slices(k: int, n: int) -> list[tuple[int, tuple[slice, ...], tuple[slice, ...]]]:
    """For every tap of a cubic 'same' kernel (row-major, as in a Conv3d weight) on an n^3 grid:
    (tap index, output slices along x, y, z, the input slices they read)."""
    r = k // 2
    taps = []
    for t, offset in enumerate((i - r, j - r, l - r) for i in range(k) for j in range(k) for l in range(k)):
        ranges = [_shift_ranges(d, n) for d in offset]
        taps.append((t, tuple(o for o, _ in ranges), tuple(i for _, i in ranges)))
    return taps


def _linear_upsample_matrix(g: int, scale: int, dtype: torch.dtype, device) -> torch.Tensor:
    """(g * scale, g) matrix of 1-D linear interpolation with ``align_corners=False`` (PyTorch's
    rule: source = (i + 0.5) / scale - 0.5, clamped at the first cell; the last clamps by index)."""
    dst = torch.arange(g * scale, dtype=torch.float64)
    src = ((dst + 0.5) / scale - 0.5).clamp(min=0.0)
    i0 = src.floor().long().clamp(max=g - 1)
    i1 = (i0 + 1).clamp(max=g - 1)
    w1 = src - i0
    m = torch.zeros(g * scale, g, dtype=torch.float64)
    rows = torch.arange(g * scale)
    m.index_put_((rows, i0), 1.0 - w1, accumulate=True)
    m.index_put_((rows, i1), w1, accumulate=True)
    return m.to(dtype=dtype, device=device)


def upsample_trilinear(u: torch.Tensor, scale: int) -> torch.Tensor:
    """``F.interpolate(u, scale_factor=scale, mode="trilinear", align_corners=False)`` for a cubic
    (B, C, G, G, G) grid, as three 1-D interpolations done by matmul, in u's memory layout.

    Same weights, so the same result up to float rounding. PyTorch's CPU kernel is slow for a
    channels-first input (single-thread inference: 42 ms at batch 1, 90 ms forward at batch 4)
    and its backward is a scatter; the matmuls take 4-9 ms and their backward is matmuls too
    (train step, batch 4, channels_last: 28 -> 13 ms forward + backward)."""
    b, c, g = u.shape[0], u.shape[1], u.shape[2]
    if tuple(u.shape[2:]) != (g, g, g):
        raise ValueError(f"upsample_trilinear needs a cubic grid, got {tuple(u.shape)}")
    n = g * scale
    m = _linear_upsample_matrix(g, scale, u.dtype, u.device)
    if u.is_contiguous(memory_format=torch.channels_last_3d) and not u.is_contiguous():
        x = u.permute(0, 2, 3, 4, 1)                                   # (B, G, G, G, C), a view
        x = torch.matmul(m, x.reshape(b, g, g * g * c))                # along x: (B, N, G*G*C)
        x = torch.matmul(m, x.reshape(b * n, g, g * c))                # along y: (B*N, N, G*C)
        x = torch.matmul(m, x.reshape(b * n * n, g, c))                # along z: (B*N*N, N, C)
        return x.view(b, n, n, n, c).permute(0, 4, 1, 2, 3)            # channels_last_3d
    x = u.reshape(b * c * g * g, g) @ m.t()                            # along z: (B*C*G*G, N)
    x = torch.matmul(m, x.view(b * c * g, g, n))                       # along y: (B*C*G, N, N)
    x = torch.matmul(m, x.view(b * c, g, n * n))                       # along x: (B*C, N, N*N)
    return x.view(b, c, n, n, n)


def pixel_shuffle_3d(x: torch.Tensor, scale: int) -> torch.Tensor:
    """(B, C * s^3, G, G, G) -> (B, C, G*s, G*s, G*s): channel ``c * s^3 + (a * s + b) * s + d`` of
    patch (i, j, k) becomes voxel (i*s + a, j*s + b, k*s + d) of channel c; kept in x's memory
    layout (channels_last_3d in, channels_last_3d out)."""
    b, cs, g = x.shape[0], x.shape[1], x.shape[2]
    c = cs // scale ** 3
    if cs != c * scale ** 3 or tuple(x.shape[2:]) != (g, g, g):
        raise ValueError(f"pixel_shuffle_3d needs (B, C * {scale}^3, G, G, G), got {tuple(x.shape)}")
    channels_last = x.is_contiguous(memory_format=torch.channels_last_3d) and not x.is_contiguous()
    y = x.reshape(b, c, scale, scale, scale, g, g, g).permute(0, 1, 5, 2, 6, 3, 7, 4)
    n = g * scale
    if channels_last:
        return y.permute(0, 2, 3, 4, 5, 6, 7, 1).reshape(b, n, n, n, c).permute(0, 4, 1, 2, 3)
    return y.reshape(b, c, n, n, n)


class _SingleOutputConv3dFunction(torch.autograd.Function):
    """Zero-padded 'same' Conv3d with one output channel, as one GEMM to the k^3 taps followed by
    k^3 shifted adds. oneDNN has no good kernel for a single output channel (on the Xeon here the
    32 -> 1 kernel-3 translation head took 0.15 s of a 0.65 s train step); this is the same sum
    in another order, 3.3x faster at batch 4 (``bench/translation_head.py``). Weight shape and
    result are those of ``nn.Conv3d``."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        b, c, n = u.shape[0], u.shape[1], u.shape[-1]
        k = weight.shape[-1]
        taps = weight.reshape(c, k ** 3).t().to(u.dtype)              # (k^3, C)
        flat = u.permute(0, 2, 3, 4, 1).reshape(b * n ** 3, c)          # a view for channels_last u
        per_tap = torch.mm(taps, flat.t()).view(k ** 3, b, n, n, n)
        out = per_tap.new_zeros(b, n, n, n)
        for t, (ox, oy, oz), (ix, iy, iz) in _tap_slices(k, n):
            out[:, ox, oy, oz] += per_tap[t, :, ix, iy, iz]
        if bias is not None:
            out += bias.to(out.dtype)
        ctx.save_for_backward(flat, taps)
        ctx.meta = (u.shape, u.dtype, weight.shape, weight.dtype, bias is not None, k,
                    u.is_contiguous(memory_format=torch.channels_last_3d) and not u.is_contiguous())
        return out.unsqueeze(1)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        flat, taps = ctx.saved_tensors
        u_shape, u_dtype, w_shape, w_dtype, has_bias, k, channels_last = ctx.meta
        b, c, n = u_shape[0], u_shape[1], u_shape[-1]
        g = grad_out[:, 0].to(flat.dtype)
        grad_taps = g.new_zeros(k ** 3, b, n, n, n)
        for t, (ox, oy, oz), (ix, iy, iz) in _tap_slices(k, n):
            grad_taps[t, :, ix, iy, iz] = g[:, ox, oy, oz]
        grad_taps = grad_taps.view(k ** 3, -1)
        grad_u = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_u = torch.mm(grad_taps.t(), taps).view(b, n, n, n, c).permute(0, 4, 1, 2, 3)
            grad_u = grad_u.to(u_dtype) if channels_last else grad_u.contiguous().to(u_dtype)
        if ctx.needs_input_grad[1]:
            grad_w = torch.mm(grad_taps, flat).t().reshape(w_shape).to(w_dtype)
        if has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum().reshape(1).to(w_dtype)
        return grad_u, grad_w, grad_b


class SingleOutputConv3d(nn.Conv3d):
    """``nn.Conv3d(cin, 1, k, padding=k // 2)`` (same parameters, same state dict) computed by
    :class:`_SingleOutputConv3dFunction` when k > 1: the translation head."""

    def __init__(self, cin: int, k: int):
        super().__init__(cin, 1, k, padding=k // 2)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        if self.kernel_size[0] == 1 or u.shape[-1] != u.shape[-2] or u.shape[-1] != u.shape[-3]:
            return super().forward(u)
        return _SingleOutputConv3dFunction.apply(u, self.weight, self.bias)


class ConcatConv3d(nn.Conv3d):
    """``nn.Conv3d(sum of the parts' channels, cout, k, padding=k // 2)`` applied to
    ``torch.cat(parts, dim=1)`` (same parameters, same state dict), computed as the sum of one conv
    per part with its slice of the weight: the concatenation at full resolution is never written,
    nor split again in backward (the 2 x 32 -> 32 fusion conv at 40^3, batch 4: 68 -> 56 ms
    forward + backward)."""

    def __init__(self, cin: int, cout: int, k: int):
        super().__init__(cin, cout, k, padding=k // 2)

    def forward(self, *parts: torch.Tensor) -> torch.Tensor:
        if sum(x.shape[1] for x in parts) != self.in_channels:
            raise ValueError(f"the parts have {[x.shape[1] for x in parts]} channels, the conv takes {self.in_channels}")
        out, start = None, 0
        for i, x in enumerate(parts):
            w = self.weight[:, start:start + x.shape[1]]
            y = F.conv3d(x, w, self.bias if i == 0 else None, padding=self.padding)
            out = y if out is None else out + y
            start += x.shape[1]
        return out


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
        steps = cfg.time_steps if cfg.action_index_conditioning else 0
        self.lang_film = nn.Linear(cfg.lang_dim + steps, 2 * c) if cfg.lang_film else None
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
        self.full_conv = _conv(c, c, cfg.decoder_kernel) if cfg.decoder_kernel > 0 else None
        # A kernel-1 post-upsampling conv commutes with the upsampling (module docstring): run it on
        # the patch grid. False runs it at full resolution as the reference does (same function;
        # the tests and bench/decoder.py compare the two).
        self.conv_before_upsample = cfg.decoder_kernel == 1
        self.subpatch = _conv(c, cfg.patch_size ** 3, 1) if cfg.subpatch_logits else None
        self.fuse = ConcatConv3d(2 * c, c, cfg.fuse_kernel)
        self.trans_head = SingleOutputConv3d(c, cfg.trans_kernel)

        # global heads
        pool_dim = head_pool_dim(cfg)
        # not persistent: derived from the config, so checkpoints stay the same set of tensors
        if cfg.head_pool == "keypoints":
            self.register_buffer("voxel_coords", grid_coordinates(cfg.voxel_size), persistent=False)
        if cfg.head_pool in ("keypoints", "patch-keypoints"):
            self.register_buffer("patch_coords", grid_coordinates(g), persistent=False)
        if cfg.head_hidden > 0:
            self.head_mlp = nn.Sequential(nn.Linear(pool_dim, cfg.head_hidden), nn.ReLU())
            head_in = cfg.head_hidden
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
        cfg = self.cfg
        n, g, c = cfg.voxel_size, cfg.grid_size, cfg.voxel_channels
        if voxels.dim() != 5 or voxels.shape[1] != cfg.in_channels or tuple(voxels.shape[2:]) != (n, n, n):
            raise ValueError(f"voxels must be (B, {cfg.in_channels}, {n}, {n}, {n}), got {tuple(voxels.shape)}")
        b = voxels.shape[0]
        if lang_tokens.dim() != 3 or lang_tokens.shape[0] != b or lang_tokens.shape[2] != cfg.lang_dim \
                or lang_tokens.shape[1] > cfg.lang_tokens:
            raise ValueError(f"lang_tokens must be (B={b}, L<={cfg.lang_tokens}, {cfg.lang_dim}), "
                             f"got {tuple(lang_tokens.shape)}")
        n_lang = lang_tokens.shape[1]
        if lang_mask is not None:
            if tuple(lang_mask.shape) != (b, n_lang):
                raise ValueError(f"lang_mask must be ({b}, {n_lang}), got {tuple(lang_mask.shape)}")
            lang_mask = lang_mask.to(device=voxels.device, dtype=torch.bool)
        channels_last = voxels.dim() == 5 and not voxels.is_contiguous() and \
            voxels.is_contiguous(memory_format=torch.channels_last_3d)
        fmt = torch.channels_last_3d if channels_last else torch.contiguous_format

        # --- preprocessing -----------------------------------------------------------------
        d0 = self.voxel_encoder(voxels)                                # (B, C, N, N, N)
        step = action_index_one_hot(proprio, cfg.time_steps) if cfg.action_index_conditioning \
            else proprio.new_zeros(b, 0)
        if self.lang_film is not None:
            goal = masked_mean(lang_tokens, lang_mask)
            d0 = film(d0, self.lang_film(torch.cat([goal, step.to(goal.dtype)], -1)).to(d0.dtype))
        d0 = F.relu(d0)
        patches = F.relu(self.patchify(d0))                            # (B, C, G, G, G)
        vox_tok = patches.flatten(2).transpose(1, 2)                   # (B, G^3, C)
        if self.proprio_encoder is not None:
            prop_in = torch.cat([proprio.float(), step.float()], -1)
            prop = F.relu(self.proprio_encoder(prop_in.to(vox_tok.dtype)))  # (B, C)
        else:
            prop = self.proprio_const.expand(b, c)
        prop = prop.to(vox_tok.dtype)
        vox_tok = torch.cat([vox_tok, prop[:, None, :].expand(b, g ** 3, c)], dim=-1)  # (B, G^3, 2C)
        vox_tok = vox_tok + self.voxel_pos
        lang = self.lang_proj(lang_tokens) + self.lang_pos[:n_lang]      # (B, L, 2C)
        seq = torch.cat([lang.to(vox_tok.dtype), vox_tok], dim=1)       # (B, L + G^3, 2C)
        mask = None
        if lang_mask is not None:
            mask = torch.cat([lang_mask, lang_mask.new_ones(b, g ** 3)], dim=1)

        # --- PerceiverIO ---------------------------------------------------------------------
        x = self.latents.expand(b, -1, -1)
        x = self.encoder_cross(x, seq, mask)
        for layer in self.layers:
            x = layer(x)
        out_tok = self.decoder_cross(vox_tok, x)                        # (B, G^3, 2C)

        # --- decoder -------------------------------------------------------------------------
        pf = out_tok.view(b, g, g, g, -1).permute(0, 4, 1, 2, 3).contiguous(memory_format=fmt)
        u = F.relu(self.up_conv(pf))                                   # (B, C, G, G, G)
        fine = None if self.subpatch is None else pixel_shuffle_3d(self.subpatch(u), cfg.patch_size)  # (B, 1, N, N, N)
        if self.conv_before_upsample:
            u = F.relu(upsample_trilinear(self.full_conv(u), cfg.patch_size))  # = conv of the upsampled u
        else:
            u = upsample_trilinear(u, cfg.patch_size)                  # (B, C, N, N, N)
            if self.full_conv is not None:
                u = F.relu(self.full_conv(u))                          # (B, C, N, N, N)
        u = F.relu(self.fuse(d0, u.to(d0.dtype)))                       # conv of cat([d0, u]): (B, C, N, N, N)

        # --- heads ---------------------------------------------------------------------------
        trans = self.trans_head(u)                                     # (B, 1, N, N, N)
        if fine is not None:
            trans = trans + fine.to(trans.dtype)
        pooled = u.amax(dim=(2, 3, 4))
        if cfg.head_pool == "voxel+patch":
            pooled = torch.cat([pooled, out_tok.amax(dim=1).to(pooled.dtype)], dim=-1)
        elif cfg.head_pool == "keypoints":
            kp = [d0.amax(dim=(2, 3, 4)).float(),
                  spatial_softmax_keypoints(pf, self.patch_coords), out_tok.amax(dim=1).float(),
                  spatial_softmax_keypoints(u, self.voxel_coords), pooled.float()]
            pooled = torch.cat(kp, dim=-1).to(u.dtype)
        elif cfg.head_pool == "patch-keypoints":
            kp = [spatial_softmax_keypoints(pf, self.patch_coords), out_tok.amax(dim=1).float(), pooled.float()]
            pooled = torch.cat(kp, dim=-1).to(u.dtype)
        if cfg.head_proprio:
            pooled = torch.cat([pooled, proprio.to(pooled.dtype),
                                action_index_one_hot(proprio, cfg.time_steps).to(pooled.dtype)], dim=-1)
        hidden = self.head_mlp(pooled)
        return {
            "trans": trans,
            "rot": self.rot_head(hidden).view(b, 3, cfg.rotation_bins),
            "grip": self.grip_head(hidden),
            "collide": self.collide_head(hidden),
        }


# ----------------------------------------------------------------------------------------------
# Size and cost without allocating
# ----------------------------------------------------------------------------------------------

def head_pool_dim(cfg: PerceiverConfig) -> int:
    """Width of the pooled feature vector the global heads read (see ``head_pool``)."""
    c, d = cfg.voxel_channels, cfg.token_dim
    pooled = {"voxel": c, "voxel+patch": c + d, "keypoints": c + 4 * d + 4 * c,
              "patch-keypoints": c + 4 * d}[cfg.head_pool]
    return pooled + (cfg.proprio_dim + cfg.time_steps if cfg.head_proprio else 0)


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
    # a kernel-1 post-upsampling conv runs on the patch grid (see the module docstring)
    post_up = (p3 if cfg.decoder_kernel == 1 else n3) * c * c * cfg.decoder_kernel ** 3
    full = (post_up if cfg.decoder_kernel > 1 else 0) + n3 * 2 * c * c * cfg.fuse_kernel ** 3 \
        + n3 * c * cfg.trans_kernel ** 3
    pool = head_pool_dim(cfg)
    hid = cfg.head_hidden or pool
    heads = (pool * cfg.head_hidden if cfg.head_hidden else 0) + \
        hid * (3 * cfg.rotation_bins + cfg.grip_classes + cfg.collide_classes)
    film_in = cfg.lang_dim + (cfg.time_steps if cfg.action_index_conditioning else 0)
    out = {
        "voxel_encoder": n3 * cfg.in_channels * c + (film_in * 2 * c if cfg.lang_film else 0),
        "patchify": p3 * c * c * cfg.patch_size ** 3,
        "perceiver": perceiver,
        "decoder_patch": p3 * d * c * cfg.decoder_patch_kernel ** 3 + (post_up if cfg.decoder_kernel == 1 else 0)
        + (p3 * c * cfg.patch_size ** 3 if cfg.subpatch_logits else 0),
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


__all__ = ["PerceiverConfig", "PerceiverActor", "count_parameters", "estimate_macs",
           "flop_split_text", "HEAD_POOLS", "grid_coordinates", "spatial_softmax_keypoints", "head_pool_dim"]

