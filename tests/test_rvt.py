"""RVT (``--method rvt``): the z-buffer renderer against a plain per-point computation, the heatmap
readout, the method trained, resumed bit for bit and evaluated through the CLI, and RVT-2's zoom
(``RVTConfig.zoom``): its cube's views, its overfitting, its acting through the policy and tools/heldout.py."""
import contextlib
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from peract_cli.main import cli
from peract_data.errors import ArtifactError
from peract_data.voxels import point_to_voxel_coordinate, point_to_voxel_index, voxel_center
from peract_model.optim import Optimizer
from peract_model.registry import get_method
from peract_model.rvt.config import PRESETS, RVTConfig, Zoom
from peract_model.rvt.modeling import (VIEWS, CoarseToFineTransformer, MultiViewTransformer, heatmap_target,
                                       lattice_readout, render_views, view_coordinates, zoom_bounds)
from stages.frames import FramesConfig, extract_frames
from stages.train import read_metrics

TASK = "slide_block_to_color_target"
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))     # tools/heldout.py and its neighbours
BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)


def _render_by_hand(points: np.ndarray, rgb: np.ndarray, n: int, bounds=BOUNDS) -> np.ndarray:
    """(3, 9, n, n) views of one cloud over ``bounds``, point by point: the nearest to each view's
    camera wins (ties: the earlier point)."""
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    out = np.zeros((3, 9, n, n))
    out[:, 6] = -1.0
    best = np.full((3, n, n), np.inf)
    centres = (np.arange(n) + 0.5) / n * 2 - 1
    out[:, 7] = centres[None, :, None]
    out[:, 8] = centres[None, None, :]
    for p, c in zip(points, rgb):
        if not (np.all(p >= lo) and np.all(p <= hi)):
            continue
        u = (p - lo) / (hi - lo)
        cell = np.minimum((u * n).astype(int), n - 1)
        for v, (_, (ra, ca), da) in enumerate(VIEWS):
            depth = 1.0 - u[da]
            r, k = cell[ra], cell[ca]
            if depth < best[v, r, k] - 1e-6:
                best[v, r, k] = depth
                out[v, :3, r, k] = c / 127.5 - 1
                out[v, 3:6, r, k] = u * 2 - 1
                out[v, 6, r, k] = depth
    return out


def test_known_points_land_on_known_pixels_and_the_nearest_wins():
    n = 4
    lo, size = np.array(BOUNDS[:3]), (np.array(BOUNDS[3:]) - np.array(BOUNDS[:3]))
    # a, then b above it (same top pixel: b wins the top view), c in front of a along x (wins the front view)
    u = np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.9], [0.6, 0.2, 0.3], [0.9, 0.9, 0.05], [1.5, 0.5, 0.5]])
    points = lo + u * size
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [1, 2, 3]], np.uint8)
    views = render_views(torch.from_numpy(points)[None].float(), torch.from_numpy(rgb)[None], BOUNDS, n)[0].numpy()
    assert views.shape == (3, 9, n, n)
    top, front, side = views
    np.testing.assert_allclose(top[:3, 0, 0], [-1, 1, -1])                 # b (green) seen from above
    np.testing.assert_allclose(front[:3, 0, 1], [-1, -1, 1], atol=1e-6)    # c (blue) nearer the +x camera than a
    np.testing.assert_allclose(side[:3, 0, 1], [1, -1, -1])                # a (red): side pixel (x 0, z 1)
    np.testing.assert_allclose(side[:3, 2, 1], [-1, -1, 1], atol=1e-6)     # c: side pixel (x 2, z 1)
    assert top[6, 0, 0] == pytest.approx(0.1, abs=1e-5) and top[6, 1, 1] == -1   # depth from the top; empty
    # the whole images, and a random cloud with NaN and far points, against the per-point loop
    np.testing.assert_allclose(views, _render_by_hand(points, rgb, n), atol=1e-5)
    g = np.random.default_rng(0)
    cloud = lo + (g.uniform(-0.1, 1.1, (400, 3))) * size
    cloud[::17] = np.nan
    colours = g.integers(0, 256, (400, 3), dtype=np.uint8)
    got = render_views(torch.from_numpy(cloud)[None].float(), torch.from_numpy(colours)[None], BOUNDS, 8)[0]
    np.testing.assert_allclose(got.numpy(), _render_by_hand(cloud.astype(np.float32).astype(np.float64), colours, 8),
                               atol=1e-5)


