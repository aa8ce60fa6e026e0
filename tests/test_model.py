"""PerceiverActor: shapes, language masking and positions, gradients, config validation, size."""
import dataclasses

import numpy as np
import pytest
import torch

from peract_model.losses import peract_loss
from peract_model.peract.config import PRESETS as MODEL_PRESETS, Extensions, PerceiverConfig
from peract_model.peract.cost import count_parameters, estimate_macs
from peract_model.peract.modeling import PerActPolicy, PerceiverActor

torch.set_num_threads(1)

SMOKE = MODEL_PRESETS["smoke"]
PAPER_SMOKE = SMOKE.replace(extensions=Extensions(), dropout=0.1)   # the paper's network at smoke size


def _batch(cfg, b=2, n_valid=(5, 9), seed=0, lang_len=None):
    g = torch.Generator().manual_seed(seed)
    n = cfg.voxel_size
    L = cfg.lang_tokens if lang_len is None else lang_len
    voxels = torch.randn(b, cfg.in_channels, n, n, n, generator=g)
    proprio = torch.rand(b, cfg.proprio_dim, generator=g)
    lang = torch.randn(b, L, cfg.lang_dim, generator=g)
    mask = torch.zeros(b, L, dtype=torch.bool)
    for i in range(b):
        mask[i, : n_valid[i % len(n_valid)]] = True
    return voxels, proprio, lang, mask


def _targets(cfg, b=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "trans_index": torch.randint(0, cfg.voxel_size, (b, 3), generator=g),
        "rot_bins": torch.randint(0, cfg.rotation_bins, (b, 3), generator=g),
        "grip": torch.randint(0, 2, (b,), generator=g),
        "collide": torch.randint(0, 2, (b,), generator=g),
    }


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PerceiverActor(SMOKE).eval()


def _flat(out):
    return torch.cat([v.reshape(v.shape[0], -1) for v in out.values()], dim=1)


def test_output_shapes(model):
    cfg = SMOKE
    n = cfg.voxel_size
    for b, lang_len in ((1, 77), (3, 20)):
        out = model(*_batch(cfg, b=b, lang_len=lang_len))
        assert out["trans"].shape == (b, 1, n, n, n)
        assert out["rot"].shape == (b, 3, cfg.rotation_bins)
        assert out["grip"].shape == (b, 2)
        assert out["collide"].shape == (b, 2)
        assert all(torch.isfinite(v).all() for v in out.values())


def test_rejects_bad_inputs(model):
    v, p, l, m = _batch(SMOKE)
    with pytest.raises(ValueError, match="voxels"):
        model(v[:, :, :-1], p, l, m)
    with pytest.raises(ValueError, match="lang_tokens"):
        model(v, p, l[..., :-1], m)
    with pytest.raises(ValueError, match="lang_mask"):
        model(v, p, l, m[:, :-1])


def test_language_padding_is_masked(model):
    v, p, l, m = _batch(SMOKE)
    with torch.no_grad():
        ref = _flat(model(v, p, l, m))
        l2 = l.clone()
        l2[~m] = 100.0 * torch.randn(int((~m).sum()), l.shape[-1])   # garbage at padded positions
        same = _flat(model(v, p, l2, m))
        l3 = l.clone()
        l3[0, 2] += 1.0                                                # change one valid token
        diff = _flat(model(v, p, l3, m))
        unmasked = _flat(model(v, p, l2, None))                        # no mask: padding leaks in
    torch.testing.assert_close(same, ref, atol=1e-5, rtol=1e-5)
    assert (diff[0] - ref[0]).abs().max() > 1e-4
    torch.testing.assert_close(diff[1], ref[1])                        # other sample unaffected
    assert (unmasked - ref).abs().max() > 1e-4


