"""PerAct loss and metrics, and an overfitting sanity check of the smoke model."""
import math

import pytest
import torch

from peract_model.losses import (LossWeights, flat_voxel_index, peract_loss, uniform_loss_value,
                                 unflatten_voxel_index)
from peract_model.peract.config import PRESETS as MODEL_PRESETS
from peract_model.peract.modeling import PerceiverActor
from peract_model.losses import soft_rotation_loss, soft_translation_loss

torch.set_num_threads(1)

N, BINS, B = 8, 72, 4


def _targets(seed=0, n=N, b=B):
    g = torch.Generator().manual_seed(seed)
    return {
        "trans_index": torch.randint(0, n, (b, 3), generator=g),
        "rot_bins": torch.randint(0, BINS, (b, 3), generator=g),
        "grip": torch.randint(0, 2, (b,), generator=g),
        "collide": torch.randint(0, 2, (b,), generator=g),
    }


def _one_hot_outputs(t, n=N, scale=50.0, trans_shift=(0, 0, 0), rot_shift=0):
    b = t["grip"].shape[0]
    trans = torch.zeros(b, 1, n, n, n)
    idx = (t["trans_index"] + torch.tensor(trans_shift)).clamp(0, n - 1)
    for i in range(b):
        trans[i, 0, idx[i, 0], idx[i, 1], idx[i, 2]] = scale
    rot = torch.zeros(b, 3, BINS)
    rot.scatter_(2, ((t["rot_bins"] + rot_shift) % BINS)[..., None], scale)
    grip = torch.zeros(b, 2).scatter_(1, t["grip"][:, None], scale)
    coll = torch.zeros(b, 2).scatter_(1, t["collide"][:, None], scale)
    return {"trans": trans, "rot": rot, "grip": grip, "collide": coll}


def test_perfect_logits():
    t = _targets()
    res = peract_loss(_one_hot_outputs(t), t)
    assert res["loss"] < 1e-6
    for k, v in res.items():
        if k.startswith("acc_"):
            assert v == 1.0, k
    assert res["trans_err_vox"] == 0


def test_uniform_logits():
    t = _targets()
    out = {"trans": torch.zeros(B, 1, N, N, N), "rot": torch.zeros(B, 3, BINS),
           "grip": torch.zeros(B, 2), "collide": torch.zeros(B, 2)}
    res = peract_loss(out, t)
    expected = math.log(N ** 3) + 3 * math.log(BINS) + 2 * math.log(2)
    assert res["loss"].item() == pytest.approx(expected, rel=1e-5)
    assert uniform_loss_value(N, BINS) == pytest.approx(expected)
    assert res["loss_trans"].item() == pytest.approx(3 * math.log(N), rel=1e-5)
    assert res["loss_rot"].item() == pytest.approx(3 * math.log(BINS), rel=1e-5)


def test_weights_and_flat_targets():
    t = _targets()
    g = torch.Generator().manual_seed(3)
    out = {"trans": torch.randn(B, 1, N, N, N, generator=g), "rot": torch.randn(B, 3, BINS, generator=g),
           "grip": torch.randn(B, 2, generator=g), "collide": torch.randn(B, 2, generator=g)}
    r1 = peract_loss(out, t)
    w = LossWeights(trans=2.0, rot=0.5, grip=0.0, collide=3.0)
    r2 = peract_loss(out, t, w)
    expected = 2 * r1["loss_trans"] + 0.5 * r1["loss_rot"] + 3 * r1["loss_collide"]
    torch.testing.assert_close(r2["loss"], expected)
    flat = {**t, "trans_flat": flat_voxel_index(t["trans_index"], N)}
    del flat["trans_index"]
    torch.testing.assert_close(peract_loss(out, flat)["loss"], r1["loss"])
    # (B, N, N, N) translation maps are accepted too
    torch.testing.assert_close(peract_loss({**out, "trans": out["trans"][:, 0]}, t)["loss"], r1["loss"])
    # bf16 logits are promoted to float32
    r3 = peract_loss({k: v.bfloat16() for k, v in out.items()}, t)
    assert r3["loss"].dtype == torch.float32


def test_index_helpers():
    idx = torch.tensor([[0, 0, 0], [1, 2, 3], [N - 1, N - 1, N - 1]])
    flat = flat_voxel_index(idx, N)
    assert flat.tolist() == [0, (1 * N + 2) * N + 3, N ** 3 - 1]
    assert torch.equal(unflatten_voxel_index(flat, N), idx)
    # C order of the (N, N, N) grid, as peract_data.voxels
    grid = torch.zeros(N, N, N)
    grid[1, 2, 3] = 1
    assert grid.reshape(-1).argmax() == flat[1]