def test_the_views_of_a_cube_see_the_points_inside_it_and_nothing_outside():
    """Each sample's views of its own cube (the zoom's second stage), against the per-point loop;
    zoom_bounds keeps a cube inside the scene."""
    lo, hi = np.array(BOUNDS[:3]), np.array(BOUNDS[3:])
    cubes = zoom_bounds(np.array([[0.2, 0.0, 0.9], [0.68, 0.45, 1.0]]), 0.25, BOUNDS)
    np.testing.assert_allclose(cubes[0], [0.075, -0.125, 0.775, 0.325, 0.125, 1.025])
    np.testing.assert_allclose(cubes[1, 3:5], hi[:2])                         # moved inside the scene's +x, +y faces
    assert np.all(cubes[:, :3] >= lo) and np.all(cubes[:, 3:] <= hi)
    g = np.random.default_rng(3)
    clouds = lo + g.uniform(-0.1, 1.1, (2, 3000, 3)) * (hi - lo)
    clouds[:, ::23] = np.nan
    clouds[0, 0], clouds[0, 1] = [0.2, 0.0, 1.02], [0.2, 0.0, 0.76]          # at the cube's top; below it, in the scene
    colours = g.integers(0, 256, (2, 3000, 3), dtype=np.uint8)
    colours[0, :2] = [[255, 255, 255], [0, 0, 0]]
    n = 8
    views = render_views(torch.from_numpy(clouds).float(), torch.from_numpy(colours), cubes, n).numpy()
    for s in range(2):
        cube = cubes[s].astype(np.float32).astype(np.float64)                 # the renderer's float32 box
        np.testing.assert_allclose(views[s], _render_by_hand(clouds[s].astype(np.float32).astype(np.float64),
                                                             colours[s], n, cube), atol=1e-5)
        seen = views[s, :, 6] >= 0
        assert seen.any() and np.all(np.abs(views[s, :, 3:6]).max(1)[seen] <= 1)   # workspace xyz over the cube
    top = views[0, 0]
    np.testing.assert_allclose(top[:3, 4, 4], [1, 1, 1])                      # the white point, seen from above
    assert not np.any((views[0, :, :3] == -1).all(1) & (views[0, :, 6] >= 0))  # the black point below: nowhere


def test_heatmap_readout_returns_the_point_it_was_given():
    n = 16
    g = np.random.default_rng(1)
    points = np.array(BOUNDS[:3]) + g.uniform(0, 1, (5, 3)) * (np.array(BOUNDS[3:]) - np.array(BOUNDS[:3]))
    coord = torch.from_numpy(point_to_voxel_coordinate(points, BOUNDS, n)).float()
    target = heatmap_target(view_coordinates(coord), n, sigma=1.5, truncate=3.0)
    assert target.shape == (5, 3, n, n)
    torch.testing.assert_close(target.sum((-2, -1)), torch.ones(5, 3))
    pix = view_coordinates(coord)[0, 0]                                   # sample 0, top view
    far = (torch.arange(n)[:, None] - pix[0]) ** 2 + (torch.arange(n)[None, :] - pix[1]) ** 2 > (3 * 1.5) ** 2
    assert float(target[0, 0][far].abs().max()) == 0.0                     # truncated at 3 sigma
    index, scores = lattice_readout(torch.log(target + 1e-12))
    np.testing.assert_array_equal(index.numpy(), point_to_voxel_index(points, BOUNDS, n))
    half_cell = (np.array(BOUNDS[3:]) - np.array(BOUNDS[:3])) / n / 2
    assert np.all(np.abs(voxel_center(index.numpy(), BOUNDS, n) - points) <= half_cell + 1e-9)
    assert scores.shape == (5, n, n, n)


