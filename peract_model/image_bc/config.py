"""Image-BC's configurations (CNN and ViT) and their presets (data only).

``paper``  the reference's networks (``bc_lang``, ``vit_bc_lang``), trained as the paper trains PerAct.
``cpu``    the same networks, trained as the ``cpu`` PerAct preset is (LAMB at 4e-3, wsd).
``smoke``  toy size for tests.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from peract_model.method import MethodConfig, check_ints
from peract_model.optim import Optimizer


@dataclass(frozen=True)
class ImageBCCNNConfig(MethodConfig):
    """Image-BC (CNN); the defaults are the reference's ``bc_lang`` network."""

    camera: str = "front"
    """The one camera it sees (the paper stresses single-view; front sees the whole workspace)."""
    image_size: int = 128
    """Pixels per side of the camera image (set from the data contract)."""
    stem_channels: int = 16
    """Channels of each stream's first conv (RGB and point map)."""
    stem_kernel: int = 5
    """Kernel of the stream convs."""
    filters: tuple[int, ...] = (32, 64, 64)
    """Channels of the FiLM-conditioned 3x3 stride-2 convs."""
    fc: tuple[int, ...] = (128, 64)
    """Hidden widths of the MLP after the global max-pool."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised time."""
    lang_dim: int = 512
    """Width of the language features (set from the data: 512 CLIP, 384 MiniLM)."""
    optimizer: Optimizer = field(default_factory=Optimizer)
    """LAMB and its schedule (:class:`~peract_model.optim.Optimizer`)."""

    def validate(self) -> "ImageBCCNNConfig":
        check_ints(self, ("image_size", "stem_channels", "stem_kernel", "filters", "fc", "lang_dim"))
        check_ints(self, ("proprio_dim",), 0)
        self.optimizer.validate()
        return self



@dataclass(frozen=True)
class ImageBCViTConfig(MethodConfig):
    """Image-BC (ViT); the defaults are the reference's ``vit_bc_lang`` network."""

    camera: str = "front"
    """The one camera it sees (the paper stresses single-view; front sees the whole workspace)."""
    image_size: int = 128
    """Pixels per side of the camera image (set from the data contract); a multiple of patch_size."""
    patch_size: int = 8
    """Pixels per side of a ViT patch (16 x 16 patches at 128 px)."""
    dim: int = 64
    """Width of the patch tokens."""
    depth: int = 6
    """Transformer layers."""
    heads: int = 8
    """Attention heads."""
    head_dim: int = 64
    """Width of each attention head."""
    ff_mult: int = 1
    """Hidden width of the MLPs as a multiple of dim (the reference's mlp_dim 64)."""
    dropout: float = 0.1
    """Attention dropout."""
    emb_dropout: float = 0.1
    """Dropout on the patch embeddings."""
    filters: tuple[int, ...] = (64, 96, 128)
    """Channels of the FiLM-conditioned 1x1 convs on the token map."""
    fc: tuple[int, ...] = (128, 64)
    """Hidden widths of the MLP after the global max-pool."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised time."""
    lang_dim: int = 512
    """Width of the language features (set from the data: 512 CLIP, 384 MiniLM)."""
    optimizer: Optimizer = field(default_factory=Optimizer)
    """LAMB and its schedule (:class:`~peract_model.optim.Optimizer`)."""

    def validate(self) -> "ImageBCViTConfig":
        check_ints(self, ("image_size", "patch_size", "dim", "depth", "heads", "head_dim", "ff_mult", "filters",
                          "fc", "lang_dim"))
        check_ints(self, ("proprio_dim",), 0)
        if self.image_size % self.patch_size:
            raise ValueError(f"ImageBCViTConfig.image_size ({self.image_size}) must be a multiple of patch_size "
                             f"({self.patch_size}); render the demos at a multiple of it or change patch_size")
        for name in ("dropout", "emb_dropout"):
            if not 0.0 <= float(getattr(self, name)) < 1.0:
                raise ValueError(f"ImageBCViTConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")
        self.optimizer.validate()
        return self


CPU_OPTIMIZER = Optimizer(lr=4e-3, lr_schedule="wsd")
CNN_PRESETS = {"paper": ImageBCCNNConfig(), "cpu": ImageBCCNNConfig(optimizer=CPU_OPTIMIZER),
               "smoke": ImageBCCNNConfig(stem_channels=4, filters=(8, 8, 8), fc=(16,))}
VIT_PRESETS = {"paper": ImageBCViTConfig(), "cpu": ImageBCViTConfig(optimizer=CPU_OPTIMIZER),
               "smoke": ImageBCViTConfig(dim=16, depth=1, heads=2, head_dim=8, filters=(8, 8, 8), fc=(16,))}

__all__ = ["ImageBCCNNConfig", "ImageBCViTConfig", "CNN_PRESETS", "VIT_PRESETS"]
