"""``peract import rlbench``: RLBench's saved-demo layout into a demos artifact, then keyframe ->
voxelize -> train on it.

The test writes the RLBench layout itself, following RLBench's conventions (``tools/dataset_generator.py``,
``rlbench/backend/utils.py``, PyRep's camera model) independently of the importer: it turns the two
real demos of ``small_demos`` into ``<task>/variation<k>/episodes/episode<i>/`` with a pickled
``rlbench.demo.Demo`` of ``rlbench.backend.observation.Observation``s (classes of stand-in modules
with RLBench's names), 24-bit RGB-encoded depth PNGs normalised between near and far, RGB-coded mask
handles, intrinsics with CoppeliaSim's negative focal lengths and camera poses in RLBench's world
frame (peract's minus the default world offset).
"""
import os
import pickle
import sys
import types

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from peract_cli.main import cli
from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError
from peract_data.keyframes import KeyframeSet
from peract_data.observation import fused_point_cloud
from peract_data.storage import read_manifest
from stages.import_rlbench import DEFAULT_OFFSET, RLBENCH_SCENE_BOUNDS, RLBenchImportConfig, import_rlbench

TASK = "slide_block_to_color_target"
NEAR = 0.01
OFFSET = np.asarray(DEFAULT_OFFSET)
FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # RLBench's camera axes against OpenCV's (x and y flipped)


# --- RLBench's side, written from its conventions -------------------------------------------------

def _rlbench_classes():
    """Classes named like RLBench's, in stand-in modules, so pickle records their real names."""
    demo_mod = types.ModuleType("rlbench.demo")
    obs_mod = types.ModuleType("rlbench.backend.observation")

    class Demo:
        def __init__(self, observations, random_seed=None):
            self._observations = observations
            self.random_seed = random_seed

    class Observation:
        pass

    Demo.__module__, Demo.__qualname__ = "rlbench.demo", "Demo"
    Observation.__module__, Observation.__qualname__ = "rlbench.backend.observation", "Observation"
    demo_mod.Demo, obs_mod.Observation = Demo, Observation
    return {"rlbench": types.ModuleType("rlbench"), "rlbench.backend": types.ModuleType("rlbench.backend"),
            "rlbench.demo": demo_mod, "rlbench.backend.observation": obs_mod}


def _depth_png(unit):
    """RLBench's float_array_to_rgb_image(depth in [0, 1], scale 2**24 - 1): R high byte."""
    v = np.floor(np.clip(unit, 0, 1) * (2 ** 24 - 1) + 0.5).astype(np.uint32)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8)


def _mask_png(handles):
    h = handles.astype(np.uint32)
    return np.stack([h & 255, (h >> 8) & 255, (h >> 16) & 255], -1).astype(np.uint8)