def test_warmup_cosine_ramps_up_then_decays_to_a_hundredth():
    opt = Optimizer(lr=2e-3, lr_schedule="warmup_cosine")
    lrs = np.array([opt.learning_rate(s, 1000) for s in range(1000)])
    np.testing.assert_allclose(lrs[[0, 24, 49]], [2e-3 / 50, 2e-3 / 2, 2e-3])     # 5 % warm-up, linear
    assert lrs[50] == pytest.approx(2e-3) and lrs[-1] == pytest.approx(2e-5)
    assert np.all(np.diff(lrs[:50]) > 0) and np.all(np.diff(lrs[50:]) < 0)
    assert lrs[50 + 475] == pytest.approx((2e-3 + 2e-5) / 2, rel=1e-2)          # the cosine's midpoint


@pytest.fixture(scope="module")
def frames(small_demos, small_keyframes, tmp_path_factory):
    out = tmp_path_factory.mktemp("rvt") / "frames"
    extract_frames(small_demos, small_keyframes, out, FramesConfig(language_encoder="hash"))
    return out


def _digest(ckpt) -> str:
    w = load_file(str(ckpt / "model.safetensors"))
    h = hashlib.sha256()
    for k in sorted(w):
        h.update(k.encode() + w[k].numpy().tobytes())
    return h.hexdigest()


def _train(frames, run, *extra, model="smoke"):
    r = CliRunner().invoke(cli, ["train", str(frames), "--out", str(run), "--recipe", "smoke", "--method", "rvt",
                                 "--model", model, "--iterations", "4", "--batch-size", "2", "--checkpoint-every", "2",
                                 "--no-bf16", "--threads", "1", "--no-progress", *extra])
    assert r.exit_code == 0, r.output
    return r


def test_rvt_trains_resumes_bit_for_bit_and_is_evaluated(frames, tmp_path):
    r = _train(frames, tmp_path / "straight")
    assert "translation within 1 voxel" in r.output
    rows = read_metrics(tmp_path / "straight/metrics.jsonl")
    assert len(rows) == 4 and all(np.isfinite([x["loss"] for x in rows]))
    schedule = PRESETS["smoke"].optimizer
    assert schedule.lr_schedule == "warmup_cosine"
    assert [x["lr"] for x in rows] == [schedule.learning_rate(s, 4) for s in range(4)] and rows[-1]["lr"] < rows[0]["lr"]
    # a crash after step 2: its checkpoint and metrics are left; --resume ends where the straight run did
    shutil.copytree(tmp_path / "straight", tmp_path / "resumed", symlinks=True)
    ckpts = tmp_path / "resumed/checkpoints"
    shutil.rmtree(ckpts / "step-0000004")
    (ckpts / "last").unlink()
    os.symlink("step-0000002", ckpts / "last")
    metrics = tmp_path / "resumed/metrics.jsonl"
    metrics.write_text("".join(metrics.read_text().splitlines(keepends=True)[:2]))
    r = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "resumed"), "--resume", "--no-progress"])
    assert r.exit_code == 0, r.output
    a, b = (tmp_path / name / "checkpoints/step-0000004" for name in ("straight", "resumed"))
    assert _digest(a) == _digest(b)
    assert [x["loss"] for x in read_metrics(metrics)] == [x["loss"] for x in rows]
    meta = json.loads((a / "checkpoint.json").read_text())
    assert meta["train_config"]["method"] == "rvt" and meta["data_contract"]["tasks"] == [TASK]

    r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(a), "--recipe", "smoke", "--split", "test",
                                 "--episodes", "1", "--episode-length", "2", "--out", str(tmp_path / "eval"),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval/results.json").read_text())
    assert res["method"] == "rvt" and res["per_task"][TASK]["episodes"] == 1
    step = res["per_episode"][0]["actions"][0]
    assert len(step["position"]) == 3 and abs(np.linalg.norm(step["quaternion"]) - 1) < 1e-3
    scene = np.array(meta["data_contract"]["scene_bounds"])
    lo, hi = scene[:3], scene[3:]
    assert np.all(np.array(step["position"]) >= lo) and np.all(np.array(step["position"]) <= hi)
    assert len(step["translation_index"]) == 3 and len(step["rotation_bins"]) == 3
    assert "| RVT |" in (tmp_path / "eval/results.md").read_text()


