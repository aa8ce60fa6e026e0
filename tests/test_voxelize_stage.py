"""The voxelize stage on real (small) demos: targets from the target keyframe, voxels equal to
voxelizing the frame directly, augmented copies, refusals (nothing written), workers, CLI, info."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.actions import ActionSpace, discretize
from peract_data.demo_store import DemoReader, write_demos
from peract_data.errors import ArtifactError
from peract_data.scene import SCENE_BOUNDS
from peract_data.storage import open_group, read_manifest
from peract_data.keyframes import open_keyframes
from stages.keyframe import extract_keyframes
from peract_data.observation import EPISODE_LENGTH, proprio_time
from stages.voxelize import VoxelizeConfig, voxelize_demos

V = 20
TASK = "slide_block_to_color_target"


@pytest.fixture(scope="module")
def inputs(small_demos, small_keyframes):
    return small_demos, small_keyframes


@pytest.fixture(scope="module")
def voxels(inputs, tmp_path_factory):
    demos, kf = inputs
    out = tmp_path_factory.mktemp("vox") / "voxels"
    m = voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash"))
    return out, m


@pytest.fixture(scope="module")
def augmented(inputs, tmp_path_factory):
    demos, kf = inputs
    out = tmp_path_factory.mktemp("aug") / "voxels"
    m = voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash", augment_copies=1, seed=3))
    return out, m


def columns(out: Path) -> dict[str, np.ndarray]:
    g = open_group(out / "shards.zarr")
    return {name: np.asarray(a[...]) for name, a in g["samples"].arrays()}


def all_arrays(out: Path) -> dict[str, np.ndarray]:
    import zarr

    g = open_group(out / "shards.zarr")
    return {name: np.asarray(a[...]) for name, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}


def siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(path.name))


def test_manifest_and_layout(inputs, voxels):
    demos, kf = inputs
    out, m = voxels
    assert m["kind"] == "voxels"
    assert m["inputs"] == {"demos": read_manifest(demos)["content_id"], "keyframes": read_manifest(kf)["content_id"]}
    assert m["config"]["scene_bounds"] == list(SCENE_BOUNDS) and m["config"]["voxel_size"] == V
    # how the demos drew the robot travels on, so that evaluation can draw it the same way
    assert read_manifest(demos)["config"]["sim"]["robot_visual_meshes"] == "collision"
    assert m["config"]["robot_visual_meshes"] == "collision"
    assert open_group(out / "shards.zarr").attrs["robot_visual_meshes"] == "collision"
    ks = open_keyframes(kf)
    S = len(ks.samples["episode"])
    s = m["summary"]
    assert s["samples"] == S and s["tasks"][TASK]["samples"] == S
    assert s["tasks"][TASK]["keyframe_pairs"] == int((ks.samples["kind"] == 0).sum())
    assert 0 < s["occupancy"]["mean"] < 1 and s["dense_bytes_per_sample"] == 40 * V ** 3
    g = open_group(out / "shards.zarr")
    assert g["voxels/index"].dtype == np.int32 and g["voxels/xyz"].shape[1:] == (3,)
    assert g["language/tokens"].shape == (1, 77, 64) and g["language/mask"].dtype == bool
    c = columns(out)
    assert c["voxel_ends"][-1] == g["voxels/index"].shape[0] == s["voxels"]
    # canonical order = the keyframe artifact's sample order
    np.testing.assert_array_equal(c["episode"], ks.samples["episode"])
    np.testing.assert_array_equal(c["frame"], ks.samples["frame"])
    np.testing.assert_array_equal(c["target_frame"], ks.samples["target"])
    np.testing.assert_array_equal(c["kind"], ks.samples["kind"])
    assert (c["copy"] == 0).all()
    # every array has the checksum codec
    for name in ("voxels/index", "samples/proprio", "language/tokens"):
        meta = json.loads((out / "shards.zarr" / name / "zarr.json").read_text())
        assert "crc32c" in json.dumps(meta["codecs"])


def test_targets_come_from_the_target_keyframe(inputs, voxels):
    demos, kf = inputs
    out, _ = voxels
    r = DemoReader(demos)
    low = r.low_dim()
    ks = open_keyframes(kf)
    c = columns(out)
    space = ActionSpace(bounds=SCENE_BOUNDS, voxel_size=V)
    differs = 0
    for i in range(len(c["frame"])):
        e = int(c["episode"][i])
        g_in, g_t = r.episode_starts[e] + c["frame"][i], r.episode_starts[e] + c["target_frame"][i]
        pose = low["gripper_pose"][g_t]
        a = discretize(pose[:3], pose[3:], low["gripper_open"][g_t], low["ignore_collisions"][g_t], space)
        np.testing.assert_array_equal(c["translation"][i], a.translation)
        np.testing.assert_array_equal(c["rotation"][i], a.rotation)
        assert c["gripper_open"][i] == a.gripper_open
        assert c["ignore_collisions"][i] == low["ignore_collisions"][g_t]
        np.testing.assert_allclose(c["target_pose"][i], pose)
        if low["ignore_collisions"][g_in] != low["ignore_collisions"][g_t]:
            differs += 1
        # proprio: input frame's gripper state + time of the keyframe step
        step = int(np.searchsorted(ks.keyframes(e), c["target_frame"][i]))
        assert c["keyframe_step"][i] == step
        np.testing.assert_allclose(c["proprio"][i], [low["gripper_open"][g_in], *low["finger_positions"][g_in],
                                                     proprio_time(step, EPISODE_LENGTH)], atol=1e-6)
    # slide_block: the first motion avoids collisions, the later slides ignore them
    assert differs > 0
    assert c["proprio"][0, 3] == pytest.approx(1.0)


def test_voxels_equal_direct_voxelization(inputs, voxels):
    from peract_data.dataset import VoxelShards
    from peract_data.voxels import CH_INDEX, CH_OCC, CH_RGB, CH_XYZ, voxelize_cameras, xyz_quantization_error

    demos, _ = inputs
    out, _ = voxels
    r = DemoReader(demos)
    ds = VoxelShards(out)
    for i in (0, len(ds) - 1):
        e, f = int(ds.columns["episode"][i]), int(ds.columns["frame"][i])
        names = [f"{cam}_{n}" for cam in r.cameras for n in ("rgb", "depth", "intrinsics", "extrinsics")]
        fr = r.read_frames([r.episode_starts[e] + f], names)
        stack = lambda n: np.stack([fr[f"{cam}_{n}"][0] for cam in r.cameras])[None]  # noqa: E731
        dense = voxelize_cameras(stack("rgb"), stack("depth"), stack("intrinsics"), stack("extrinsics"),
                                 SCENE_BOUNDS, V)[0].numpy()
        got = ds[i]["voxels"].numpy()
        np.testing.assert_array_equal(got[CH_OCC], dense[CH_OCC])
        np.testing.assert_array_equal(got[CH_INDEX], dense[CH_INDEX])
        assert np.abs(got[CH_XYZ] - dense[CH_XYZ]).max() <= xyz_quantization_error(SCENE_BOUNDS, V) + 1e-6
        assert np.abs(got[CH_RGB] - dense[CH_RGB]).max() <= 1 / 255 + 1e-6
        assert dense[CH_OCC].sum() > 50


def test_augmented_copies(voxels, augmented):
    out0, _ = voxels
    out, m = augmented
    c0, c = columns(out0), columns(out)
    assert len(c["copy"]) == 2 * len(c0["copy"])
    np.testing.assert_array_equal(c["copy"], np.tile([0, 1], len(c0["copy"])))
    orig, aug = c["copy"] == 0, c["copy"] == 1
    # the originals are unchanged by storing copies
    for name in ("translation", "rotation", "target_pose", "proprio", "ignore_collisions"):
        np.testing.assert_array_equal(c[name][orig], c0[name])
    lo, hi = np.asarray(SCENE_BOUNDS[:3]), np.asarray(SCENE_BOUNDS[3:])
    pos = c["target_pose"][aug, :3]
    assert np.all(pos >= lo) and np.all(pos <= hi)
    assert np.all(np.abs(pos - c0["target_pose"][:, :3]).max(axis=1) > 1e-4)
    space = ActionSpace(bounds=SCENE_BOUNDS, voxel_size=V)
    for k, i in enumerate(np.flatnonzero(aug)):
        M = c["augment_matrix"][i]
        np.testing.assert_allclose(M[:3, :3] @ c0["target_pose"][k, :3] + M[:3, 3], c["target_pose"][i, :3], atol=1e-9)
        p = c["target_pose"][i]
        a = discretize(p[:3], p[3:], c["gripper_open"][i], c["ignore_collisions"][i], space)
        np.testing.assert_array_equal(c["translation"][i], a.translation)
        np.testing.assert_array_equal(c["rotation"][i], a.rotation)
        assert c["gripper_open"][i] == c0["gripper_open"][k] and c["ignore_collisions"][i] == c0["ignore_collisions"][k]
    assert (c["translation"][aug] != c0["translation"]).any()
    np.testing.assert_array_equal(c["augment_matrix"][orig], np.broadcast_to(np.eye(4), (orig.sum(), 4, 4)))
    a = m["summary"]["augmentation"]
    assert a["augmented_samples"] == aug.sum() and a["draws"] >= aug.sum() and a["gave_up"] == 0
    # the voxels of a copy differ from its original's
    ends = np.concatenate([[0], c["voxel_ends"]])
    idx = np.asarray(open_group(out / "shards.zarr")["voxels/index"][...])
    assert not np.array_equal(idx[ends[0]:ends[1]], idx[ends[1]:ends[2]])


@pytest.mark.slow  # 2 spawn workers
def test_workers_do_not_change_the_output(inputs, augmented, tmp_path):
    demos, kf = inputs
    out1, m1 = augmented
    out2 = tmp_path / "voxels"
    m2 = voxelize_demos(demos, kf, out2, VoxelizeConfig(voxel_size=V, language_encoder="hash", augment_copies=1,
                                                        seed=3, workers=2))
    assert m2["content_id"] == m1["content_id"] and m2["summary"] == m1["summary"]
    a1, a2 = all_arrays(out1), all_arrays(out2)
    assert a1.keys() == a2.keys()
    for name in a1:
        np.testing.assert_array_equal(a1[name], a2[name], err_msg=name)


def test_refuses_keyframes_of_other_demos(inputs, tmp_path):
    demos, kf = inputs
    r = DemoReader(demos)
    other = tmp_path / "other_demos"
    write_demos(other, [r.episode(0)], config={"note": "a different demos artifact"})
    other_kf = tmp_path / "other_kf"
    extract_keyframes(other, other_kf)
    out = tmp_path / "voxels"
    with pytest.raises(ArtifactError, match="extracted from other demos: rerun peract keyframe on") as e:
        voxelize_demos(demos, other_kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash"))
    assert "\n" not in str(e.value)
    assert siblings(out) == []


def test_refuses_bad_voxel_size_and_empty_demos(inputs, tmp_path):
    demos, kf = inputs
    out = tmp_path / "voxels"
    with pytest.raises(ArtifactError, match="not a multiple of the model's patch size 5; use 20 or 25"):
        voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=22, patch_size=5, language_encoder="hash"))
    with pytest.raises(ArtifactError, match="voxel-size"):
        voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=0, language_encoder="hash"))
    empty = tmp_path / "empty"
    write_demos(empty, [], image_size=16)
    with pytest.raises(ArtifactError, match="no episodes"):
        voxelize_demos(empty, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash"))
    with pytest.raises(ArtifactError, match="expected 'keyframes'"):
        voxelize_demos(demos, demos, out, VoxelizeConfig(voxel_size=V, language_encoder="hash"))
    with pytest.raises(ArtifactError, match="unknown language encoder"):
        voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="nope"))
    assert siblings(out) == []


def test_refuses_existing_output(inputs, voxels):
    demos, kf = inputs
    out, m = voxels
    with pytest.raises(ArtifactError, match="already exists"):
        voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash"))
    assert read_manifest(out)["content_id"] == m["content_id"]


def _one_line_error(result, needle: str) -> None:
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and needle in errors[0], result.output


def test_cli(inputs, voxels, tmp_path):
    demos, kf = inputs
    run = lambda *a: CliRunner().invoke(cli, [str(x) for x in a], catch_exceptions=False)  # noqa: E731
    out = tmp_path / "v"
    _one_line_error(run("voxelize", tmp_path / "missing", kf, "--out", out, "--language-encoder", "hash"),
                    "does not exist")
    _one_line_error(run("voxelize", demos, kf, "--out", out, "--voxel-size", "33", "--language-encoder", "hash"),
                    "not a multiple")
    assert siblings(out) == []
    r = run("voxelize", demos, kf, "--out", out, "--voxel-size", V, "--patch-size", VoxelizeConfig().patch_size,
            "--language-encoder", "hash", "--no-progress")
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and TASK in r.output
    assert read_manifest(out)["content_id"] == voxels[1]["content_id"]  # workers/CLI do not change the id
    r = run("info", out)
    assert r.exit_code == 0, r.output
    assert "voxels artifact" in r.output and "samples:" in r.output and TASK in r.output
    r = run("info", out, "--json", "--verify")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["verified"].startswith("all chunks decoded")


def test_default_grid_is_the_default_models():
    """voxelize with its defaults makes the grid that ``TrainConfig()``'s model takes (a recipe sets its own)."""
    from peract_model.peract.config import PRESETS as MODEL_PRESETS
    from stages.train import TrainConfig

    model = MODEL_PRESETS[TrainConfig().model]
    assert (VoxelizeConfig().voxel_size, VoxelizeConfig().patch_size) == (model.voxel_size, model.patch_size)


