"""PerAct's behaviour-cloning loss and its metrics (pure functions).

The loss is the paper's sum of cross-entropies (§3.4):

    L = w_trans * CE(Q_trans over all N^3 voxels, target voxel)
      + w_rot   * sum over the 3 Euler axes of CE(Q_rot[axis] over rotation_bins, target bin)
      + w_grip  * CE(Q_grip, gripper open)      + w_collide * CE(Q_collide, ignore collisions)

with all weights 1 by default (the reference). Each cross-entropy is averaged over the batch.
With uniform logits the loss is ``log(N^3) + 3 log(bins) + log(2) + log(2)``.

Conventions
-----------
``outputs`` is the dict returned by :class:`peract_model.peract.modeling.PerceiverActor`:
``trans`` (B, 1, N, N, N) or (B, N, N, N), ``rot`` (B, 3, bins), ``grip`` (B, 2), ``collide`` (B, 2).

``targets`` is a dict of int tensors:

* ``trans_index`` (B, 3): voxel (i, j, k) with i along x — the grid convention of
  ``peract_data.voxels`` (``grid[:, i, j, k]``, flat index ``(i * N + j) * N + k``); or
  ``trans_flat`` (B,): that flat index. One of the two is required.
* ``rot_bins`` (B, 3): Euler bins (roll, pitch, yaw) as ``peract_data.actions``.
* ``grip`` (B,): 1 = open (``DiscreteAction.gripper_open``).
* ``collide`` (B,): 1 = ignore collisions (``DiscreteAction.ignore_collisions``), taken from the
  *target* keyframe.

Logits are cast to float32 before the softmax (safe under bf16 autocast).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from peract_data.actions import ROTATION_BINS
from peract_data.errors import ArtifactError
from peract_model.optim import check_finite


@dataclass(frozen=True)
class Targets:
    """The translation and rotation targets of the loss, which fix the decoding; the defaults are the
    paper's one-hot targets."""

    trans_label_sigma: float = 0.0
    """Std in voxels of a Gaussian translation target (0 = the paper's one-hot voxel)."""
    rot_label_sigma: float = 0.0
    """Std in bins of a circular Gaussian rotation target per Euler axis (0 = the paper's one-hot)."""
    subvoxel_targets: bool = False
    """Centre the Gaussian translation target on the continuous position, and decode within the argmax voxel."""

    def validate(self) -> "Targets":
        """``self``; ArtifactError naming the option for a bad value."""
        for name in ("trans_label_sigma", "rot_label_sigma"):
            check_finite(getattr(self, name), name)
        if self.trans_label_sigma < 0 or self.rot_label_sigma < 0:
            raise ArtifactError(f"--trans-label-sigma and --rot-label-sigma must be >= 0, got "
                                f"{self.trans_label_sigma} and {self.rot_label_sigma}")
        if not isinstance(self.subvoxel_targets, bool):
            raise ArtifactError(f"--subvoxel-targets must be true or false, got {self.subvoxel_targets!r}")
        if self.subvoxel_targets and self.trans_label_sigma <= 0:
            raise ArtifactError("--subvoxel-targets needs Gaussian translation targets; add --trans-label-sigma 1")
        return self

    @property
    def subvoxel_sigma(self) -> float:
        """The std that sub-voxel decoding inverts (:func:`subvoxel_refine`), 0 = voxel centres."""
        return float(self.trans_label_sigma) if self.subvoxel_targets else 0.0

    def loss_options(self) -> dict:
        """The keyword arguments of :func:`peract_loss` for these targets."""
        return {"trans_sigma": self.trans_label_sigma, "rot_sigma": self.rot_label_sigma,
                "subvoxel": self.subvoxel_targets}


@dataclass(frozen=True)
class LossWeights:
    trans: float = 1.0
    rot: float = 1.0
    grip: float = 1.0
    collide: float = 1.0


# ----------------------------------------------------------------------------------------------
# Index helpers
# ----------------------------------------------------------------------------------------------

def flat_voxel_index(index: torch.Tensor, voxel_size: int) -> torch.Tensor:
    """(..., 3) voxel indices (i, j, k) -> (...) flat C-order index ``(i * N + j) * N + k``."""
    index = index.long()
    return (index[..., 0] * voxel_size + index[..., 1]) * voxel_size + index[..., 2]