def test_a_batch_renders_the_augmented_cloud_with_its_target(frames):
    from peract_data.augmentation import AugmentConfig
    from peract_data.frames import FrameSamples
    from peract_model.registry import get_method

    m = get_method("rvt")
    fs = FrameSamples(frames)
    cfg = m.model_config("smoke", m.contract(fs))
    plain = m.batch(fs, np.array([0, 1]), cfg, None, np.random.default_rng(0))
    moved = m.batch(fs, np.array([0, 1]), cfg, AugmentConfig(), np.random.default_rng(0))
    n = cfg.image_size
    assert plain["views"].shape == (2, 3, 9, n, n) and plain["rot_bins"].shape == (2, 3)
    np.testing.assert_array_equal(plain["trans_index"].numpy(),
                                  point_to_voxel_index(fs.columns["target_pose"][[0, 1], :3], fs.bounds, n))
    assert not torch.equal(plain["views"], moved["views"])
    assert not torch.equal(plain["trans_coord"], moved["trans_coord"])
    again = m.batch(fs, np.array([0, 1]), cfg, AugmentConfig(), np.random.default_rng(0))
    assert torch.equal(again["views"], moved["views"])                       # deterministic from the rng


def _assert_heldout_acts_as_the_policy(ckpt, frames):
    """tools/heldout.py's FramesActor acts on a batch as RVTPolicy on each of its samples' clouds."""
    from heldout import FramesActor

    from peract_data.observation import fused_point_cloud
    from peract_model.registry import load_policy

    actor = FramesActor(ckpt, frames)
    b = actor.data.batch(np.array([0, 1]))
    acts = actor.act(actor.observe(b), b["lang_tokens"], b["lang_mask"])
    policy = load_policy(ckpt)
    for s in range(2):
        cloud = fused_point_cloud(*([b[f"{c}_{k}"][s] for c in actor.data.cameras]
                                    for k in ("depth", "intrinsics", "extrinsics", "rgb")))
        policy._lang["goal"] = (b["lang_tokens"][s:s + 1], b["lang_mask"][s:s + 1])  # the sample's own features
        res = policy.act_on_goal(cloud, b["proprio"][s:s + 1], "goal")
        np.testing.assert_array_equal(res["trans_index"].numpy()[0], acts["index"][s])
        np.testing.assert_array_equal(res["rot_bins"].numpy()[0], acts["rot_bins"][s])
        np.testing.assert_allclose(res["position"][0], acts["position"][s])
    return actor, policy, b


def test_heldout_measures_rvt_as_its_closed_loop_acts_and_its_test_result_compacts(frames, tmp_path):
    """tools/heldout.py's batch route gives the actions RVTPolicy takes on the same observation; a
    test result compacts to docs/results' summary, which tools/table1.py reads back."""
    from compact_results import compact
    from heldout import per_task_accuracy
    from table1 import find_test_results

    _train(frames, tmp_path / "run")
    ckpt = tmp_path / "run/checkpoints/step-0000004"
    actor = _assert_heldout_acts_as_the_policy(ckpt, frames)[0]
    acc = per_task_accuracy(ckpt, frames, grid=40)[TASK]
    assert acc["keyframes"] == len(actor.data) and 0 <= acc["trans_1vox"] <= 1 and 0 <= acc["rot_within_1bin"] <= 1
    shares = acc["by_keyframe"]
    assert set(shares) == {"translation", "rotation", "right"} and all(0 <= x <= 1 for v in shares.values() for x in v)
    assert all(r <= min(t, q) for r, t, q in zip(shares["right"], shares["translation"], shares["rotation"]))
    assert 0 <= acc["demos_all_right"] <= min(shares["right"])

    r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(ckpt), "--recipe", "smoke", "--split", "test",
                                 "--episodes", "1", "--episode-length", "2", "--out", str(tmp_path / "eval"),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    summary = compact(tmp_path / "eval/results.json")
    assert "per_episode" not in summary and summary["per_task"][TASK]["per_variation"]
    assert summary["training"]["samples_seen"] == 4 * 2 and summary["training"]["samples_per_s"] > 0
    (tmp_path / "results").mkdir()
    (tmp_path / "results/rvt-seed0.json").write_text(json.dumps(summary))
    (tmp_path / "results/notes.json").write_text("{}")                        # not a result: left out
    assert [r["method"] for r in find_test_results([str(tmp_path / "results")])] == ["rvt"]