def test_scene_bounds_are_the_grids_box(inputs, voxels, tmp_path):
    """--scene-bounds moves the grid: the voxels are those of the frame over the new box, the box
    travels in the data contract (training and evaluation read it there), the content id changes;
    a bad box is refused in one line and nothing is written."""
    from peract_data.dataset import VoxelShards, voxels_contract
    from peract_data.voxels import CH_OCC, voxelize_cameras

    demos, kf = inputs
    shifted = SCENE_BOUNDS[:2] + (SCENE_BOUNDS[2] + 0.025,) + SCENE_BOUNDS[3:5] + (SCENE_BOUNDS[5] + 0.025,)
    out = tmp_path / "shifted"
    m = voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash", scene_bounds=shifted))
    assert m["content_id"] != voxels[1]["content_id"]
    ds = VoxelShards(out)
    assert tuple(voxels_contract(ds)["scene_bounds"]) == pytest.approx(shifted)
    r = DemoReader(demos)
    e, f = int(ds.columns["episode"][0]), int(ds.columns["frame"][0])
    names = [f"{cam}_{n}" for cam in r.cameras for n in ("rgb", "depth", "intrinsics", "extrinsics")]
    fr = r.read_frames([r.episode_starts[e] + f], names)
    stack = lambda n: np.stack([fr[f"{cam}_{n}"][0] for cam in r.cameras])[None]  # noqa: E731
    occupancy = lambda b: voxelize_cameras(stack("rgb"), stack("depth"), stack("intrinsics"),  # noqa: E731
                                           stack("extrinsics"), b, V)[0].numpy()[CH_OCC]
    np.testing.assert_array_equal(ds[0]["voxels"].numpy()[CH_OCC], occupancy(shifted))
    assert not np.array_equal(occupancy(shifted), occupancy(SCENE_BOUNDS))

    run = lambda *a: CliRunner().invoke(cli, [str(x) for x in a], catch_exceptions=False)  # noqa: E731
    bad = tmp_path / "bad"
    _one_line_error(run("voxelize", demos, kf, "--out", bad, "--voxel-size", V, "--language-encoder", "hash",
                        "--scene-bounds", "0,0,0,1,1"), "needs 6 finite numbers")
    _one_line_error(run("voxelize", demos, kf, "--out", bad, "--voxel-size", V, "--language-encoder", "hash",
                        "--scene-bounds", "0,0,0.5,1,1,0.2"), "minimum must be below")
    assert siblings(bad) == []