def test_near_misses():
    t = {"trans_index": torch.tensor([[3, 3, 3], [3, 3, 3]]), "rot_bins": torch.tensor([[0, 71, 10]] * 2),
         "grip": torch.tensor([0, 1]), "collide": torch.tensor([1, 0])}
    # off by one voxel in two axes: not exact, within 1 (Chebyshev); rotation off by one bin, cyclic
    res = peract_loss(_one_hot_outputs(t, trans_shift=(1, -1, 0), rot_shift=1), t)
    assert res["acc_trans"] == 0 and res["acc_trans_1vox"] == 1
    assert res["trans_err_vox"].item() == pytest.approx(math.sqrt(2))
    for a in "xyz":
        assert res[f"acc_rot_{a}"] == 0 and res[f"acc_rot_{a}_1bin"] == 1   # 71 -> 0 wraps
    res = peract_loss(_one_hot_outputs(t, trans_shift=(2, 0, 0), rot_shift=-1), t)
    assert res["acc_trans_1vox"] == 0 and res["acc_rot_x_1bin"] == 1        # 0 -> 71 wraps
    res = peract_loss(_one_hot_outputs(t, rot_shift=2), t)
    assert res["acc_rot_y_1bin"] == 0 and res["acc_rot"] == 0 and res["acc_trans"] == 1


def _overfit(steps=25, seed=0):
    cfg = MODEL_PRESETS["smoke"]
    torch.manual_seed(seed)
    model = PerceiverActor(cfg).train()
    g = torch.Generator().manual_seed(seed + 1)
    n, b = cfg.voxel_size, 2
    voxels = torch.randn(b, cfg.in_channels, n, n, n, generator=g)
    proprio = torch.rand(b, cfg.proprio_dim, generator=g)
    lang = torch.randn(b, 12, cfg.lang_dim, generator=g)
    mask = torch.ones(b, 12, dtype=torch.bool)
    mask[1, 7:] = False
    t = {"trans_index": torch.randint(0, n, (b, 3), generator=g),
         "rot_bins": torch.randint(0, cfg.rotation_bins, (b, 3), generator=g),
         "grip": torch.tensor([0, 1]), "collide": torch.tensor([1, 0])}
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(steps):
        res = peract_loss(model(voxels, proprio, lang, mask), t)
        opt.zero_grad()
        res["loss"].backward()
        opt.step()
        losses.append(res["loss"].item())
    return losses, res


def test_overfit_one_batch():
    losses, res = _overfit()
    cfg = MODEL_PRESETS["smoke"]
    assert losses[0] == pytest.approx(uniform_loss_value(cfg.voxel_size), rel=0.05)   # near uniform
    assert losses[-1] < 0.5 * losses[0], losses
    assert res["acc_grip"] == 1 and res["acc_collide"] == 1
    again, _ = _overfit(steps=3)
    assert again == losses[:3]                                                      # deterministic


def _dense_gaussian_ce(logits, target_index, n, sigma):
    """The soft translation loss written out over the whole grid (the tested code gathers a box)."""
    grid = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    out = []
    for row, t in zip(logits, target_index):
        d = grid - t
        w = torch.exp(-(d.float() ** 2).sum(-1) / (2 * sigma ** 2)) * (d.abs().amax(-1) <= math.ceil(2 * sigma))
        out.append(-(w / w.sum() * row.log_softmax(-1)).sum())
    return torch.stack(out).mean()


@pytest.mark.parametrize("sigma", [0.6, 1.0, 1.5])
def test_soft_translation_loss_is_the_gaussian_cross_entropy(sigma):
    t = _targets(seed=3)
    t["trans_index"][0] = torch.tensor([0, 0, N - 1])                        # a corner: truncated box
    logits = torch.randn(B, N ** 3, generator=torch.Generator().manual_seed(0))
    got = soft_translation_loss(logits, flat_voxel_index(t["trans_index"], N), N, sigma)
    torch.testing.assert_close(got, _dense_gaussian_ce(logits, t["trans_index"], N, sigma))
    assert soft_translation_loss(logits, flat_voxel_index(t["trans_index"], N), N, 0.0) == \
        pytest.approx(torch.nn.functional.cross_entropy(logits, flat_voxel_index(t["trans_index"], N)).item())