def test_the_one_stage_presets_are_unchanged_and_a_bad_zoom_is_refused_in_one_line():
    """zoom.size 0 (paper, cpu, smoke) is RVT as before: the same network and numbers (a config saved
    before the zoom loads as today's); the zoom presets add only the cube; bad settings name the field."""
    for name in ("paper", "cpu", "smoke"):
        assert PRESETS[name].zoom == Zoom() and PRESETS[name].zoom.size == 0
        saved = PRESETS[name].to_dict()
        del saved["zoom"]
        assert RVTConfig.from_dict(saved) == PRESETS[name]
    assert PRESETS["cpu_zoom"] == PRESETS["cpu"].replace(zoom=Zoom(size=0.25))
    assert PRESETS["smoke_zoom"] == PRESETS["smoke"].replace(zoom=Zoom(size=0.25))
    cfg = PRESETS["smoke"]
    torch.manual_seed(0)
    net = get_method("rvt").build(cfg).eval()
    assert type(net) is MultiViewTransformer and sum(p.numel() for p in net.parameters()) == 92917
    n = cfg.image_size
    views = torch.rand(2, 3, 9, n, n) * 2 - 1
    proprio, lang = torch.rand(2, 4), torch.randn(2, 5, cfg.lang_dim)
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1, 3:] = False
    with torch.no_grad():
        out = net(views, proprio, lang, mask)
    # the sums the code before the zoom printed for the same input (fp32; other CPU kinds round differently)
    sums = {k: float(out[k].double().sum()) for k in ("heatmaps", "rot", "grip", "collide")}
    assert sums == pytest.approx({"heatmaps": -694.66793, "rot": 0.144286, "grip": 0.0203421, "collide": 0.0766318},
                                 rel=1e-3, abs=1e-4)
    assert out["trans_index"].tolist() == [[2, 2, 10], [18, 2, 10]]
    assert out["rot"].argmax(-1).tolist() == [[5, 12, 45], [5, 12, 45]]
    zoomed = get_method("rvt").build(PRESETS["smoke_zoom"])
    assert type(zoomed) is CoarseToFineTransformer and not hasattr(zoomed.coarse, "rot_heads")

    for bad, field in ((dict(size=-0.1), "zoom.size"), (dict(size=float("nan")), "zoom.size"),
                       (dict(size=0.25, jitter=-1.0), "zoom.jitter"), (dict(size=0.25, jitter=0.125), "zoom.jitter"),
                       (dict(size="0.25"), "zoom.size")):
        with pytest.raises(ValueError, match=rf"^RVTConfig\.{field} ") as e:
            cfg.replace(zoom=Zoom(**bad))
        assert "\n" not in str(e.value)
    small_scene = {"language_dim": cfg.lang_dim, "rotation_bins": 72, "scene_bounds": [0, 0, 0, 0.2, 1, 1]}
    with pytest.raises(ArtifactError, match=r"^RVTConfig\.zoom\.size \(0\.25 m\) exceeds the scene's smallest side"):
        get_method("rvt").model_config("smoke_zoom", small_scene)