def write_rlbench_layout(demos, root, far, collision_labels=True, paraphrases=("another phrasing",)):
    """The episodes of ``demos`` as RLBench would have saved them; returns their folders. Without
    ``collision_labels`` the observations have no ignore_collisions, as mainline RLBench's."""
    r = DemoReader(demos)
    mods = _rlbench_classes()
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    folders = []
    try:
        for e in range(r.num_episodes):
            m = r.episode_meta(e)
            f = r.episode_frames(e)
            var_dir = root / m["task"] / f"variation{m['variation']}"
            ep_dir = var_dir / "episodes" / f"episode{e}"
            observations = []
            for t in range(m["num_frames"]):
                o = mods["rlbench.backend.observation"].Observation()
                for c in ("left_shoulder", "right_shoulder", "overhead", "wrist", "front"):
                    for kind in ("rgb", "depth", "mask", "point_cloud"):
                        setattr(o, f"{c}_{kind}", None)
                pose = f["gripper_pose"][t].copy()
                pose[:3] -= OFFSET
                o.joint_positions, o.joint_velocities = f["joint_positions"][t], f["joint_velocities"][t]
                o.joint_forces = np.zeros(7)
                o.gripper_open = float(f["gripper_open"][t])
                o.gripper_pose, o.gripper_matrix = pose, np.eye(4)
                o.gripper_joint_positions = f["finger_positions"][t]
                o.gripper_touch_forces, o.task_low_dim_state = np.zeros(6), np.zeros(3)
                if collision_labels:
                    o.ignore_collisions = np.float64(f["ignore_collisions"][t])
                o.misc = {}
                for c in r.cameras:
                    K = f[f"{c}_intrinsics"][t].copy()
                    K[0, 0], K[1, 1] = -K[0, 0], -K[1, 1]
                    T = f[f"{c}_extrinsics"][t] @ FLIP
                    T[:3, 3] -= OFFSET
                    o.misc.update({f"{c}_camera_intrinsics": K, f"{c}_camera_extrinsics": T,
                                   f"{c}_camera_near": NEAR, f"{c}_camera_far": far})
                    for kind, img in (("rgb", f[f"{c}_rgb"][t]),
                                      ("depth", _depth_png((f[f"{c}_depth"][t] - NEAR) / (far - NEAR))),
                                      ("mask", _mask_png(f[f"{c}_mask"][t] + 1))):
                        (ep_dir / f"{c}_{kind}").mkdir(parents=True, exist_ok=True)
                        Image.fromarray(img).save(ep_dir / f"{c}_{kind}" / f"{t}.png")
                observations.append(o)
            demo = mods["rlbench.demo"].Demo(observations, random_seed=np.random.RandomState(e).get_state())
            with open(ep_dir / "low_dim_obs.pkl", "wb") as fh:
                pickle.dump(demo, fh)
            # stepjam's RLBench keeps the descriptions per variation, PerAct's fork per episode
            target = ep_dir if e == 0 else var_dir
            with open(target / "variation_descriptions.pkl", "wb") as fh:
                pickle.dump([m["goal"], *paraphrases], fh)
            folders.append(ep_dir)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    return folders


def rlbench_points(depth_png, near, far, K, T):
    """World points as PyRep's pointcloud_from_depth_and_camera_params computes them."""
    a = depth_png.astype(np.float64)
    d = near + (a[..., 0] * 65536 + a[..., 1] * 256 + a[..., 2]) / (2 ** 24 - 1) * (far - near)
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([u * d, v * d, d, np.ones_like(d)], -1).reshape(-1, 4)
    R, C = T[:3, :3], T[:3, 3:4]
    proj = np.vstack([K @ np.hstack([R.T, -R.T @ C]), [0, 0, 0, 1]])
    return (np.linalg.inv(proj)[:3] @ pix.T).T


# --- tests -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rlbench(small_demos, tmp_path_factory):
    root = tmp_path_factory.mktemp("rlbench") / "data"
    r = DemoReader(small_demos)
    far = float(max(r.frames(names=[f"{c}_depth"])[f"{c}_depth"].max() for c in r.cameras)) + 0.01
    folders = write_rlbench_layout(small_demos, root, far)
    out = root.parent / "imported"
    manifest = import_rlbench(root, out)
    return root, folders, far, out, manifest


