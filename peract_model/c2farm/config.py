"""C2F-ARM-BC's configuration and its presets (data only).

``paper``  two 32^3 levels and the reference's network, trained as the paper trains PerAct.
``cpu``    a narrower network (8 channels), trained as the ``cpu`` PerAct preset is (Gaussian
           sub-voxel targets, LAMB at 4e-3 with a wsd schedule).
``smoke``  toy size for tests.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from peract_data.actions import ROTATION_BINS
from peract_model.losses import Targets
from peract_model.method import MethodConfig, check_ints
from peract_model.optim import Optimizer


@dataclass(frozen=True)
class C2FARMConfig(MethodConfig):
    """C2F-ARM-BC: the network, its targets and its optimiser; the defaults are the paper's (two 32^3
    levels, a 0.15 m cube, PerAct's one-hot targets and optimiser) and the reference's network (64
    channels, 32-channel Inception bottlenecks, 128-wide MLP)."""

    voxel_sizes: tuple[int, ...] = (32, 32)
    """Voxels per side of each level's grid (multiples of 8: four U-Net scales)."""
    crop_size: float = 0.15
    """Side in metres of the cube every level after the first voxelizes around the previous one's voxel."""
    kernels: int = 64
    """Channels of the U-Net's first scale (a multiple of 4: the Inception branches)."""
    inception_latent: int = 32
    """Channels of the Inception blocks' 1x1 bottlenecks."""
    dense_feats: int = 128
    """Width of the MLP of the rotation / gripper / collide heads."""
    in_channels: int = 10
    """Channels of the voxel grids (mean xyz, mean RGB, occupancy, normalised index)."""
    proprio_dim: int = 4
    """Proprioception: gripper open, two finger positions, normalised time."""
    lang_dim: int = 512
    """Width of the language features (set from the data: 512 CLIP, 384 MiniLM)."""
    rotation_bins: int = ROTATION_BINS
    """Bins per Euler axis (72 = 5 degrees)."""
    lang_dropout: float = 0.0
    """Dropout after the language products (the reference's lingunet_dropout)."""
    targets: Targets = field(default_factory=Targets)
    """Translation and rotation targets of every level's loss (:class:`~peract_model.losses.Targets`)."""
    optimizer: Optimizer = field(default_factory=Optimizer)
    """LAMB and its schedule (:class:`~peract_model.optim.Optimizer`)."""

    def validate(self) -> "C2FARMConfig":
        check_ints(self, ("voxel_sizes", "kernels", "inception_latent", "dense_feats", "in_channels", "lang_dim",
                          "rotation_bins"))
        check_ints(self, ("proprio_dim",), 0)
        if any(n % 8 for n in self.voxel_sizes) or len(self.voxel_sizes) < 1:
            raise ValueError(f"C2FARMConfig.voxel_sizes must be multiples of 8, got {self.voxel_sizes}")
        if self.kernels % 4:
            raise ValueError(f"C2FARMConfig.kernels must be a multiple of 4, got {self.kernels}")
        if not self.crop_size > 0:
            raise ValueError(f"C2FARMConfig.crop_size must be > 0, got {self.crop_size}")
        self.targets.validate()
        self.optimizer.validate()
        return self


PRESETS = {"paper": C2FARMConfig(),
           "cpu": C2FARMConfig(kernels=8, inception_latent=8, dense_feats=64,
                               targets=Targets(trans_label_sigma=1.0, rot_label_sigma=1.5, subvoxel_targets=True),
                               optimizer=Optimizer(lr=4e-3, lr_schedule="wsd")),
           "smoke": C2FARMConfig(voxel_sizes=(16, 16), kernels=4, inception_latent=4, dense_feats=16)}

__all__ = ["C2FARMConfig", "PRESETS"]
