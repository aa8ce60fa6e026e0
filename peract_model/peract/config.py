"""PerAct's configuration: the network with its :class:`Extensions`, the targets of its loss and its
optimiser, and the named presets (data only).

``paper``      Appendix B: 100^3 grid, 5^3 patches, 2048 x 512 latents, 6 layers; the reference's
               kernel-5 convs around the upsampling, which the text leaves open; one-hot targets,
               LAMB at a constant 5e-4.
``reference``  ``paper`` with the reference code's kernel-3 fusion conv and translation head.
``paper_cpu``  the paper's method at the ``cpu`` scale (40^3 grid, 4^3 patches, 32 channels,
               128 x 256 latents, 2 layers, kernel-3 / kernel-1 decoder convs), no extension.
``cpu``        ``paper_cpu`` plus every deviation that won on a 2-core CPU: the network extensions,
               the reference's kernel-3 translation head, no attention dropout, Gaussian sub-voxel
               targets and LAMB at 4e-3 with a wsd schedule. The default.
``smoke``      ``cpu``'s network at toy size for tests (dropout kept, so the tests cover its RNG),
               trained as the paper trains.

Sizes, costs and the runs behind each choice: docs/experiments.md.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from peract_data.actions import ROTATION_BINS
from peract_data.observation import EPISODE_LENGTH
from peract_model.losses import Targets
from peract_model.method import MethodConfig
from peract_model.optim import Optimizer


@dataclass(frozen=True)
class Extensions:
    """Deviations from the paper's network, each one switch; all off is the paper's method."""

    lang_film: bool = False
    """The mean goal token scales and shifts each channel of the 1x1x1 voxel encoding (FiLM)."""
    action_index_conditioning: bool = False
    """The one-hot action index joins the proprio encoder's input (and the FiLM's, with lang_film)."""
    head_proprio: bool = False
    """The global heads also read the proprio vector and the one-hot action index."""
    patch_keypoints: bool = False
    """The global heads also read the spatial-softmax keypoints and the max-pool of the patch features."""
    head_hidden: int = 0
    """Width of a ReLU layer between the pooled features and the three linear heads (0 = none)."""
    subpatch_logits: bool = False
    """A zero-initialised per-patch linear layer adds its own logit for each voxel of the patch to Q."""


@dataclass(frozen=True)
class PerceiverConfig(MethodConfig):
    """PerAct: the network of :class:`~peract_model.peract.modeling.PerceiverActor` with its
    extensions, its targets and its optimiser; the defaults are the paper's (Appendix B)."""

    voxel_size: int = 100
    """N: voxels per side of the input grid (N^3 translation classes); a multiple of patch_size."""
    in_channels: int = 10
    """Channels of the voxel grid (mean xyz, mean RGB, occupancy, normalised index)."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised time."""
    patch_size: int = 5
    """Kernel and stride of the patchify conv: (N / patch_size)^3 voxel tokens."""
    voxel_channels: int = 64
    """C: channels of the voxel encoding, patch and proprio features and decoded voxel features."""
    num_latents: int = 2048
    """Number of learned Perceiver latents."""
    latent_dim: int = 512
    """Width of each latent."""
    num_layers: int = 6
    """Self-attention layers on the latents."""
    num_heads: int = 8
    """Heads of the latent self-attention."""
    head_dim: int = 64
    """Width of each self-attention head."""
    cross_heads: int = 1
    """Heads of the input and output cross-attentions."""
    cross_head_dim: int = 64
    """Width of each cross-attention head."""
    ff_mult: int = 4
    """Hidden width of the GEGLU MLPs, as a multiple of the block width."""
    lang_dim: int = 512
    """Width of the language token features (set from the data: 512 CLIP, 384 MiniLM)."""
    lang_tokens: int = 77
    """Maximum number of language tokens (size of the language positional embedding)."""
    rotation_bins: int = ROTATION_BINS
    """Bins per Euler axis (72 = 5 degrees)."""
    grip_classes: int = 2
    """Gripper classes (closed, open)."""
    collide_classes: int = 2
    """Collision classes (avoid, ignore)."""
    dropout: float = 0.1
    """Attention dropout of the encoder cross-attention and the latent self-attention."""
    decoder_patch_kernel: int = 5
    """Kernel of the conv on the patch grid before the upsampling, 2C -> C (reference 5)."""
    decoder_kernel: int = 5
    """Kernel of the conv after the upsampling, C -> C (reference 5; kernel 1 runs on the patch grid)."""
    fuse_kernel: int = 1
    """Kernel of the conv fusing [skip, decoded] 2C -> C (paper 1, reference 3)."""
    trans_kernel: int = 1
    """Kernel of the translation head C -> 1 (paper 1, reference 3)."""
    episode_length: int = EPISODE_LENGTH
    """Actions per episode, which the proprio time is normalised by (set from the data contract)."""
    extensions: Extensions = field(default_factory=Extensions)
    """Deviations from the paper's network (:class:`Extensions`)."""
    targets: Targets = field(default_factory=Targets)
    """Translation and rotation targets of the loss, which fix the decoding (:class:`~peract_model.losses.Targets`)."""
    optimizer: Optimizer = field(default_factory=Optimizer)
    """LAMB and its schedule (:class:`~peract_model.optim.Optimizer`)."""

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
        def whole(name, v, minimum):
            if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
                raise ValueError(f"PerceiverConfig.{name} must be an int >= {minimum}, got {v!r}")

        for name in ("voxel_size", "in_channels", "patch_size", "voxel_channels", "num_latents",
                     "latent_dim", "num_heads", "head_dim", "cross_heads", "cross_head_dim",
                     "ff_mult", "lang_dim", "lang_tokens", "rotation_bins", "grip_classes",
                     "collide_classes", "decoder_patch_kernel", "decoder_kernel", "fuse_kernel", "trans_kernel"):
            whole(name, getattr(self, name), 1)
        for name in ("num_layers", "proprio_dim"):
            whole(name, getattr(self, name), 0)
        whole("episode_length", self.episode_length, 2)
        if not isinstance(self.extensions, Extensions):
            raise ValueError(f"PerceiverConfig.extensions must be an Extensions, got {self.extensions!r}")
        whole("extensions.head_hidden", self.extensions.head_hidden, 0)
        if self.voxel_size % self.patch_size != 0:
            raise ValueError(
                f"PerceiverConfig.voxel_size ({self.voxel_size}) must be divisible by patch_size "
                f"({self.patch_size}); e.g. voxel_size "
                f"{max(self.patch_size, self.voxel_size // self.patch_size * self.patch_size)} or "
                f"{(self.voxel_size // self.patch_size + 1) * self.patch_size}")
        for name in ("decoder_patch_kernel", "decoder_kernel", "fuse_kernel", "trans_kernel"):
            if getattr(self, name) % 2 == 0:
                raise ValueError(f"PerceiverConfig.{name} must be odd (same padding), got {getattr(self, name)}")
        if not (0.0 <= float(self.dropout) < 1.0):
            raise ValueError(f"PerceiverConfig.dropout must be in [0, 1), got {self.dropout!r}")
        self.targets.validate()
        self.optimizer.validate()
        return self

    def with_extensions(self, **changes) -> "PerceiverConfig":
        """This config with some extension switches changed."""
        return self.replace(extensions=dataclasses.replace(self.extensions, **changes))