def test_import_matches_the_recorded_demos(rlbench, small_demos):
    root, folders, far, out, manifest = rlbench
    a, b = DemoReader(small_demos), DemoReader(out)
    assert (b.num_episodes, b.num_frames, b.tasks, b.cameras, b.image_size) == \
        (a.num_episodes, a.num_frames, a.tasks, a.cameras, a.image_size)
    assert b.goals == a.goals and list(b.meta["variation"]) == list(a.meta["variation"])
    assert b.goal_paraphrases == tuple((g, "another phrasing") for g in a.goals)    # every description kept
    assert list(b.meta["seed"]) == [-1, -1] and b.attrs["source"] == "rlbench"
    m = read_manifest(out)
    assert m["kind"] == "demos" and m["config"]["fps"] == 20 and m["config"]["source"] == "rlbench"
    for name in ("joint_positions", "joint_velocities", "finger_positions", "gripper_open", "ignore_collisions",
                 "timestep"):
        np.testing.assert_array_equal(b.low_dim([name])[name], a.low_dim([name])[name], err_msg=name)
    np.testing.assert_allclose(b.low_dim(["gripper_pose"])["gripper_pose"], a.low_dim(["gripper_pose"])["gripper_pose"],
                               atol=1e-12)
    for c in a.cameras:
        x, y = a.frames(names=[f"{c}_{n}" for n in ("rgb", "depth", "mask", "intrinsics", "extrinsics")]), \
            b.frames(names=[f"{c}_{n}" for n in ("rgb", "depth", "mask", "intrinsics", "extrinsics")])
        np.testing.assert_array_equal(y[f"{c}_rgb"], x[f"{c}_rgb"])
        np.testing.assert_array_equal(y[f"{c}_mask"], x[f"{c}_mask"] + 1)           # RLBench handles
        np.testing.assert_allclose(y[f"{c}_depth"], x[f"{c}_depth"], atol=(far - NEAR) / 2 ** 24 + 1e-6)
        np.testing.assert_allclose(y[f"{c}_intrinsics"], x[f"{c}_intrinsics"], atol=1e-12)
        np.testing.assert_allclose(y[f"{c}_extrinsics"], x[f"{c}_extrinsics"], atol=1e-12)
    # The same content id from the same files; the offset maps RLBench's bounds onto peract's.
    assert import_rlbench(root, root.parent / "again")["content_id"] == manifest["content_id"]
    from peract_data.scene import SCENE_BOUNDS
    np.testing.assert_allclose(np.asarray(RLBENCH_SCENE_BOUNDS) + np.r_[OFFSET, OFFSET], SCENE_BOUNDS, atol=1e-9)


def test_imported_cameras_see_what_rlbench_sees(rlbench):
    """PyRep's back-projection of the RLBench files = peract's of the imported frames, moved by the offset."""
    root, folders, far, out, _ = rlbench
    b = DemoReader(out)
    demo_pkl = (folders[0] / "low_dim_obs.pkl").read_bytes()
    from peract_data.rlbench import load_pickle

    obs = load_pickle(folders[0] / "low_dim_obs.pkl", demo_pkl)._observations
    t = len(obs) // 2
    f = b.episode_frames(0, start=t, stop=t + 1)
    ours, _ = fused_point_cloud(*([f[f"{c}_{n}"][0] for c in b.cameras] for n in ("depth", "intrinsics", "extrinsics", "rgb")))
    theirs = np.concatenate([rlbench_points(np.asarray(Image.open(folders[0] / f"{c}_depth" / f"{t}.png")), NEAR, far,
                                            obs[t].misc[f"{c}_camera_intrinsics"], obs[t].misc[f"{c}_camera_extrinsics"])
                             for c in b.cameras])
    np.testing.assert_allclose(ours.numpy(), theirs + OFFSET, atol=2e-4)