def test_language_has_positional_embeddings(model):
    cfg = SMOKE
    assert tuple(model.lang_pos.shape) == (cfg.lang_tokens, cfg.token_dim)
    assert tuple(model.voxel_pos.shape) == (cfg.num_patches, cfg.token_dim)
    assert model.lang_pos.requires_grad and model.lang_pos.abs().sum() > 0
    v, p, l, m = _batch(cfg)
    perm = l.clone()
    perm[:, [0, 1]] = l[:, [1, 0]]                                     # swap two valid tokens
    with torch.no_grad():
        ref = _flat(model(v, p, l, m))
        swapped = _flat(model(v, p, perm, m))
        # without language positions the model is a bag of words: swapping changes nothing
        saved = model.lang_pos.detach().clone()
        model.lang_pos.zero_()
        try:
            bag_ref, bag_swapped = _flat(model(v, p, l, m)), _flat(model(v, p, perm, m))
        finally:
            model.lang_pos.copy_(saved)
    assert (swapped - ref).abs().max() > 1e-5
    torch.testing.assert_close(bag_swapped, bag_ref, atol=1e-5, rtol=1e-5)


def test_gradient_reaches_every_parameter():
    torch.manual_seed(0)
    m = PerceiverActor(SMOKE).train()
    v, p, l, mask = _batch(SMOKE)
    peract_loss(m(v, p, l, mask), _targets(SMOKE))["loss"].backward()
    missing = [n for n, q in m.named_parameters() if q.grad is None]
    zero = [n for n, q in m.named_parameters() if q.grad is not None and q.grad.abs().sum() == 0]
    assert not missing, f"parameters without grad: {missing}"
    assert not zero, f"parameters with all-zero grad: {zero}"