PAPER = PerceiverConfig()
REFERENCE = PAPER.replace(fuse_kernel=3, trans_kernel=3)
PAPER_CPU = PAPER.replace(voxel_size=40, patch_size=4, voxel_channels=32, num_latents=128, latent_dim=256,
                          num_layers=2, head_dim=32, lang_dim=384, decoder_patch_kernel=3, decoder_kernel=1)
CPU_EXTENSIONS = Extensions(lang_film=True, action_index_conditioning=True, head_proprio=True,
                            patch_keypoints=True, head_hidden=256, subpatch_logits=True)
CPU_TARGETS = Targets(trans_label_sigma=1.0, rot_label_sigma=1.5, subvoxel_targets=True)
CPU_OPTIMIZER = Optimizer(lr=4e-3, lr_schedule="wsd")
CPU = PAPER_CPU.replace(dropout=0.0, trans_kernel=3, extensions=CPU_EXTENSIONS, targets=CPU_TARGETS,
                        optimizer=CPU_OPTIMIZER)
SMOKE = CPU.replace(voxel_size=20, patch_size=5, voxel_channels=16, num_latents=32, latent_dim=64, num_layers=1,
                    num_heads=2, cross_head_dim=32, ff_mult=2, lang_dim=64, dropout=0.1, trans_kernel=1,
                    targets=Targets(), optimizer=Optimizer()).with_extensions(head_hidden=64)

PRESETS: dict[str, PerceiverConfig] = {
    "paper": PAPER, "reference": REFERENCE, "paper_cpu": PAPER_CPU, "cpu": CPU, "smoke": SMOKE,
}
DEFAULT_PRESET = "cpu"

__all__ = ["PerceiverConfig", "Extensions", "PRESETS", "DEFAULT_PRESET", "PAPER", "REFERENCE", "PAPER_CPU", "CPU",
           "SMOKE"]