def test_a_zoom_batch_renders_a_jittered_cube_around_the_target(frames):
    from peract_data.augmentation import AugmentConfig
    from peract_data.frames import FrameSamples

    m = get_method("rvt")
    fs = FrameSamples(frames)
    cfg = m.model_config("smoke_zoom", m.contract(fs))
    b = m.batch(fs, np.array([0, 1]), cfg, AugmentConfig(), np.random.default_rng(0))
    one_stage = m.batch(fs, np.array([0, 1]), m.model_config("smoke", m.contract(fs)), AugmentConfig(),
                        np.random.default_rng(0))
    for k in one_stage:                                   # the same draws and scene views: the cube is drawn last
        assert torch.equal(b[k], one_stage[k]), k
    n, cube = cfg.image_size, b["fine_bounds"].numpy()
    assert b["fine_views"].shape == (2, 3, 9, n, n) and cube.shape == (2, 6)
    np.testing.assert_allclose(cube[:, 3:] - cube[:, :3], 0.25)
    target = voxel_center(b["trans_coord"].double().numpy(), fs.bounds, n)       # the augmented target, metres
    centre = (cube[:, :3] + cube[:, 3:]) / 2
    lo, hi = np.array(fs.bounds[:3]), np.array(fs.bounds[3:])
    moved_inside = np.isclose(cube[:, :3], lo) | np.isclose(cube[:, 3:], hi)     # a cube at a face of the scene
    assert np.all((np.abs(centre - target) <= cfg.zoom.jitter + 1e-6) | moved_inside)
    assert np.any(np.abs(centre - target) > 1e-3)
    np.testing.assert_allclose(voxel_center(b["fine_trans_coord"].double().numpy(), cube, n), target, atol=1e-5)
    again = m.batch(fs, np.array([0, 1]), cfg, AugmentConfig(), np.random.default_rng(0))
    assert all(torch.equal(again[k], b[k]) for k in ("fine_views", "fine_bounds", "fine_trans_coord"))


def test_frames_with_masks_keep_each_cameras_body_ids_beside_the_same_samples(small_demos, small_keyframes, frames,
                                                                            tmp_path):
    """``peract frames --masks`` keeps each camera's body ids (the table, the robot, the task's
    bodies) beside the same samples and images; the frames without masks have no ``masks`` key in
    their config (so their content id is the one made before the option)."""
    from peract_data.frames import FrameSamples
    from peract_data.scene import ROBOT_BODY, TABLE_BODY

    masked = tmp_path / "frames-masks"
    extract_frames(small_demos, small_keyframes, masked, FramesConfig(language_encoder="hash", masks=True))
    plain, fm = FrameSamples(frames), FrameSamples(masked)
    assert not plain.has_masks and fm.has_masks and "masks" not in plain.manifest["config"]
    assert fm.manifest["config"]["masks"] is True and fm.content_id != plain.content_id
    idx = np.arange(len(fm))
    b, b0 = fm.batch(idx), plain.batch(idx)
    assert set(b) - set(b0) == {f"{c}_mask" for c in fm.cameras}
    for k in b0:
        assert np.array_equal(np.asarray(b[k]), np.asarray(b0[k])), k
    ids = np.unique(np.concatenate([b[f"{c}_mask"].reshape(-1) for c in fm.cameras]))
    assert {-1, TABLE_BODY, ROBOT_BODY} <= set(ids.tolist()) and ids.max() > ROBOT_BODY
    assert b["front_mask"].dtype == np.int16


def test_a_smoke_zoom_model_overfits_one_batch(frames):
    """On one repeated batch both stages' heatmap losses fall most of the way to their floor (the
    entropy of the Gaussian target) within 100 steps of LAMB."""
    from peract_data.frames import FrameSamples
    from peract_model.rvt.modeling import translation_loss

    m = get_method("rvt")
    fs = FrameSamples(frames)
    cfg = m.model_config("smoke_zoom", m.contract(fs))
    batch = m.batch(fs, np.array([0, 1]), cfg, None, np.random.default_rng(0))
    torch.manual_seed(0)
    net = m.build(cfg)
    opt = Optimizer(lr=1e-2).build(net.parameters())
    rows, threads = [], torch.get_num_threads()
    torch.set_num_threads(1)                      # small tensors: more threads only wait on each other
    try:
        for _ in range(100):
            res = m.losses(net, batch, cfg, torch.device("cpu"), contextlib.nullcontext, False)
            opt.zero_grad()
            res["loss"].backward()
            opt.step()
            rows.append({k: float(v.detach()) for k, v in res.items()})
    finally:
        torch.set_num_threads(threads)
    first, last = rows[0], rows[-1]
    for loss, coord in (("loss_trans", "fine_trans_coord"), ("loss_trans_coarse", "trans_coord")):
        target = heatmap_target(view_coordinates(batch[coord]), cfg.image_size, cfg.heatmap_sigma, cfg.heatmap_truncate)
        floor = float(translation_loss(torch.log(target + 1e-12), batch[coord], cfg))
        assert last[loss] - floor < 0.2 * (first[loss] - floor), (loss, first[loss], last[loss], floor)
    assert last["acc_trans_1vox"] == last["acc_trans_coarse_1vox"] == last["acc_rot"] == 1.0