@pytest.mark.parametrize("changes, extensions", [
    (dict(), dict()),
    (dict(decoder_kernel=3, fuse_kernel=3, trans_kernel=3, num_layers=0, proprio_dim=0), dict()),
    (dict(), dict(patch_keypoints=True)),
    (dict(), dict(lang_film=True)),
    (dict(), dict(head_proprio=True)),
    (dict(), dict(head_hidden=32)),
    (dict(), dict(subpatch_logits=True)),
    (dict(decoder_kernel=3), dict(subpatch_logits=True)),
    (dict(), dict(action_index_conditioning=True, lang_film=True)),
    (dict(), dict(action_index_conditioning=True)),
])
def test_variants_run_and_use_all_parameters(changes, extensions):
    """The paper's network and each extension alone: every parameter gets a non-zero gradient."""
    cfg = PAPER_SMOKE.replace(**changes).with_extensions(**extensions)
    torch.manual_seed(0)
    m = PerceiverActor(cfg)
    v, p, l, mask = _batch(cfg)
    peract_loss(m(v, p, l, mask), _targets(cfg))["loss"].backward()
    # the translation head's bias shifts every voxel's logit alike: the softmax loss cannot see it
    dead = [n for n, q in m.named_parameters()
            if (q.grad is None or q.grad.abs().sum() == 0) and n != "trans_head.bias"]
    assert not dead, f"parameters without a non-zero gradient: {dead}"


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
@pytest.mark.parametrize("k", [3, 5])
def test_single_output_conv_equals_conv3d(memory_format, k):
    from peract_model.fast_ops import SingleOutputConv3d

    torch.manual_seed(0)
    head = SingleOutputConv3d(6, k)
    assert set(head.state_dict()) == {"weight", "bias"} and head.weight.shape == (1, 6, k, k, k)
    x = torch.randn(2, 6, 7, 7, 7).contiguous(memory_format=memory_format).requires_grad_(True)
    out = head(x)
    g = torch.randn_like(out)
    out.backward(g)
    grads = (x.grad.clone(), head.weight.grad.clone(), head.bias.grad.clone())
    x.grad, head.weight.grad, head.bias.grad = None, None, None
    ref = torch.nn.functional.conv3d(x, head.weight, head.bias, padding=k // 2)
    ref.backward(g)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    for mine, theirs in zip(grads, (x.grad, head.weight.grad, head.bias.grad)):
        torch.testing.assert_close(mine, theirs, atol=1e-4, rtol=1e-4)
    assert grads[0].is_contiguous(memory_format=memory_format)   # the next layer's layout is kept
    assert not torch.allclose(ref, torch.nn.functional.conv3d(x, head.weight.flip(-1), head.bias, padding=k // 2))


def test_single_output_conv_gradients_are_exact_in_float64():
    from peract_model.fast_ops import _SingleOutputConv3dFunction

    torch.manual_seed(0)
    x = torch.randn(2, 3, 5, 5, 5, dtype=torch.float64, requires_grad=True)
    w = torch.randn(1, 3, 3, 3, 3, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_SingleOutputConv3dFunction.apply, (x, w, b))


def test_spatial_softmax_keypoints_find_the_peak():
    from peract_model.layers import grid_coordinates, spatial_softmax_keypoints

    n = 9
    coords = grid_coordinates(n)
    x = torch.zeros(2, 3, n, n, n)
    x[0, 0, 1, 4, 8] = 1.0                  # one sharp peak per channel ...
    x[0, 1, 8, 0, 2] = 1.0
    x[1, 2, 4, 4, 4] = 1.0
    kp = spatial_softmax_keypoints(x, coords).view(2, 3, 3)
    step = 2.0 / (n - 1)
    torch.testing.assert_close(kp[0, 0], torch.tensor([1, 4, 8]) * step - 1, atol=1e-3, rtol=0)
    torch.testing.assert_close(kp[0, 1], torch.tensor([8, 0, 2]) * step - 1, atol=1e-3, rtol=0)
    torch.testing.assert_close(kp[1, 2], torch.zeros(3), atol=1e-3, rtol=0)
    # ... and a channel with no peak reads as the grid centre (uniform softmax)
    torch.testing.assert_close(kp[0, 2], torch.zeros(3), atol=1e-6, rtol=0)
    # it moves with the peak: the head can tell where things are, which a max-pool cannot
    assert x[0, 0].amax() == x[0, 1].amax() and not torch.allclose(kp[0, 0], kp[0, 1])


def test_keypoint_grids_are_not_saved_and_reload_exactly():
    cfg = SMOKE
    torch.manual_seed(0)
    m = PerceiverActor(cfg).eval()
    assert not any("coords" in k for k in m.state_dict())   # derived from the config, not weights
    m2 = PerceiverActor(cfg).eval()
    m2.load_state_dict(m.state_dict())
    v, p, l, mask = _batch(cfg)
    with torch.no_grad():
        torch.testing.assert_close(m(v, p, l, mask)["rot"], m2(v, p, l, mask)["rot"], atol=0, rtol=0)


def test_channels_last_matches(model):
    v, p, l, m = _batch(SMOKE)
    with torch.no_grad():
        ref = model(v, p, l, m)
        cl_model = PerceiverActor(SMOKE).eval()
        cl_model.load_state_dict(model.state_dict())
        cl_model = cl_model.to(memory_format=torch.channels_last_3d)
        out = cl_model(v.to(memory_format=torch.channels_last_3d), p, l, m)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-4, rtol=1e-4)


def test_bf16_autocast_runs(model):
    v, p, l, m = _batch(SMOKE)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(v, p, l, m)
    assert all(torch.isfinite(x.float()).all() for x in out.values())


def test_validate_rejects_bad_configs():
    with pytest.raises(ValueError, match="divisible by patch_size"):
        PerceiverConfig(voxel_size=42, patch_size=5).validate()
    with pytest.raises(ValueError, match="divisible by patch_size"):
        PerceiverActor(dataclasses.replace(SMOKE, voxel_size=22))
    with pytest.raises(ValueError, match="odd"):
        SMOKE.replace(decoder_kernel=2)
    with pytest.raises(ValueError, match="head_hidden"):
        SMOKE.with_extensions(head_hidden=-1)
    with pytest.raises(ValueError, match="dropout"):
        SMOKE.replace(dropout=1.0)
    with pytest.raises(ValueError, match="num_latents"):
        SMOKE.replace(num_latents=0)
    for name, cfg in MODEL_PRESETS.items():
        cfg.validate()
        assert cfg.voxel_size % cfg.patch_size == 0, name


def test_config_roundtrip_and_presets():
    cfg = MODEL_PRESETS["cpu"].replace(num_layers=3)
    assert cfg.num_layers == 3 and MODEL_PRESETS["cpu"].num_layers == 2
    assert PerceiverConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        PerceiverConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="unknown"):
        PerceiverConfig.from_dict({**cfg.to_dict(), "optimizer": {"learning_rate": 1}})
    from peract_model.registry import get_method
    from peract_data.errors import ArtifactError

    with pytest.raises(ArtifactError, match="known"):
        get_method("peract").preset("nope")


def test_presets_are_the_paper_plus_named_deviations():
    paper, cpu = MODEL_PRESETS["paper"], MODEL_PRESETS["cpu"]
    assert paper == PerceiverConfig() and paper.extensions == Extensions()       # the paper is the defaults
    assert (paper.fuse_kernel, paper.trans_kernel, paper.extensions.head_hidden) == (1, 1, 0)  # Appendix B
    assert MODEL_PRESETS["reference"] == paper.replace(fuse_kernel=3, trans_kernel=3)
    paper_cpu = MODEL_PRESETS["paper_cpu"]
    assert paper_cpu.extensions == Extensions() and paper_cpu.dropout == paper.dropout
    scale = ("voxel_size", "patch_size", "voxel_channels", "num_latents", "latent_dim", "num_layers", "head_dim")
    assert all(getattr(paper_cpu, f) == getattr(cpu, f) for f in scale)
    assert paper_cpu.targets == paper.targets and paper_cpu.optimizer == paper.optimizer   # the paper's training
    assert cpu == paper_cpu.replace(dropout=0.0, trans_kernel=3, extensions=cpu.extensions, targets=cpu.targets,
                                    optimizer=cpu.optimizer)


def test_checkpoints_of_the_flat_config_layout_still_load():
    """A model_config written before the extensions were grouped (and before the targets and the
    optimiser moved into it) reads through the one converter as the same config."""
    from peract_data.errors import ArtifactError
    from peract_model.checkpoint import upgrade_meta

    cpu = MODEL_PRESETS["cpu"]
    flat = {k: v for k, v in cpu.to_dict().items() if k not in ("extensions", "episode_length", "targets", "optimizer")}
    flat.update(time_steps=cpu.episode_length, subvoxel_sigma=1.0, head_pool="patch-keypoints",
                **{k: v for k, v in cpu.to_dict()["extensions"].items() if k != "patch_keypoints"})
    train = {"preset": "cpu", **cpu.to_dict()["targets"], **cpu.to_dict()["optimizer"]}
    meta = upgrade_meta({"model_config": flat, "train_config": train})
    assert PerceiverConfig.from_dict(meta["model_config"]) == cpu
    assert meta["train_config"] == {"model": "cpu", "method": "peract"}
    with pytest.raises(ArtifactError, match="head_pool 'keypoints' was removed"):
        upgrade_meta({"model_config": {**flat, "head_pool": "keypoints"}, "train_config": train})


def test_paper_parameter_count_on_meta():
    cfg = MODEL_PRESETS["paper"]
    with torch.device("meta"):
        m = PerceiverActor(cfg)
    assert all(p.is_meta for p in m.parameters())
    n = count_parameters(cfg)
    assert n == sum(p.numel() for p in m.parameters())
    assert abs(n - 33.2e6) / 33.2e6 < 0.15, n
    assert n == 32_945_181   # exact: update docs/experiments.md if the architecture changes
    macs = estimate_macs(MODEL_PRESETS["reference"])
    assert 0.8e12 < macs["total"] < 0.9e12                             # reference: ~836 GMAC
    assert 0.85 < macs["decoder_full_res"] / macs["total"] < 0.9       # ~87 % in the 100^3 convs


def test_agent_act(model):
    cfg = SMOKE
    agent = PerActPolicy(model)
    v, p, l, m = _batch(cfg, b=3, n_valid=(4,))
    model.train()
    res = agent.act(v, p, l, m)
    assert model.training                                              # mode restored
    model.eval()
    n = cfg.voxel_size
    assert res["trans_index"].shape == (3, 3) and res["trans_index"].dtype == torch.long
    assert res["rot_bins"].shape == (3, 3) and res["grip"].shape == (3,) and res["collide"].shape == (3,)
    assert res["q_trans"].shape == (3, n, n, n) and res["rot_logits"].shape == (3, 3, cfg.rotation_bins)
    for i in range(3):
        t = res["trans_index"][i]
        assert res["q_trans"][i, t[0], t[1], t[2]] == res["q_trans"][i].max()
    torch.testing.assert_close(res["rot_bins"], res["rot_logits"].argmax(-1))


def test_agent_act_continuous(model):
    actions = pytest.importorskip("peract_data.actions")
    agent = PerActPolicy(model)
    v, p, l, m = _batch(SMOKE)
    res = agent.act_continuous(v, p, l, m)
    space = agent.action_space()
    for i, a in enumerate(res["discrete"]):
        pos, quat = actions.continuous(a, space)
        assert (pos == res["position"][i]).all() and (quat == res["quaternion"][i]).all()
    assert res["position"].shape == (2, 3) and res["quaternion"].shape == (2, 4)
    with pytest.raises(ValueError, match="does not match"):
        agent.act_continuous(v, p, l, m, space=actions.ActionSpace(voxel_size=100))
    torch.testing.assert_close(agent.act(v, p, l, m)["trans_coord"], agent.act(v, p, l, m)["trans_index"].float())


def test_agent_acts_within_its_argmax_voxel_with_subvoxel_sigma(model):
    actions = pytest.importorskip("peract_data.actions")
    from peract_data.voxels import point_to_voxel_coordinate

    sub = PerActPolicy(model, subvoxel_sigma=1.0)                    # same weights, same Q
    v, p, l, m = _batch(SMOKE, b=3)
    plain, refined = PerActPolicy(model).act_continuous(v, p, l, m), sub.act_continuous(v, p, l, m)
    space = sub.action_space()
    assert [a.translation for a in plain["discrete"]] == [a.translation for a in refined["discrete"]]
    coord = point_to_voxel_coordinate(refined["position"], space.bounds, space.voxel_size)
    index = np.array([a.translation for a in refined["discrete"]])
    np.testing.assert_allclose(coord, sub.act(v, p, l, m)["trans_coord"].numpy(), atol=1e-4)
    assert (np.abs(coord - index) <= 0.5 + 1e-6).all()
    assert not np.allclose(refined["position"], plain["position"])
    np.testing.assert_allclose(plain["position"], actions.voxel_center(index, space.bounds, space.voxel_size))


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
@pytest.mark.parametrize("scale", [2, 4, 5])
def test_upsample_trilinear_equals_interpolate(memory_format, scale):
    from peract_model.fast_ops import upsample_trilinear

    torch.manual_seed(0)
    u = torch.randn(2, 5, 4, 4, 4).contiguous(memory_format=memory_format).requires_grad_(True)
    out = upsample_trilinear(u, scale)
    ref = torch.nn.functional.interpolate(u, scale_factor=scale, mode="trilinear", align_corners=False)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-6)
    assert out.is_contiguous(memory_format=memory_format)
    g = torch.randn_like(ref)
    mine, = torch.autograd.grad(out, u, g)
    theirs, = torch.autograd.grad(ref, u, g)
    torch.testing.assert_close(mine, theirs, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="cubic"):
        upsample_trilinear(torch.zeros(1, 1, 2, 3, 3), scale)


