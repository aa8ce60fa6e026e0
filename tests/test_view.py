"""`peract view`: a Rerun recording of a real demo, read back with the installed SDK; the logged
camera transform + pinhole reproduce `depth_to_points`; bad input writes nothing; voxel helpers."""
import os

import numpy as np
import pytest
from click.testing import CliRunner

rr = pytest.importorskip("rerun")

from peract_cli.main import cli  # noqa: E402
from peract_data import visualize as viz  # noqa: E402
from peract_data.demo_store import DemoReader  # noqa: E402
from peract_data.geometry import depth_to_points  # noqa: E402
from peract_data.voxels import flat_index, voxel_center, voxel_sizes  # noqa: E402
from peract_data.keyframes import open_keyframes
from stages.keyframe import extract_keyframes  # noqa: E402
from stages.view import ViewConfig, view_demos, view_sample  # noqa: E402


@pytest.fixture(autouse=True)
def _no_home_writes(tmp_path, monkeypatch):
    """Keep anything Rerun might write (analytics, caches) out of the home folder."""
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME", "XDG_STATE_HOME"):
        monkeypatch.setenv(var, str(tmp_path / "xdg"))


@pytest.fixture(scope="module")
def keyframes(small_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("view_kf") / "kf"
    extract_keyframes(small_demos, out)
    return out


@pytest.fixture(scope="module")
def recording(small_demos, keyframes, tmp_path_factory):
    """Episode 1 with keyframes, through the CLI."""
    out = tmp_path_factory.mktemp("view") / "ep1.rrd"
    res = CliRunner().invoke(cli, ["view", str(small_demos), "--episode", "1", "--keyframes", str(keyframes),
                                   "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert f"rerun {out}" in res.output
    return out


def _rows(path, entity):
    """(frames, {component: [values per row]}) of every temporal row logged at ``entity``."""
    from rerun.chunk import RrdReader

    frames, cols = [], {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        n = rb.num_rows
        frames += rb.column("frame").to_pylist()
        for name in rb.schema.names:
            if ":" in name:
                col = cols.setdefault(name, [None] * (len(frames) - n))
                col += rb.column(name).to_pylist()
        for col in cols.values():
            col += [None] * (len(frames) - len(col))
    return np.asarray(frames), cols


def _latest(path, entity, component, frame):
    """The value of ``component`` at ``entity`` in effect at ``frame`` (latest-at)."""
    frames, cols = _rows(path, entity)
    best = None
    for f, v in zip(frames, cols[component]):
        if v is not None and f <= frame and (best is None or f >= best[0]):
            best = (f, v)
    assert best is not None, f"{entity}:{component} not logged by frame {frame}"
    return np.asarray(best[1][0], np.float64)


def test_recording_has_every_entity_on_every_frame(small_demos, keyframes, recording):
    reader = DemoReader(small_demos)
    n = reader.episode_meta(1)["num_frames"]
    idx = viz.rrd_index(recording)
    per_frame = [viz.GRIPPER, viz.TRAJECTORY, viz.POINTS, viz.GRIPPER_OPEN, viz.NEXT_KEYFRAME,
                 *[f"{viz.JOINTS}/{i}" for i in range(7)],
                 *[f"{viz.CAMERAS}/{c}/{k}" for c in reader.cameras for k in ("rgb", "depth")],
                 f"{viz.CAMERAS}/wrist"]
    for entity in per_frame:
        assert idx[entity]["frames"] == list(range(n)), entity
    for c in reader.cameras:  # fixed cameras: pose logged once, at frame 0
        assert idx[f"{viz.CAMERAS}/{c}"]["frames"][0] == 0
        assert "Pinhole:image_from_camera" in idx[f"{viz.CAMERAS}/{c}"]["components"]
        assert "Transform3D:mat3x3" in idx[f"{viz.CAMERAS}/{c}"]["components"]
    for entity in (viz.WORLD, viz.SCENE_BOX, viz.GOAL, viz.WAYPOINTS, viz.KEYFRAMES):
        assert idx[entity]["static"], entity
    assert "Scalars:scalars" in idx[f"{viz.JOINTS}/0"]["components"]
    assert "TextDocument:text" in idx[viz.GOAL]["components"]
    # the timeline spans exactly the episode's frames
    assert sorted(set().union(*(e["frames"] for e in idx.values()))) == list(range(n))
    # one TextLog for the goal plus one per keyframe
    kf = open_keyframes(keyframes).keyframes(1)
    frames, cols = _rows(recording, viz.EVENTS)
    texts = [t[0] for t in cols["TextLog:text"]]
    assert sorted(frames.tolist()) == sorted([0, *kf.tolist()])
    assert texts[0].startswith("goal: ") and reader.episode_meta(1)["goal"] in texts[0]
    # logged values equal the stored ones
    pose = reader.episode_frames(1, ["gripper_pose"])["gripper_pose"]
    j = n // 2
    assert np.allclose(_latest(recording, viz.GRIPPER, "Transform3D:translation", j), pose[j, :3], atol=1e-6)
    assert np.allclose(_latest(recording, viz.GRIPPER, "Transform3D:quaternion", j), pose[j, 3:], atol=1e-6)
    wps = reader.waypoint_array(1)
    from rerun.chunk import RrdReader
    static = {c.entity_path.lstrip("/"): c.to_record_batch() for c in RrdReader(str(recording)).stream().to_chunks()
              if c.is_static}
    assert np.allclose(np.asarray(static[viz.WAYPOINTS].column("Points3D:positions").to_pylist()[0]), wps[:, :3], atol=1e-6)
    assert np.allclose(np.asarray(static[viz.KEYFRAMES].column("Points3D:positions").to_pylist()[0]), pose[kf, :3], atol=1e-6)


def test_logged_pinhole_and_transform_reproduce_depth_to_points(small_demos, recording):
    """A world point from depth_to_points at pixel (v, u), taken through the *logged* camera
    transform (parent-from-child, mat3x3 stored column-major) and pinhole (RDF), lands on (u, v)."""
    reader = DemoReader(small_demos)
    n = reader.episode_meta(1)["num_frames"]
    for cam, frame in [("front", 0), ("left_shoulder", n - 1), ("wrist", n // 2), ("wrist", n - 1)]:
        entity = f"{viz.CAMERAS}/{cam}"
        R = _latest(recording, entity, "Transform3D:mat3x3", frame).reshape(3, 3).T  # column-major
        t = _latest(recording, entity, "Transform3D:translation", frame)
        K = _latest(recording, entity, "Pinhole:image_from_camera", frame).reshape(3, 3).T
        res = _latest(recording, entity, "Pinhole:resolution", frame)
        f = reader.episode_frames(1, [f"{cam}_depth", f"{cam}_intrinsics", f"{cam}_extrinsics"], frame, frame + 1)
        depth = f[f"{cam}_depth"][0]
        pts = depth_to_points(depth, f[f"{cam}_intrinsics"][0], f[f"{cam}_extrinsics"][0])
        h, w = depth.shape
        assert tuple(res) == (w, h)
        v, u = np.divmod(np.arange(h * w), w)
        p_cam = (pts - t) @ R  # R^T (p - t) for each row
        uvw = p_cam @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        assert np.all(p_cam[:, 2] > 0)  # in front of the camera (+z forward, RDF)
        err = np.abs(uv - np.stack([u, v], 1))
        assert err.max() < 1e-3, (cam, frame, err.max())


def test_task_selection_and_options(small_demos, tmp_path):
    out = tmp_path / "t.rrd"
    s = view_demos(small_demos, save=out, config=ViewConfig(task="slide_block_to_color_target", episode=1,
                                                            images=False, points=False))
    assert s["episode"] == 1 and s["save"] == str(out) and s["bytes"] == out.stat().st_size
    idx = viz.rrd_index(out)
    assert viz.POINTS not in idx and f"{viz.CAMERAS}/front/rgb" not in idx
    assert f"{viz.CAMERAS}/front" in idx and viz.KEYFRAMES not in idx  # poses stay, no keyframes given
    n = DemoReader(small_demos).episode_meta(1)["num_frames"]
    assert idx[viz.GRIPPER]["frames"] == list(range(n))


def test_default_output_path(small_demos, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["view", str(small_demos), "--no-images", "--point-stride", "4"])
    assert res.exit_code == 0, res.output
    expected = f"{small_demos.name}-slide_block_to_color_target-ep0.rrd"
    assert (tmp_path / expected).is_file()
    assert f"rerun {expected}" in res.output
    res = CliRunner().invoke(cli, ["view", str(small_demos), "--no-images"])  # exists: refused
    assert res.exit_code != 0 and "--overwrite" in res.output


@pytest.mark.parametrize("args, message", [
    (["{missing}"], "does not exist"),
    (["{kf}"], "'keyframes' artifact"),
    (["{demos}", "--sample", "0"], "--sample"),
    (["{demos}", "--frame", "0"], "--frame goes with --checkpoint"),
    (["{demos}", "--episode", "2"], "out of range"),
    (["{demos}", "--episode", "-1"], "out of range"),
    (["{demos}", "--task", "stack_blocks"], "not in"),
    (["{demos}", "--task", "no_such_task"], "not in"),
    (["{demos}", "--keyframes", "{demos}"], "expected 'keyframes'"),
    (["{demos}", "--keyframes", "{missing}"], "no artifact"),
    (["{demos}", "--point-stride", "0"], "point stride"),
    (["{demos}", "--save", "{out_dir}/x.txt"], ".rrd"),
    (["{demos}", "--save", "{out_dir}/nodir/x.rrd"], "does not exist"),
])
def test_bad_input_one_line_error_and_no_file(small_demos, keyframes, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    fill = {"demos": str(small_demos), "missing": str(tmp_path / "missing"), "out_dir": str(tmp_path),
            "kf": str(keyframes)}
    argv = ["view", *[a.format(**fill) for a in args]]
    if "--save" not in argv:
        argv += ["--save", str(tmp_path / "out.rrd")]
    res = CliRunner().invoke(cli, argv)
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], res.output
    assert not list(tmp_path.rglob("*.rrd*")), "nothing may be written"


def test_keyframes_of_other_demos_refused(small_demos, keyframes, tmp_path):
    import json
    import shutil

    other = tmp_path / "kf"
    shutil.copytree(keyframes, other)
    from peract_data.storage import content_id, identity_of

    m = json.loads((other / "manifest.json").read_text())
    m["inputs"]["demos"] = "0" * 16
    # keyframes made from other demos: a consistent manifest (its content id hashes its inputs)
    m["content_id"] = content_id(identity_of(m["config"]), m["created_by"].split(" ", 1)[1], m["inputs"])
    (other / "manifest.json").write_text(json.dumps(m))
    res = CliRunner().invoke(cli, ["view", str(small_demos), "--keyframes", str(other), "--save", str(tmp_path / "o.rrd")])
    assert res.exit_code != 0 and "other demos" in res.output
    assert not (tmp_path / "o.rrd").exists()


def test_log_voxels_synthetic_grid(tmp_path):
    bounds, V = (-0.05, -0.5, -0.05, 0.95, 0.5, 0.95), 20
    rng = np.random.default_rng(0)
    idx = np.unique(rng.integers(0, V, (300, 3)), axis=0)
    colors = rng.integers(0, 256, (len(idx), 3)).astype(np.uint8)
    rec = viz.new_recording("test")
    path = tmp_path / "vox.rrd"
    viz.attach_sinks(rec, save=path)
    rec.set_time("frame", sequence=0)
    assert viz.log_voxels(rec, viz.VOXELS, idx, colors, V, bounds) == len(idx)
    rec.set_time("frame", sequence=1)
    viz.log_voxels(rec, viz.VOXELS, flat_index(idx, V), colors, V, bounds)  # flat indices: same boxes
    viz.log_voxel_box(rec, f"{viz.VOXELS}/target", idx[0], V, bounds, label="target")
    with pytest.raises(ValueError):
        viz.log_voxels(rec, viz.VOXELS, np.array([[0, 0, V]]), None, V, bounds)
    rec.disconnect()
    frames, cols = _rows(path, viz.VOXELS)
    assert frames.tolist() == [0, 1]
    for r in range(2):
        centers = np.asarray(cols["Boxes3D:centers"][r])
        assert np.allclose(centers, voxel_center(idx, bounds, V), atol=1e-6)
        assert np.allclose(np.asarray(cols["Boxes3D:half_sizes"][r]), voxel_sizes(bounds, V)[None] / 2, atol=1e-7)
    packed = np.asarray(cols["Boxes3D:colors"][0], np.uint32)  # RGBA packed as 0xRRGGBBAA
    assert np.array_equal(np.stack([packed >> 24, (packed >> 16) & 255, (packed >> 8) & 255], 1), colors)
    _, tcols = _rows(path, f"{viz.VOXELS}/target")
    assert np.allclose(tcols["Boxes3D:centers"][0][0], voxel_center(idx[0], bounds, V), atol=1e-6)


def test_value_colors_and_grpc_url():
    c = viz.value_colors(np.array([0.0, 0.5, 1.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[-1]) == (253, 231, 37)
    assert viz.value_colors(np.ones(4)).shape == (4, 3)
    assert viz.grpc_url("10.0.0.2:9877") == "rerun+http://10.0.0.2:9877/proxy"
    assert viz.grpc_url("myhost") == "rerun+http://myhost:9876/proxy"
    assert viz.grpc_url("rerun+http://h:1/proxy") == "rerun+http://h:1/proxy"


@pytest.fixture(scope="module")
def shards(small_demos, keyframes, tmp_path_factory):
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    out = tmp_path_factory.mktemp("view_vox") / "vox"
    config = VoxelizeConfig(voxel_size=50, patch_size=5, augment_copies=1, language_encoder="hash")
    voxelize_demos(small_demos, keyframes, out, config, progress=False)
    return out


def test_view_sample_voxels_and_target(shards, tmp_path):
    from peract_data.dataset import VoxelShards
    from peract_data.voxels import point_to_voxel_index, unflatten_index

    ds = VoxelShards(shards)
    i = 2
    out = tmp_path / "s.rrd"
    res = CliRunner().invoke(cli, ["view", str(shards), "--sample", str(i), "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert f"rerun {out}" in res.output
    idx = viz.rrd_index(out, timeline="sample")
    for entity in (viz.VOXELS, f"{viz.TARGET}/voxel", f"{viz.TARGET}/pose", f"{viz.TARGET}/discrete"):
        assert idx[entity]["frames"] == [i], entity
    assert idx[viz.GOAL]["static"]
    sp = ds.sparse([i])[0]
    V, bounds = ds.voxel_size, ds.bounds
    cols = {}
    from rerun.chunk import RrdReader
    for c in RrdReader(str(out)).stream().to_chunks():
        if not c.is_static:
            rb = c.to_record_batch()
            for name in rb.schema.names:
                if ":" in name:
                    cols[(c.entity_path.lstrip("/"), name)] = rb.column(name).to_pylist()[0]
    centers = np.asarray(cols[(viz.VOXELS, "Boxes3D:centers")])
    expect = voxel_center(unflatten_index(np.sort(sp.indices), V), bounds, V)
    assert len(centers) == len(sp.indices) and np.allclose(centers, expect, atol=1e-6)
    packed = np.asarray(cols[(viz.VOXELS, "Boxes3D:colors")], np.uint32)
    rgb = np.stack([packed >> 24, (packed >> 16) & 255, (packed >> 8) & 255], 1)
    assert np.array_equal(rgb, sp.rgb[np.argsort(sp.indices)])
    t = ds.columns["translation"][i]
    assert np.allclose(cols[(f"{viz.TARGET}/voxel", "Boxes3D:centers")][0], voxel_center(t, bounds, V), atol=1e-6)
    pose = ds.columns["target_pose"][i]
    assert np.allclose(cols[(f"{viz.TARGET}/pose", "Transform3D:translation")][0], pose[:3], atol=1e-6)
    assert np.allclose(cols[(f"{viz.TARGET}/discrete", "Transform3D:translation")][0], voxel_center(t, bounds, V), atol=1e-6)
    assert np.array_equal(point_to_voxel_index(pose[:3], bounds, V), t)

    aug = view_sample(shards, i, augmented=True, seed=3, save=tmp_path / "a.rrd")
    assert aug["occupied"] > 0 and aug["target_pose"] != pose.tolist()
    entities = set(viz.rrd_index(tmp_path / "a.rrd", timeline="sample"))
    assert {viz.VOXELS, f"{viz.TARGET}/voxel", viz.AUGMENTED_VOXELS, f"{viz.AUGMENTED_TARGET}/voxel"} <= entities, \
        "the augmented copy is logged beside the original"
    assert np.array_equal(point_to_voxel_index(np.asarray(aug["target_pose"][:3]), bounds, V), aug["translation"])


def test_view_sample_bad_input(shards, tmp_path):
    for args, message in [(["--sample", "10000"], "out of range"), (["--episode", "1"], "--sample"),
                          (["--sample", "-1"], "out of range")]:
        res = CliRunner().invoke(cli, ["view", str(shards), *args, "--save", str(tmp_path / "x.rrd")])
        assert res.exit_code != 0 and res.output.startswith("Error: ") and message in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("*.rrd*"))


def test_unreachable_viewer_is_a_one_line_error(small_demos, tmp_path, monkeypatch):
    def fail(rec, **kw):
        raise RuntimeError("gRPC has been unable to connect for 6s, uri: rerun+http://127.0.0.1:1/proxy\nmore")
    monkeypatch.setattr(viz, "attach_sinks", fail)
    res = CliRunner().invoke(cli, ["view", str(small_demos), "--connect", "127.0.0.1:1", "--save", str(tmp_path / "c.rrd")])
    assert res.exit_code != 0
    assert res.output.startswith("Error: could not send the recording to the Rerun viewer at rerun+http://127.0.0.1:1/proxy")
    assert len(res.output.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("*.rrd*"))


# ---------------------------------------------------------------------------------------------
# Model outputs: `peract view --checkpoint`, `peract eval --record`
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_run(small_demos, small_keyframes, tmp_path_factory):
    """A 2-step smoke model on 20^3 hash-language shards: (shards, run)."""
    from stages.train import TrainConfig, train
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    d = tmp_path_factory.mktemp("view_model")
    voxelize_demos(small_demos, small_keyframes, d / "vox", VoxelizeConfig(voxel_size=20, language_encoder="hash"),
                   progress=False)
    train(d / "vox", d / "run", TrainConfig(model="smoke", iterations=2, batch_size=2, checkpoint_every=2),
          progress=False)
    return d / "vox", d / "run"


def _temporal(path, entity):
    """{component: value of the first temporal row} at ``entity``."""
    from rerun.chunk import RrdReader

    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path.lstrip("/") == entity and not c.is_static:
            rb = c.to_record_batch()
            return {n: rb.column(n).to_pylist()[0] for n in rb.schema.names if n not in c.timeline_names}
    raise AssertionError(f"{entity} not in {path}")


def test_view_sample_with_checkpoint_logs_q_map_prediction_and_distributions(tiny_run, tmp_path):
    import torch

    from peract_data.dataset import VoxelShards
    from peract_model.registry import load_policy

    shards, run = tiny_run
    i, k = 1, 300
    out = tmp_path / "q.rrd"
    res = CliRunner().invoke(cli, ["view", str(shards), "--sample", str(i), "--checkpoint", str(run),
                                   "--top-k", str(k), "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert "checkpoint step 2: predicted voxel" in res.output and f"rerun {out}" in res.output
    idx = viz.rrd_index(out, timeline="sample")
    entities = [viz.Q_MAP, f"{viz.PREDICTION}/voxel", f"{viz.PREDICTION}/pose", f"{viz.TARGET}/voxel",
                f"{viz.TARGET}/pose", viz.VOXELS, "q/rotation/x", "q/rotation/y", "q/rotation/z", "q/gripper",
                "q/collide", "q/summary"]
    for entity in entities:
        assert idx[entity]["frames"] == [i], entity
    assert "probability" in idx[viz.Q_MAP]["components"] and "BarChart:values" in idx["q/rotation/x"]["components"]

    # the logged values are the model's: recompute independently
    ds = VoxelShards(shards)
    b = ds.batch([i])
    o = load_policy(run, method="peract").act_continuous(b["voxels"], b["proprio"], b["lang_tokens"], b["lang_mask"],
                                                         bounds=ds.bounds)
    V, bounds = ds.voxel_size, ds.bounds
    p = torch.softmax(o["q_trans"][0].reshape(-1).double(), 0).numpy()
    order = np.argsort(-p, kind="stable")[:k]
    q = _temporal(out, viz.Q_MAP)
    prob = np.asarray(q["probability"])
    assert len(prob) == k and np.allclose(prob, p[order], rtol=1e-5) and np.all(np.diff(prob) <= 0)
    from peract_data.voxels import unflatten_index
    assert np.allclose(np.asarray(q["Boxes3D:centers"]), voxel_center(unflatten_index(order, V), bounds, V), atol=1e-6)
    assert len(q["Boxes3D:colors"]) == k
    t = o["trans_index"][0].numpy()
    assert np.allclose(_temporal(out, f"{viz.PREDICTION}/voxel")["Boxes3D:centers"][0], voxel_center(t, bounds, V),
                       atol=1e-6)
    assert np.allclose(_temporal(out, f"{viz.PREDICTION}/pose")["Transform3D:translation"][0], o["position"][0],
                       atol=1e-6)
    for axis, logits in zip("xyz", o["rot_logits"][0]):
        bars = np.asarray(_temporal(out, f"q/rotation/{axis}")["BarChart:values"][0]["buffer"])
        assert bars.shape == (72,) and np.isclose(bars.sum(), 1, atol=1e-5)
        assert np.allclose(bars, torch.softmax(logits.double(), 0).numpy(), atol=1e-6)
    for name, logits in (("gripper", o["grip_logits"][0]), ("collide", o["collide_logits"][0])):
        bars = np.asarray(_temporal(out, f"q/{name}")["BarChart:values"][0]["buffer"])
        assert np.allclose(bars, torch.softmax(logits.double(), 0).numpy(), atol=1e-6)


def test_view_checkpoint_with_other_data_contract_is_refused(tiny_run, shards, tmp_path):
    """``shards`` (module fixture) are 50^3; the model was trained on 20^3."""
    _, run = tiny_run
    out = tmp_path / "m.rrd"
    res = CliRunner().invoke(cli, ["view", str(shards), "--checkpoint", str(run), "--save", str(out)])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "data contract" in lines[0] and "voxel_size 50 vs 20" in lines[0]
    assert not list(tmp_path.rglob("*.rrd*"))


def test_view_checkpoint_bad_options(tiny_run, small_demos, tmp_path):
    shards, run = tiny_run
    for argv, message in [([str(shards), "--checkpoint", str(tmp_path / "nope")], "no checkpoint at"),
                          ([str(shards), "--checkpoint", str(run), "--top-k", "0"], "--top-k"),
                          ([str(small_demos), "--checkpoint", str(run), "--frame", "10000"], "out of range"),
                          ([str(small_demos), "--checkpoint", str(run), "--sample", "3"], "--frame"),
                          ([str(shards), "--frame", "3"], "use --sample")]:
        res = CliRunner().invoke(cli, ["view", *argv, "--save", str(tmp_path / "x.rrd")])
        assert res.exit_code != 0 and res.output.startswith("Error: ") and message in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
    for argv, message in [(["--checkpoint", str(run), "--workers", "2"], "--workers 1"),
                          (["--run", str(run)], "--checkpoint")]:
        res = CliRunner().invoke(cli, ["eval", *argv, "--episodes", "1", "--episode-length", "1", "--no-progress",
                                       "--out", str(tmp_path / "ev"), "--record", str(tmp_path / "e.rrd")])
        assert res.exit_code != 0 and res.output.startswith("Error: ") and message in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("*.rrd*")) and not (tmp_path / "ev").exists()


def test_eval_record_logs_every_step_of_the_episode(tiny_run, tmp_path):
    import json

    from stages.view import episode_prefix

    _, run = tiny_run
    out = tmp_path / "eval.rrd"
    res = CliRunner().invoke(cli, ["eval", "--checkpoint", str(run), "--split", "test", "--episodes", "1",
                                   "--episode-length", "2", "--out", str(tmp_path / "ev"), "--record", str(out),
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    assert f"rerun {out}" in res.output
    results = json.loads((tmp_path / "ev" / "results.json").read_text())
    ep = results["per_episode"][0]
    assert results["recording"]["path"] == os.path.join("..", "eval.rrd")    # relative to the results folder
    assert results["recording"]["bytes"] == out.stat().st_size
    steps = list(range(ep["steps"]))
    assert 1 <= ep["steps"] <= 2
    p = episode_prefix(ep["task"], ep["episode"])
    idx = viz.rrd_index(out, timeline="step")
    per_step = [f"{p}/{e}" for e in (viz.VOXELS, viz.Q_MAP, f"{viz.PREDICTION}/voxel", f"{viz.PREDICTION}/pose",
                                     "world/actions", "q/rotation/x", "q/rotation/y", "q/rotation/z", "q/gripper",
                                     "q/collide", *[f"{viz.CAMERAS}/{c}/rgb" for c in
                                                    ("front", "left_shoulder", "right_shoulder", "wrist")])]
    for entity in per_step:
        assert idx[entity]["frames"] == steps, entity
    assert sorted(set().union(*(e["frames"] for e in idx.values()))) == steps
    assert viz.rrd_index(out, timeline="eval_step")[f"{p}/{viz.Q_MAP}"]["frames"] == steps
    for entity in ("world", "world/scene_bounds", "goal"):
        assert idx[f"{p}/{entity}"]["static"], entity
    # the executed action is the one in results.json
    for a in ep["actions"]:
        frames, cols = _rows_on(out, f"{p}/{viz.PREDICTION}/pose", "step")
        assert np.allclose(cols["Transform3D:translation"][frames.index(a["step"])][0], a["position"], atol=1e-4)
    frames, cols = _rows_on(out, f"{p}/{viz.EVENTS}", "step")
    texts = [t[0] for t in cols["TextLog:text"]]
    assert texts[0].startswith("step 0: move to")
    verdict = texts[-1]
    assert frames[-1] == ep["steps"] - 1
    assert verdict.startswith("success") if ep["success"] else verdict.startswith(f"failed ({ep['failure_reason']})")
    errors = [a for a in ep["actions"] if a["motion_error"]]
    assert sum("motion failed" in t for t in texts) == len(errors)
    rgb = _temporal(out, f"{p}/{viz.CAMERAS}/front/rgb")
    assert rgb["Image:format"][0]["width"] == 32
    # recording changes nothing
    from stages.evaluate import EvalConfig, evaluate_checkpoint
    plain = evaluate_checkpoint(run, EvalConfig(split="test", episodes=1, episode_length=2), progress=False)
    def timeless(episodes):
        return [{k: v for k, v in e.items() if k != "wall_s"} for e in episodes]

    assert timeless(plain["per_episode"]) == timeless(results["per_episode"]) and "recording" not in plain


def _rows_on(path, entity, timeline):
    """(times on ``timeline``, {component: [values per row]}) of the temporal rows at ``entity``."""
    from rerun.chunk import RrdReader

    times, row_ids, cols = [], [], {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        times += rb.column(timeline).to_pylist()
        row_ids += rb.column("rerun.controls.RowId").to_pylist()  # time-ordered ids: logging order
        for name in rb.schema.names:
            if ":" in name:
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    order = sorted(range(len(times)), key=lambda j: (times[j], row_ids[j]))
    return [times[j] for j in order], {k: [v[j] for j in order] for k, v in cols.items()}


def test_view_checkpoint_on_a_demo_frame(tiny_run, small_demos, tmp_path):
    """The model on one recorded frame, observed as in closed-loop evaluation."""
    from peract_data.demo_store import DemoReader
    from peract_data.sim.cameras import CameraImage
    from stages.evaluate import load_policy
    from stages.view import view_artifact

    _, run = tiny_run
    summary = view_artifact(small_demos, checkpoint=run, frame=3, save=tmp_path / "d.rrd")
    entities = set(viz.rrd_index(tmp_path / "d.rrd"))
    assert {viz.VOXELS, viz.Q_MAP, f"{viz.PREDICTION}/voxel", f"{viz.TARGET}/pose", "q/rotation/x"} <= entities
    # The same observation through the evaluation code gives the same action.
    r = DemoReader(small_demos)
    f = r.episode_frames(0)
    policy = load_policy(run)
    images = {c: CameraImage(f[f"{c}_rgb"][3], f[f"{c}_depth"][3], f[f"{c}_mask"][3], f[f"{c}_intrinsics"][3],
                             f[f"{c}_extrinsics"][3]) for c in r.cameras}
    vox, prop, _ = policy.observe(images, bool(f["gripper_open"][3]), f["finger_positions"][3], summary["step"])
    out = policy.act_on_goal(vox, prop, r.episode_meta(0)["goal"])
    assert summary["prediction"]["translation"] == out["trans_index"][0].tolist()