def unflatten_voxel_index(flat: torch.Tensor, voxel_size: int) -> torch.Tensor:
    """Inverse of :func:`flat_voxel_index`: (...) -> (..., 3)."""
    flat = flat.long()
    n = voxel_size
    return torch.stack([flat // (n * n), (flat // n) % n, flat % n], dim=-1)


def _trans_logits(trans: torch.Tensor) -> tuple[torch.Tensor, int]:
    """(B, 1, N, N, N) or (B, N, N, N) -> ((B, N^3) float32, N)."""
    if trans.dim() == 5:
        if trans.shape[1] != 1:
            raise ValueError(f"translation Q must have one channel, got {tuple(trans.shape)}")
        trans = trans[:, 0]
    if trans.dim() != 4 or not (trans.shape[1] == trans.shape[2] == trans.shape[3]):
        raise ValueError(f"translation Q must be (B, 1, N, N, N) or (B, N, N, N), got {tuple(trans.shape)}")
    n = trans.shape[-1]
    return trans.reshape(trans.shape[0], -1).float(), n


def _target_flat(targets: dict, n: int) -> torch.Tensor:
    if "trans_flat" in targets:
        return targets["trans_flat"].long().reshape(-1)
    if "trans_index" in targets:
        idx = targets["trans_index"].long()
        if idx.shape[-1] != 3:
            raise ValueError(f"trans_index must be (B, 3), got {tuple(idx.shape)}")
        if (idx < 0).any() or (idx >= n).any():
            raise ValueError(f"trans_index out of range [0, {n})")
        return flat_voxel_index(idx, n)
    raise KeyError("targets need 'trans_index' (B, 3) or 'trans_flat' (B,)")


# ----------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------

def translation_loss(trans: torch.Tensor, target_flat: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over all N^3 voxels, mean over the batch."""
    logits, _ = _trans_logits(trans)
    return F.cross_entropy(logits, target_flat.long())


def rotation_loss(rot: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Sum over the 3 axes of the per-axis cross-entropy (each a mean over the batch)."""
    rot = rot.float()
    b, axes, nb = rot.shape
    # mean over (batch, axis) times the number of axes = sum over axes of the batch means
    return F.cross_entropy(rot.reshape(b * axes, nb), bins.long().reshape(b * axes)) * axes


def _gaussian_offsets(sigma: float, dims: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer offsets within 2 sigma (Chebyshev box) in ``dims`` dimensions and their unnormalised
    Gaussian weights ``exp(-|o|^2 / (2 sigma^2))``."""
    r = max(1, int(math.ceil(2 * sigma)))
    axis = torch.arange(-r, r + 1)
    offsets = torch.cartesian_prod(*([axis] * dims)).reshape(-1, dims)
    return offsets, torch.exp(-(offsets.float() ** 2).sum(-1) / (2 * sigma ** 2))


def _box_cells(index: torch.Tensor, offsets: torch.Tensor, n: int):
    """The cells ``index`` (B, 3) + ``offsets`` (K, 3) of an n^3 grid: (B, K, 3) cells, their (B, K)
    flat indices (clamped to the grid) and a (B, K) mask of those inside it."""
    cells = index.long()[:, None, :] + offsets[None]
    inside = ((cells >= 0) & (cells < n)).all(-1)
    return cells, flat_voxel_index(cells.clamp(0, n - 1), n), inside


def soft_translation_loss(logits: torch.Tensor, target_flat: torch.Tensor, n: int, sigma: float,
                          centre: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of (B, N^3) logits against a Gaussian of std ``sigma`` voxels around each
    target voxel (truncated at 2 sigma and to the grid, renormalised), mean over the batch.
    Neighbouring voxels are then near-misses rather than as wrong as the far corner, which gives
    every step a denser gradient than the one-hot target (the paper's; ``sigma=0``).

    ``centre`` (B, 3) float: the continuous target in voxel coordinates (voxel ``i`` has its
    centre at ``i``; ``peract_data.voxels.point_to_voxel_coordinate``). The Gaussian is then centred there instead
    of on the target voxel's centre (the box stays the target voxel's), so the learned heat map
    keeps where in its voxel the target lies and ``policy.subvoxel_refine`` can read it back."""
    if sigma <= 0:
        return F.cross_entropy(logits, target_flat)
    offsets, w = _gaussian_offsets(sigma, 3)
    offsets, w = offsets.to(logits.device), w.to(logits.device)
    cells, flat, inside = _box_cells(unflatten_voxel_index(target_flat, n), offsets, n)
    if centre is not None:
        d2 = ((cells.float() - centre.float()[:, None, :]) ** 2).sum(-1)
        w = torch.exp(-d2 / (2 * sigma ** 2))
        w = torch.where(inside, w, torch.zeros((), device=logits.device))
    else:
        w = torch.where(inside, w[None], torch.zeros((), device=logits.device))
    w = w / w.sum(-1, keepdim=True)
    logp = logits.log_softmax(-1).gather(1, flat)
    return -(w * logp).sum(-1).mean()


def soft_rotation_loss(rot: torch.Tensor, bins: torch.Tensor, sigma: float) -> torch.Tensor:
    """:func:`rotation_loss` against a circular Gaussian of std ``sigma`` bins around each target
    bin (bin 0 and bin ``bins - 1`` are neighbours): a yaw between two seen in training then sits
    between their learned peaks instead of being a class of its own (``sigma=0``: one-hot)."""
    if sigma <= 0:
        return rotation_loss(rot, bins)
    rot = rot.float()
    b, axes, nb = rot.shape
    d = (torch.arange(nb, device=rot.device)[None, None] - bins.long()[..., None]) % nb
    d = torch.minimum(d, nb - d).float()
    target = torch.exp(-d ** 2 / (2 * sigma ** 2))
    target = target / target.sum(-1, keepdim=True)
    return -(target * rot.log_softmax(-1)).sum(-1).mean(0).sum()


def peract_loss(outputs: dict, targets: dict, weights: LossWeights = LossWeights(),
                with_metrics: bool = True, trans_sigma: float = 0.0,
                rot_sigma: float = 0.0, subvoxel: bool = False) -> dict[str, torch.Tensor]:
    """Total loss, per-head losses and (with ``with_metrics``) detached accuracies.
    ``trans_sigma`` (voxels) and ``rot_sigma`` (bins) > 0 replace the one-hot translation and
    rotation targets by Gaussians (:func:`soft_translation_loss`, :func:`soft_rotation_loss`);
    ``subvoxel`` centres the translation Gaussian on ``targets["trans_coord"]`` (B, 3), the
    continuous target in voxel coordinates (``peract_data.voxels.point_to_voxel_coordinate``).

    Returns ``loss`` (the weighted total, with grad), ``loss_trans``, ``loss_rot``, ``loss_grip``,
    ``loss_collide`` (with grad, unweighted) and the metrics of :func:`metrics`.
    """
    logits, n = _trans_logits(outputs["trans"])
    tflat = _target_flat(targets, n)
    centre = None
    if subvoxel:
        if "trans_coord" not in targets:
            raise KeyError("subvoxel targets need 'trans_coord' (B, 3), the continuous target in voxel coordinates")
        centre = targets["trans_coord"]
    l_trans = soft_translation_loss(logits, tflat, n, trans_sigma, centre)
    l_rot = soft_rotation_loss(outputs["rot"], targets["rot_bins"], rot_sigma)
    l_grip = F.cross_entropy(outputs["grip"].float(), targets["grip"].long().reshape(-1))
    l_coll = F.cross_entropy(outputs["collide"].float(), targets["collide"].long().reshape(-1))
    total = weights.trans * l_trans + weights.rot * l_rot + weights.grip * l_grip + weights.collide * l_coll
    out = {"loss": total, "loss_trans": l_trans, "loss_rot": l_rot, "loss_grip": l_grip,
           "loss_collide": l_coll}
    if with_metrics:
        out.update(metrics(outputs, targets))
    return out


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

@torch.no_grad()
def metrics(outputs: dict, targets: dict) -> dict[str, torch.Tensor]:
    """Accuracies (0-dim float tensors, means over the batch):

    ``acc_trans`` exact voxel; ``acc_trans_1vox`` within one voxel in each axis (Chebyshev
    distance <= 1); ``trans_err_vox`` mean Euclidean distance in voxels of the argmax;
    ``acc_rot_{x,y,z}`` exact bin per axis; ``acc_rot_{x,y,z}_1bin`` within one bin, cyclic
    (bin 0 and bin bins-1 are neighbours); ``acc_rot`` all three axes exact; ``acc_grip``,
    ``acc_collide``.
    """
    logits, n = _trans_logits(outputs["trans"])
    tflat = _target_flat(targets, n)
    pred = unflatten_voxel_index(logits.argmax(dim=1), n)
    tgt = unflatten_voxel_index(tflat, n)
    diff = (pred - tgt).abs()
    out = {
        "acc_trans": (diff.amax(dim=-1) == 0).float().mean(),
        "acc_trans_1vox": (diff.amax(dim=-1) <= 1).float().mean(),
        "trans_err_vox": diff.float().norm(dim=-1).mean(),
    }
    rot = outputs["rot"]
    nb = rot.shape[-1]
    rbins = targets["rot_bins"].long().reshape(-1, 3)
    rpred = rot.argmax(dim=-1)
    d = (rpred - rbins).abs() % nb
    d = torch.minimum(d, nb - d)
    for a, name in enumerate("xyz"):
        out[f"acc_rot_{name}"] = (d[:, a] == 0).float().mean()
        out[f"acc_rot_{name}_1bin"] = (d[:, a] <= 1).float().mean()
    out["acc_rot"] = (d.amax(dim=-1) == 0).float().mean()
    out["acc_grip"] = (outputs["grip"].argmax(-1) == targets["grip"].long().reshape(-1)).float().mean()
    out["acc_collide"] = (outputs["collide"].argmax(-1) == targets["collide"].long().reshape(-1)).float().mean()
    return out


def uniform_loss_value(voxel_size: int, rotation_bins: int = ROTATION_BINS, grip_classes: int = 2,
                       collide_classes: int = 2) -> float:
    """The loss of uniform logits: log(N^3) + 3 log(bins) + log(grip) + log(collide)."""
    return (3 * math.log(voxel_size) + 3 * math.log(rotation_bins) + math.log(grip_classes)
            + math.log(collide_classes))


# ----------------------------------------------------------------------------------------------
# Decoding the Gaussian sub-voxel targets
# ----------------------------------------------------------------------------------------------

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


__all__ = ["Targets", "subvoxel_refine", "LossWeights", "peract_loss", "metrics", "translation_loss", "rotation_loss",
           "soft_translation_loss", "soft_rotation_loss",
           "flat_voxel_index", "unflatten_voxel_index", "uniform_loss_value"]