def test_concat_conv_equals_conv_of_the_concatenation():
    from peract_model.fast_ops import ConcatConv3d

    torch.manual_seed(0)
    conv = ConcatConv3d(7, 4, 3)
    assert set(conv.state_dict()) == {"weight", "bias"} and conv.weight.shape == (4, 7, 3, 3, 3)
    a = torch.randn(2, 3, 6, 6, 6, requires_grad=True)
    b = torch.randn(2, 4, 6, 6, 6, requires_grad=True)
    out = conv(a, b)
    ref = torch.nn.functional.conv3d(torch.cat([a, b], 1), conv.weight, conv.bias, padding=1)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(out)
    mine = torch.autograd.grad(out, (a, b, conv.weight, conv.bias), g)
    theirs = torch.autograd.grad(ref, (a, b, conv.weight, conv.bias), g)
    for x, y in zip(mine, theirs):
        torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(out, conv(b[:, :3], torch.cat([a, b[:, 3:]], 1)))  # the order of the parts matters
    with pytest.raises(ValueError, match="channels"):
        conv(a, a)


def test_kernel_one_conv_before_the_upsampling_is_the_same_function():
    torch.manual_seed(0)
    cfg = SMOKE.replace(decoder_kernel=1)
    model = PerceiverActor(cfg).eval()
    assert model.conv_before_upsample
    inputs = _batch(cfg, 2)
    with torch.no_grad():
        early = model(*inputs)
        model.conv_before_upsample = False                     # the reference's order
        late = model(*inputs)
        model.full_conv.bias.add_(1.0)                         # the bias commutes too
        late_b = model(*inputs)
        model.conv_before_upsample = True
        early_b = model(*inputs)
    for k in early:
        torch.testing.assert_close(early[k], late[k], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(early_b[k], late_b[k], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(early["trans"], early_b["trans"])
    assert not PerceiverActor(SMOKE.replace(decoder_kernel=3)).conv_before_upsample


def test_lang_film_conditions_the_voxel_encoding_on_the_valid_goal_tokens():
    cfg = PAPER_SMOKE.with_extensions(lang_film=True)
    torch.manual_seed(0)
    m = PerceiverActor(cfg).eval()
    with torch.no_grad():
        m.lang_film.weight.normal_(0, 0.5)
        # cut the latents' path from the language: what still changes goes through the FiLM
        m.lang_proj.weight.zero_()
        m.lang_proj.bias.zero_()
    v, p, l, mask = _batch(cfg)
    with torch.no_grad():
        ref = _flat(m(v, p, l, mask))
        l2 = l.clone()
        l2[~mask] = 100.0 * torch.randn(int((~mask).sum()), l.shape[-1])      # padding stays masked
        padded = _flat(m(v, p, l2, mask))
        l3 = l.clone()
        l3[0, 1] += 1.0                                                        # one valid token
        changed = _flat(m(v, p, l3, mask))
        m.lang_film.weight.zero_()
        m.lang_film.bias.zero_()
        identity = _flat(m(v, p, l, mask))
        plain = PerceiverActor(PAPER_SMOKE).eval()
        missing, unexpected = plain.load_state_dict(m.state_dict(), strict=False)
        without = _flat(plain(v, p, l, mask))
    torch.testing.assert_close(padded, ref, atol=1e-5, rtol=1e-5)
    assert (changed[0] - ref[0]).abs().max() > 1e-4
    torch.testing.assert_close(changed[1], ref[1])
    assert not missing and unexpected == ["lang_film.weight", "lang_film.bias"]
    torch.testing.assert_close(identity, without)                             # zero FiLM = no FiLM


def test_film_and_masked_mean():
    from peract_model.layers import film, masked_mean

    x = torch.randn(2, 3, 4, 4, 4)
    ss = torch.randn(2, 6)
    want = x * (1 + ss[:, :3, None, None, None]) + ss[:, 3:, None, None, None]
    torch.testing.assert_close(film(x, ss), want)
    torch.testing.assert_close(film(x.contiguous(memory_format=torch.channels_last_3d), ss), want)
    tok = torch.randn(2, 5, 7)
    mask = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    got = masked_mean(tok, mask)
    torch.testing.assert_close(got[0], tok[0, :2].mean(0))
    torch.testing.assert_close(got[1], tok[1].mean(0))
    torch.testing.assert_close(masked_mean(tok, None), tok.mean(1))


def test_head_proprio_reaches_the_global_heads_directly():
    torch.manual_seed(0)
    v, p, l, mask = _batch(SMOKE)
    p2 = p.clone()
    p2[:, 3] -= 0.1                                                          # the next action's time
    for direct in (False, True):
        m = PerceiverActor(PAPER_SMOKE.with_extensions(head_proprio=direct)).eval()
        with torch.no_grad():
            m.proprio_encoder.weight.zero_()                                 # cut the voxel-token path
            m.proprio_encoder.bias.zero_()
            a, b = m(v, p, l, mask), m(v, p2, l, mask)
        moved = (a["grip"] - b["grip"]).abs().max().item()
        assert (moved > 1e-6) == direct, (direct, moved)
        torch.testing.assert_close(a["trans"], b["trans"])                  # translation reads it via tokens only


@pytest.mark.parametrize("path", ["proprio", "film"])
def test_action_index_conditioning_reaches_the_translation(path):
    """The translation Q of one scene changes with the action index through either path (the
    tokens' proprio features, the FiLM of the voxel encoding); without the flag the same weights
    move it only through the raw time, which the test cuts."""
    torch.manual_seed(0)
    v, p, l, mask = _batch(SMOKE)
    p2 = p.clone()
    p2[:, 3] -= 2.0 / 24                                                    # the next action's time
    for on in (False, True):
        m = PerceiverActor(PAPER_SMOKE.with_extensions(action_index_conditioning=on, lang_film=True)).eval()
        with torch.no_grad():
            m.proprio_encoder.weight[:, :SMOKE.proprio_dim].zero_()          # no raw proprio at all
            m.lang_film.weight.normal_(0, 0.5)
            if path == "proprio":
                m.lang_film.weight[:, SMOKE.lang_dim:].zero_()
            else:
                m.proprio_encoder.weight.zero_()
            a, b = m(v, p, l, mask)["trans"], m(v, p2, l, mask)["trans"]
        moved = (a - b).abs().max().item()
        assert (moved > 1e-5) == on, (on, path, moved)


def test_action_index_one_hot_inverts_the_proprio_time():
    from peract_model.layers import action_index_one_hot
    from peract_data.observation import proprio_vector

    steps = [0, 1, 2, 12, 24, 30]                                            # 30: past the budget, clipped
    proprio = torch.from_numpy(np.stack([proprio_vector(1, (0.04, 0.04), t, 25) for t in steps]))
    got = action_index_one_hot(proprio, 25)
    assert got.shape == (6, 25) and torch.equal(got.sum(1), torch.ones(6))
    assert got.argmax(1).tolist() == [0, 1, 2, 12, 24, 24]


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
def test_pixel_shuffle_3d_puts_each_channel_on_its_voxel(memory_format):
    from peract_model.fast_ops import pixel_shuffle_3d

    x = torch.randn(2, 3 * 8, 4, 4, 4).contiguous(memory_format=memory_format)
    y = pixel_shuffle_3d(x, 2)
    assert y.shape == (2, 3, 8, 8, 8)
    for c in range(3):
        for a in range(2):
            for b in range(2):
                for d in range(2):
                    assert torch.equal(y[:, c, a::2, b::2, d::2], x[:, c * 8 + (a * 2 + b) * 2 + d])
    with pytest.raises(ValueError, match="pixel_shuffle_3d"):
        pixel_shuffle_3d(torch.randn(1, 7, 2, 2, 2), 2)


@pytest.mark.parametrize("decoder_kernel", [1, 3])
def test_subpatch_logits_start_at_zero_and_move_single_voxels(decoder_kernel):
    base_cfg = PAPER_SMOKE.replace(decoder_kernel=decoder_kernel)
    torch.manual_seed(0)
    base = PerceiverActor(base_cfg).eval()
    sub = PerceiverActor(base_cfg.with_extensions(subpatch_logits=True)).eval()
    missing, unexpected = sub.load_state_dict(base.state_dict(), strict=False)
    assert sorted(missing) == ["subpatch.bias", "subpatch.weight"] and not unexpected
    v, p, l, m = _batch(base_cfg)
    with torch.no_grad():
        torch.testing.assert_close(sub(v, p, l, m)["trans"], base(v, p, l, m)["trans"])
        # a bias on one sub-patch offset raises exactly the voxels at that offset in every patch
        s = base_cfg.patch_size
        sub.subpatch.bias[(1 * s + 2) * s + 0] = 5.0
        diff = sub(v, p, l, m)["trans"] - base(v, p, l, m)["trans"]
        hit = torch.zeros_like(diff, dtype=torch.bool)
        hit[..., 1::s, 2::s, 0::s] = True
        torch.testing.assert_close(diff[hit], torch.full_like(diff[hit], 5.0))
        assert diff[~hit].abs().max() < 1e-5
