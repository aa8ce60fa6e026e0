"""RVT's configuration and its presets (data only).

``paper``  RVT-2's scale: 224 px views, 14 px patches, a 512-wide ViT of 4 per-view and 4 joint
           layers; LAMB with warm-up then cosine decay.
``cpu``    64 px views, 8 px patches (64 tokens a view), a 128-wide ViT of 1 per-view and 2 joint
           layers with 2x MLPs (sized for the budget of 5x the samples per second of PerAct's ``cpu``),
           trained the same way at a 2-core CPU's batch.
``smoke``  toy size for tests.
``cpu_zoom``, ``smoke_zoom``  ``cpu`` and ``smoke`` with RVT-2's second, zoomed stage (a 0.25 m cube: x4).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from peract_data.actions import ROTATION_BINS
from peract_model.method import MethodConfig, check_ints
from peract_model.optim import Optimizer

VIEW_CHANNELS = 9
"""Channels of a rendered view: RGB, workspace xyz, depth, the pixel's 2-d location code."""


@dataclass(frozen=True)
class Zoom:
    """RVT-2's coarse-to-fine second stage: a second network renders the cloud inside a cube around
    the first stage's point (training: around the target, offset) for a finer translation and the
    rotation, gripper and collision heads; the first stage then predicts translation only."""

    size: float = 0.0
    """Side in metres of the second stage's cube (0: one stage, RVT)."""
    jitter: float = 0.05
    """Training: the cube's centre is the target plus a uniform offset of up to this many metres per
    axis, so the second stage learns to correct the first (RVT-2: 5 cm of a 1 m scene)."""


@dataclass(frozen=True)
class RVTConfig(MethodConfig):
    """RVT: the renderer's resolution, the multi-view transformer, its heatmap target and its
    optimiser; the defaults are RVT-2's scale (one stage, no zoom)."""

    image_size: int = 224
    """Pixels per side of each orthographic view (and lattice points per side of the readout)."""
    patch_size: int = 14
    """Side of a view's square patches: (image_size / patch_size)^2 tokens a view."""
    dim: int = 512
    """Width of the tokens."""
    view_layers: int = 4
    """Transformer layers within each view (attention over its own patches)."""
    joint_layers: int = 4
    """Transformer layers over every view's patches and the language tokens together."""
    heads: int = 8
    """Attention heads (dim / heads wide each)."""
    ff_mult: int = 4
    """Hidden width of the GEGLU MLPs, as a multiple of dim."""
    decoder_channels: int = 32
    """Channels of the full-resolution features the heatmap is read from (pixel-shuffled tokens + a
    1x1 conv of the rendered view)."""
    head_hidden: int = 512
    """Width of the MLP of the rotation, gripper and collision heads."""
    heatmap_sigma: float = 1.5
    """Std in pixels of the Gaussian heatmap target around the target's projection."""
    heatmap_truncate: float = 3.0
    """The Gaussian target is zero beyond this many sigmas (then renormalised)."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised time."""
    lang_dim: int = 512
    """Width of the language token features (set from the data: 512 CLIP, 384 MiniLM)."""
    lang_tokens: int = 77
    """Maximum number of language tokens (size of their positional embedding)."""
    rotation_bins: int = ROTATION_BINS
    """Bins per Euler axis (72 = 5 degrees)."""
    optimizer: Optimizer = field(default_factory=lambda: Optimizer(lr=2.4e-3, lr_schedule="warmup_cosine"))
    """LAMB and its schedule (:class:`~peract_model.optim.Optimizer`)."""
    zoom: Zoom = field(default_factory=Zoom)
    """RVT-2's second stage (:class:`Zoom`; off by default)."""

    @property
    def grid_size(self) -> int:
        """Patches per side of a view."""
        return self.image_size // self.patch_size

    def validate(self) -> "RVTConfig":
        check_ints(self, ("image_size", "patch_size", "dim", "heads", "ff_mult", "decoder_channels", "head_hidden",
                          "lang_dim", "lang_tokens", "rotation_bins"))
        check_ints(self, ("view_layers", "joint_layers", "proprio_dim"), 0)
        if self.image_size % self.patch_size:
            raise ValueError(f"RVTConfig.image_size ({self.image_size}) must be a multiple of patch_size "
                             f"({self.patch_size})")
        if self.dim % self.heads:
            raise ValueError(f"RVTConfig.dim ({self.dim}) must be a multiple of heads ({self.heads})")
        if not (self.heatmap_sigma > 0 and self.heatmap_truncate > 0):
            raise ValueError(f"RVTConfig.heatmap_sigma and heatmap_truncate must be > 0, got "
                             f"{self.heatmap_sigma} and {self.heatmap_truncate}")
        zoom = self.zoom
        for name in ("size", "jitter"):
            v = getattr(zoom, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ValueError(f"RVTConfig.zoom.{name} must be a number of metres >= 0, got {v!r}")
        if zoom.size and zoom.jitter >= zoom.size / 2:
            raise ValueError(f"RVTConfig.zoom.jitter ({zoom.jitter}) must be below half of zoom.size ({zoom.size}): "
                             f"the target must stay inside its cube")
        self.optimizer.validate()
        return self


PAPER = RVTConfig()
CPU = PAPER.replace(image_size=64, patch_size=8, dim=128, view_layers=1, joint_layers=2, heads=4, ff_mult=2,
                    decoder_channels=8, head_hidden=256, optimizer=Optimizer(lr=2e-3, lr_schedule="warmup_cosine"))
SMOKE = CPU.replace(image_size=32, patch_size=8, dim=32, view_layers=1, joint_layers=1, heads=2, ff_mult=2,
                    decoder_channels=8, head_hidden=32, lang_dim=64)
CPU_ZOOM = CPU.replace(zoom=Zoom(size=0.25))
SMOKE_ZOOM = SMOKE.replace(zoom=Zoom(size=0.25))
PRESETS: dict[str, RVTConfig] = {"paper": PAPER, "cpu": CPU, "smoke": SMOKE, "cpu_zoom": CPU_ZOOM,
                                 "smoke_zoom": SMOKE_ZOOM}

__all__ = ["RVTConfig", "Zoom", "PRESETS", "PAPER", "CPU", "SMOKE", "CPU_ZOOM", "SMOKE_ZOOM", "VIEW_CHANNELS"]