def test_a_zoom_checkpoint_trains_and_acts_in_its_cube_through_the_policy_and_heldout(frames, tmp_path):
    """smoke_zoom trained through the CLI: both stages' metrics; the policy observes the cameras'
    images and acts at the centre of a fine cell inside the cube around its coarse point; the held-out
    batch route takes the policy's actions."""
    from peract_model.registry import load_model

    r = _train(frames, tmp_path / "run", model="smoke_zoom")
    assert "translation within 1 voxel" in r.output
    row = read_metrics(tmp_path / "run/metrics.jsonl")[-1]
    assert {"loss_trans_coarse", "acc_trans_coarse_1vox", "acc_trans_1vox"} <= set(row) and np.isfinite(row["loss"])
    ckpt = tmp_path / "run/checkpoints/step-0000004"
    model, meta = load_model(ckpt)
    assert type(model) is CoarseToFineTransformer and model.cfg.zoom.size == 0.25
    actor, policy, b = _assert_heldout_acts_as_the_policy(ckpt, frames)

    images = {c: SimpleNamespace(**{k: b[f"{c}_{k}"][0] for k in ("depth", "intrinsics", "extrinsics", "rgb")})
              for c in actor.data.cameras}
    cloud, proprio, _ = policy.observe(images, True, (0.04, 0.04), 0)
    res = policy.act_on_goal(cloud, proprio, "goal")
    bounds, n = tuple(meta["data_contract"]["scene_bounds"]), model.cfg.image_size
    with torch.no_grad():
        views = render_views(cloud[0][None], cloud[1][None], bounds, n)
        coarse = model.coarse(views, proprio, *policy._lang["goal"])["trans_index"].numpy()
    cube = zoom_bounds(voxel_center(coarse, bounds, n), 0.25, bounds)[0]
    position = res["position"][0]
    assert np.all(position >= cube[:3]) and np.all(position <= cube[3:])
    assert np.all(cube[:3] >= np.array(bounds[:3]) - 1e-9) and np.all(cube[3:] <= np.array(bounds[3:]) + 1e-9)
    cell = point_to_voxel_index(position, cube, n)
    np.testing.assert_allclose(voxel_center(cell, cube, n), position)     # a fine lattice cell's centre
    np.testing.assert_array_equal(res["trans_index"].numpy()[0], point_to_voxel_index(position, bounds, n))
    assert res["q_trans"].shape == (1, n, n, n) and abs(np.linalg.norm(res["quaternion"][0]) - 1) < 1e-6

    r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(ckpt), "--recipe", "smoke", "--split", "test",
                                 "--episodes", "1", "--episode-length", "1", "--out", str(tmp_path / "eval"),
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    step = json.loads((tmp_path / "eval/results.json").read_text())["per_episode"][0]["actions"][0]
    acted = np.array(step["position"])
    assert np.all(acted >= np.array(bounds[:3])) and np.all(acted <= np.array(bounds[3:]))


def test_heldout_places_each_keyframe_in_its_demo_and_counts_demos_right_throughout():
    """The share right at each keyframe's place follows the demo's frame order, not the samples'."""
    from heldout import _by_keyframe

    right = np.array([True, False, True, True, True])
    episode = np.array([3, 3, 3, 7, 7])
    target_frame = np.array([40, 10, 25, 5, 9])          # demo 3's order: 10 (wrong), 25, 40
    got = _by_keyframe({"translation": np.ones(5, bool), "right": right}, episode, target_frame)
    assert got == {"by_keyframe": {"translation": [1.0, 1.0, 1.0], "right": [0.5, 1.0, 1.0]}, "demos_all_right": 0.5}