@pytest.mark.slow
def test_imported_demos_keyframe_voxelize_and_train(rlbench, small_keyframes, tmp_path):
    from stages.keyframe import extract_keyframes
    from stages.train import TrainConfig, read_metrics, train
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    _, _, _, out, _ = rlbench
    kf = extract_keyframes(out, tmp_path / "kf")
    ours, theirs = KeyframeSet(tmp_path / "kf"), KeyframeSet(small_keyframes)
    for e in range(ours.num_episodes):
        assert ours.keyframes(e).tolist() == theirs.keyframes(e).tolist()
    assert kf["summary"]["samples"] > 0
    vox = voxelize_demos(out, tmp_path / "kf", tmp_path / "vox", VoxelizeConfig(voxel_size=20, language_encoder="hash"))
    assert vox["summary"]["samples"] == kf["summary"]["samples"] and vox["summary"]["voxels"] > 0
    row = train(tmp_path / "vox", tmp_path / "run", TrainConfig(model="smoke", iterations=3, batch_size=2,
                                                                checkpoint_every=3), progress=False)
    rows = read_metrics(tmp_path / "run/metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3] and np.isfinite(row["loss"])
    # training draws one of the wordings per sample; without a generator (evaluation, view) the first
    import torch

    from peract_data.dataset import VoxelShards

    shards = VoxelShards(tmp_path / "vox")
    assert shards.paraphrase_rows is not None and "another phrasing" in shards.goals
    idx = np.zeros(32, np.int64)
    first = shards.batch(idx)["lang_tokens"]
    drawn = shards.batch(idx, rng=np.random.default_rng(0))["lang_tokens"]
    other = shards.goals.index("another phrasing")
    assert torch.equal(first[0], shards.lang_tokens[int(shards.columns["lang_index"][0])])
    assert {bool(torch.equal(t, shards.lang_tokens[other])) for t in drawn} == {True, False}
    assert (tmp_path / "run/checkpoints/step-0000003/model.safetensors").is_file()


def test_restricted_unpickler_refuses_code(rlbench, tmp_path):
    root, folders, _, _, _ = rlbench
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(root / TASK, bad / TASK)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.makedirs, (str(marker),))

    ep = next((bad / TASK).glob("variation*/episodes/episode0"))
    (ep / "low_dim_obs.pkl").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(ArtifactError, match=r"refusing to unpickle (posix|os)\.makedirs"):
        import_rlbench(bad, tmp_path / "out")
    assert not marker.exists() and not (tmp_path / "out").exists()
    r = CliRunner().invoke(cli, ["import", "rlbench", str(bad), "--out", str(tmp_path / "out"), "--no-progress"])
    assert r.exit_code != 0 and "refusing to unpickle" in r.output and len(r.output.strip().splitlines()) == 1
    assert not marker.exists()


def test_mainline_rlbench_without_collision_labels_or_paraphrases(small_demos, rlbench, tmp_path):
    """Demos without collision labels are imported with a warning naming the count; one description
    per variation keeps the store as it was (no paraphrase attribute, the same configuration)."""
    _, _, far, _, manifest = rlbench
    root = tmp_path / "mainline"
    write_rlbench_layout(small_demos, root, far, collision_labels=False, paraphrases=())
    r = CliRunner().invoke(cli, ["import", "rlbench", str(root), "--out", str(tmp_path / "d"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert r.output.count("warning: 2 of 2 episodes have no collision labels") == 1
    assert r.output.count("PyBullet re-creation") == 1
    m = read_manifest(tmp_path / "d")
    assert "goal_paraphrases" not in m["config"] and "goal_paraphrases" in manifest["config"]
    demos = DemoReader(tmp_path / "d")
    assert "goal_paraphrases" not in demos.attrs and demos.goal_paraphrases == tuple((g,) for g in demos.goals)
    assert not demos.low_dim(["ignore_collisions"])["ignore_collisions"].any()
    kf = CliRunner().invoke(cli, ["keyframe", str(tmp_path / "d"), "--out", str(tmp_path / "kf")])
    assert kf.exit_code == 0 and "0.0%" not in kf.output and "2 episode(s) have no oracle waypoints" in kf.output
    assert f"wrote {tmp_path / 'kf'} (" in kf.output


def test_cli_import_and_layout_errors(rlbench, tmp_path):
    root, folders, _, _, manifest = rlbench
    r = CliRunner().invoke(cli, ["import", "rlbench", str(root / TASK), "--out", str(tmp_path / "d"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "imported 2 RLBench episodes" in r.output and manifest["content_id"] in r.output  # a task folder works too
    r = CliRunner().invoke(cli, ["import", "rlbench", str(root), "--cameras", "front,overhead", "--out",
                                 str(tmp_path / "e"), "--no-progress"])
    assert r.exit_code != 0 and "overhead_rgb" in r.output and not (tmp_path / "e").exists()
    with pytest.raises(ArtifactError, match="no RLBench task folders"):
        import_rlbench(tmp_path, tmp_path / "f")
    with pytest.raises(ArtifactError, match="world-offset"):
        import_rlbench(root, tmp_path / "g", RLBenchImportConfig(world_offset=(0.0, 1.0)))