def test_soft_labels_prefer_near_misses():
    t = _targets(seed=4)
    t["trans_index"] = t["trans_index"].clamp(1, N - 3)
    t["rot_bins"][0, 2] = 0                                                  # wraps to bin 71
    far = peract_loss(_one_hot_outputs(t, scale=5.0, trans_shift=(2, 2, 2), rot_shift=5), t,
                      trans_sigma=1.0, rot_sigma=1.5)
    near = peract_loss(_one_hot_outputs(t, scale=5.0, trans_shift=(1, 0, 0), rot_shift=-1), t,
                       trans_sigma=1.0, rot_sigma=1.5)
    exact = peract_loss(_one_hot_outputs(t, scale=5.0), t, trans_sigma=1.0, rot_sigma=1.5)
    assert exact["loss_trans"] < near["loss_trans"] < far["loss_trans"]
    assert exact["loss_rot"] < near["loss_rot"] < far["loss_rot"]
    hard_near = peract_loss(_one_hot_outputs(t, scale=5.0, trans_shift=(1, 0, 0), rot_shift=-1), t)
    hard_far = peract_loss(_one_hot_outputs(t, scale=5.0, trans_shift=(2, 2, 2), rot_shift=5), t)
    assert hard_near["loss_trans"] == pytest.approx(hard_far["loss_trans"].item())   # one-hot: all misses alike


def test_soft_rotation_loss_is_circular():
    rot = torch.randn(2, 3, BINS, generator=torch.Generator().manual_seed(1))
    bins = torch.tensor([[0, 10, 71], [35, 1, 70]])
    shifted = soft_rotation_loss(rot.roll(5, dims=-1), (bins + 5) % BINS, 1.5)
    torch.testing.assert_close(shifted, soft_rotation_loss(rot, bins, 1.5))
    from peract_model.losses import rotation_loss
    torch.testing.assert_close(soft_rotation_loss(rot, bins, 0.0), rotation_loss(rot, bins))


def _dense_gaussian_ce_at(logits, target_index, centre, n, sigma):
    """The sub-voxel soft translation loss over the whole grid: Gaussian at ``centre``, box of the target voxel."""
    grid = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    out = []
    for row, t, c in zip(logits, target_index, centre):
        w = torch.exp(-((grid.float() - c) ** 2).sum(-1) / (2 * sigma ** 2))
        w = w * ((grid - t).abs().amax(-1) <= math.ceil(2 * sigma))
        out.append(-(w / w.sum() * row.log_softmax(-1)).sum())
    return torch.stack(out).mean()


def test_subvoxel_translation_loss_centres_the_gaussian_on_the_point():
    t = _targets(seed=5)
    t["trans_index"][0] = torch.tensor([0, N - 1, 3])                       # on the grid's faces
    g = torch.Generator().manual_seed(2)
    centre = t["trans_index"].float() + torch.rand(B, 3, generator=g) - 0.5
    logits = torch.randn(B, N ** 3, generator=g)
    flat = flat_voxel_index(t["trans_index"], N)
    got = soft_translation_loss(logits, flat, N, 1.0, centre)
    torch.testing.assert_close(got, _dense_gaussian_ce_at(logits, t["trans_index"], centre, N, 1.0))
    # centred on the voxel centre it is the plain soft loss; off-centre it is not
    torch.testing.assert_close(soft_translation_loss(logits, flat, N, 1.0, t["trans_index"].float()),
                               soft_translation_loss(logits, flat, N, 1.0))
    assert abs(got.item() - soft_translation_loss(logits, flat, N, 1.0).item()) > 1e-3
    with pytest.raises(KeyError, match="trans_coord"):
        peract_loss(_one_hot_outputs(t), t, trans_sigma=1.0, subvoxel=True)
    outputs = _one_hot_outputs(t, scale=5.0)
    out = peract_loss(outputs, {**t, "trans_coord": centre}, trans_sigma=1.0, subvoxel=True)
    torch.testing.assert_close(out["loss_trans"],
                               soft_translation_loss(outputs["trans"].reshape(B, -1), flat, N, 1.0, centre))


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_subvoxel_refine_reads_the_point_back_from_its_target(sigma):
    from peract_model.losses import subvoxel_refine

    n = 16
    g = torch.Generator().manual_seed(int(sigma * 10))
    index = torch.randint(4, n - 4, (6, 3), generator=g)                      # boxes inside the grid
    centre = index.float() + torch.rand(6, 3, generator=g) - 0.5
    grid = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).float()
    # Q = log of the training target (any constant outside the box does not matter)
    q = -((grid[None] - centre[:, None, None, None]) ** 2).sum(-1) / (2 * sigma ** 2)
    torch.testing.assert_close(subvoxel_refine(q, index, sigma), centre, atol=1e-3, rtol=0)
    # whatever Q is, the refined point stays in the argmax voxel
    q = torch.randn(6, n, n, n, generator=g) * 3
    idx = unflatten_voxel_index(q.reshape(6, -1).argmax(1), n)
    idx[0] = torch.tensor([0, n - 1, 0])                                      # a corner: box cut by the grid
    out = subvoxel_refine(q, idx, sigma)
    assert ((out - idx.float()).abs() <= 0.5 + 1e-6).all()
    assert ((out - idx.float()).abs() > 1e-3).any()
