"""Storage primitives and the demos store: manifests, atomic folders, zarr codecs, chunk checks,
bit-exact round trips."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import synthetic_recorder as synth
from peract_data.demo_store import ZARR_NAME, DemoReader, DemoWriter, frame_specs, image_array_names, write_demos
from peract_data.demos import CAMERA_NAMES, FRAME_ARRAYS, Waypoint
from peract_data.errors import ArtifactError
from peract_data.storage import (
    MANIFEST_NAME, atomic_artifact, atomic_file, canonical_json, content_id, make_manifest, open_group,
    read_manifest, verify_store, write_atomic, write_json_atomic, write_manifest,
)

SIZE = 16


def episodes(n: int = 5, task: str = "synth_reach", start: int = 0):
    out, seed = [], start
    while len(out) < n:
        try:
            ep = synth.record_demo(task, seed, SIZE)
        except Exception:
            ep = None
        if ep is not None and ep.success:
            out.append(ep)
        seed += 1
    return out


def assert_episode_equal(a, b):
    assert (a.task, a.variation, a.goal, a.seed, a.success) == (b.task, b.variation, b.goal, b.seed, b.success)
    assert len(a.waypoints) == len(b.waypoints)
    for wa, wb in zip(a.waypoints, b.waypoints):
        assert np.array_equal(wa.as_array(), wb.as_array())
    assert set(a.frames) == set(b.frames)
    for k in a.frames:
        x, y = np.asarray(a.frames[k]), np.asarray(b.frames[k])
        assert x.dtype == y.dtype, k
        assert x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), k  # bit for bit


# --- manifests and content ids ----------------------------------------------------------------

def test_content_id_is_canonical_and_sensitive():
    a = content_id({"b": 1, "a": (1, 2)}, "0.1.0", {"x": "abc"})
    assert a == content_id({"a": [1, 2], "b": np.int64(1)}, "0.1.0", {"x": "abc"})
    assert len(a) == 16 and int(a, 16) >= 0
    assert a != content_id({"b": 2, "a": (1, 2)}, "0.1.0", {"x": "abc"})
    assert a != content_id({"b": 1, "a": (1, 2)}, "0.2.0", {"x": "abc"})
    assert a != content_id({"b": 1, "a": (1, 2)}, "0.1.0", {"x": "abd"})
    assert canonical_json({"b": 1, "a": 2}) == '{"a":2,"b":1}'


def test_manifest_fields_and_read_errors(tmp_path):
    m = make_manifest("demos", {"episodes": 3}, schema_version=1, summary={"n": 1})
    assert set(m) == {"kind", "schema_version", "content_id", "created_by", "config", "inputs", "summary"}
    assert m["created_by"].startswith("peract ")
    with pytest.raises(ArtifactError, match="does not exist"):
        read_manifest(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArtifactError, match="not a peract artifact"):
        read_manifest(tmp_path / "empty")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / MANIFEST_NAME).write_text(json.dumps({"kind": "x"}))
    with pytest.raises(ArtifactError, match="not written by peract"):
        read_manifest(tmp_path / "foreign")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / MANIFEST_NAME).write_text("{")
    with pytest.raises(ArtifactError, match="unreadable"):
        read_manifest(tmp_path / "broken")
    (tmp_path / "ok").mkdir()
    write_manifest(tmp_path / "ok", m)
    assert read_manifest(tmp_path / "ok") == json.loads(json.dumps(m))
    with pytest.raises(ArtifactError, match="expected 'voxels'"):
        read_manifest(tmp_path / "ok", kind="voxels")
    (tmp_path / "gone.partial").mkdir()
    with pytest.raises(ArtifactError, match="--resume"):
        read_manifest(tmp_path / "gone")


# --- atomic artifact folders --------------------------------------------------------------------

def _manifest():
    return make_manifest("test", {"a": 1}, schema_version=1)


def test_atomic_artifact_commits_only_when_complete(tmp_path):
    out = tmp_path / "deep" / "out"
    with atomic_artifact(out) as tmp:
        assert tmp.parent == out.parent and tmp.name.startswith("out.tmp-")
        (tmp / "data.txt").write_text("new")
        assert not out.exists()
        write_manifest(tmp, _manifest())
    assert (out / "data.txt").read_text() == "new" and (out / MANIFEST_NAME).is_file()
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]

    # an exception inside leaves no out and no temporary folder
    out2 = tmp_path / "out2"
    with pytest.raises(RuntimeError):
        with atomic_artifact(out2) as tmp:
            (tmp / "x").write_text("x")
            raise RuntimeError("boom")
    assert not out2.exists() and not list(tmp_path.glob("out2.tmp-*"))

    # no manifest -> not committed
    with pytest.raises(ArtifactError, match="manifest"):
        with atomic_artifact(tmp_path / "out3") as tmp:
            (tmp / "x").write_text("x")
    assert not (tmp_path / "out3").exists()


def test_atomic_file_replaces_only_when_the_block_succeeds(tmp_path):
    path = tmp_path / "plot.png"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp.name.startswith(f".plot.png.tmp-{os.getpid()}-")
            tmp.write_bytes(b"half")
            raise RuntimeError("the writer failed")
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    with atomic_file(path) as a, atomic_file(path) as b:
        assert a != b                                # two writers of one file never share a temporary
        a.write_bytes(b"new")
        b.write_bytes(b"other")                      # replaced first (inner block), then a's
    assert path.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    write_atomic(tmp_path / "results.md", "# täble\n")
    assert (tmp_path / "results.md").read_text(encoding="utf-8") == "# täble\n"
    write_json_atomic(tmp_path / "r.json", {"b": 1, "a": [1.5]})
    assert (tmp_path / "r.json").read_text() == json.dumps({"a": [1.5], "b": 1}, indent=2) + "\n"


def test_atomic_artifact_refuses_and_overwrites_at_the_end(tmp_path):
    out = tmp_path / "out"
    with atomic_artifact(out) as tmp:
        (tmp / "v").write_text("1")
        write_manifest(tmp, _manifest())
    with pytest.raises(ArtifactError, match="already exists.*--overwrite"):
        with atomic_artifact(out):
            pass
    with pytest.raises(RuntimeError):
        with atomic_artifact(out, overwrite=True) as tmp:
            (tmp / "v").write_text("2")
            raise RuntimeError("killed")
    assert (out / "v").read_text() == "1"  # the old artifact survives a failed overwrite
    with atomic_artifact(out, overwrite=True) as tmp:
        (tmp / "v").write_text("2")
        assert (out / "v").read_text() == "1"  # still there while the new one is written
        write_manifest(tmp, _manifest())
    assert (out / "v").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_unwritable_output(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ArtifactError, match="not a folder"):
        with atomic_artifact(tmp_path / "file" / "out"):
            pass


# --- zarr helpers and chunk checks ---------------------------------------------------------------

def test_every_array_has_blosc_zstd_and_crc32c(tmp_path):
    write_demos(tmp_path / "d", episodes(2), image_size=SIZE)
    g = open_group(tmp_path / "d" / ZARR_NAME)
    names = [n for n, node in g.members(max_depth=None) if hasattr(node, "dtype")]
    assert len(names) == len(frame_specs(SIZE)) + 8
    images = set(image_array_names())
    for n in names:
        meta = g[n].metadata.to_dict()
        text = json.dumps(meta)
        assert '"crc32c"' in text and '"zstd"' in text and '"clevel": 3' in text, n
        if n.startswith("data/") and n[5:] in images:
            assert meta["codecs"][0]["name"] == "sharding_indexed"
            assert meta["codecs"][0]["configuration"]["chunk_shape"][0] == 1  # one frame per chunk


def test_round_trip_bit_for_bit(tmp_path):
    eps = episodes(6) + episodes(3, task="synth_push")
    # make sure a constant (fill-value) frame block is written too
    eps[0].frames["gripper_open"][:] = 0
    eps[0].frames["front_rgb"][:] = 0
    manifest = write_demos(tmp_path / "d", eps, image_size=SIZE)
    assert manifest["summary"]["episodes"] == 9
    r = DemoReader(tmp_path / "d")
    assert r.num_episodes == 9 and r.num_frames == sum(e.num_frames for e in eps)
    assert r.tasks == ("synth_reach", "synth_push") and r.cameras == CAMERA_NAMES and r.image_size == SIZE
    for i, ep in enumerate(eps):
        assert_episode_equal(r.episode(i), ep)
        m = r.episode_meta(i)
        assert (m["task"], m["seed"], m["num_frames"]) == (ep.task, ep.seed, ep.num_frames)
    np.testing.assert_array_equal(r.episode_ends, np.cumsum([e.num_frames for e in eps]))
    # some arrays only, and a window inside an episode
    low = r.episode_frames(3, names=list(FRAME_ARRAYS))
    assert set(low) == set(FRAME_ARRAYS)
    np.testing.assert_array_equal(low["joint_positions"], eps[3].frames["joint_positions"])
    win = r.episode_frames(3, names=["wrist_depth"], start=1, stop=3)
    np.testing.assert_array_equal(win["wrist_depth"], eps[3].frames["wrist_depth"][1:3])
    # batched reads by global index, any order with repeats
    idx = np.array([7, 0, 7, r.num_frames - 1, 3])
    batch = r.read_frames(idx, names=["front_rgb", "timestep"])
    allf = r.frames(names=["front_rgb", "timestep"])
    np.testing.assert_array_equal(batch["front_rgb"], allf["front_rgb"][idx])
    np.testing.assert_array_equal(r.low_dim()["gripper_pose"], np.concatenate([e.frames["gripper_pose"] for e in eps]))
    e, k = r.episode_of_frame(int(r.episode_ends[2]))
    assert (e, k) == (3, 0)
    with pytest.raises(ArtifactError, match="unknown array"):
        r.episode_frames(0, names=["nope"])


def test_writer_crosses_shards_and_streams(tmp_path):
    eps = episodes(4)
    path = tmp_path / "s.zarr"
    with DemoWriter(path, SIZE, shard_frames=4) as w:  # episodes of 3..9 frames straddle shards
        for ep in eps:
            w.begin_episode(task=ep.task, variation=ep.variation, goal=ep.goal, seed=ep.seed, waypoints=ep.waypoints)
            for s in range(0, ep.num_frames, 2):
                w.add_frames({k: v[s:s + 2] for k, v in ep.frames.items()})
            w.end_episode()
    r = DemoReader(path)
    for i, ep in enumerate(eps):
        assert_episode_equal(r.episode(i), ep)
    assert verify_store(path)["files"] >= r.num_frames // 4


def test_writer_rejects_bad_frames(tmp_path):
    ep = episodes(1)[0]
    w = DemoWriter(tmp_path / "w.zarr", SIZE)
    w.begin_episode(task="t", variation=0, goal="g", seed=0, waypoints=[])
    bad = dict(ep.frames)
    del bad["front_rgb"]
    with pytest.raises(ArtifactError, match="missing front_rgb"):
        w.add_frames(bad)
    with pytest.raises(ArtifactError, match="unexpected extra"):
        w.add_frames(dict(ep.frames, extra=ep.frames["timestep"]))
    with pytest.raises(ArtifactError, match="shape"):
        w.add_frames(dict(ep.frames, wrist_rgb=ep.frames["wrist_rgb"][:, :8]))
    bad = dict(ep.frames, joint_positions=ep.frames["joint_positions"].astype(np.complex64))
    with pytest.raises(ArtifactError, match="dtype complex64, expected float64"):
        w.add_frames(bad)
    bad = dict(ep.frames, gripper_open=ep.frames["gripper_open"].astype(bool))  # lossless cast is fine
    w.add_frames(bad)
    w.end_episode()
    w.close()
    with pytest.raises(ArtifactError, match="already exists"):
        DemoWriter(tmp_path / "w.zarr", SIZE)


def _shard_files(store: Path, name: str) -> list[Path]:
    return sorted(p for p in (store / "data" / name / "c").rglob("*") if p.is_file())


@pytest.fixture()
def store(tmp_path):
    write_demos(tmp_path / "d", episodes(20), image_size=SIZE)  # > 64 frames: several shard files
    return tmp_path / "d" / ZARR_NAME


def test_deleted_chunk_file_is_detected(store):
    assert len(_shard_files(store, "front_rgb")) >= 2
    verify_store(store)
    victim = _shard_files(store, "left_shoulder_depth")[1]
    victim.unlink()
    with pytest.raises(ArtifactError, match=r"data/left_shoulder_depth: shard \(1, 0, 0\) is missing"):
        verify_store(store)
    with pytest.raises(ArtifactError, match="left_shoulder_depth"):
        DemoReader(store.parent)
    DemoReader(store.parent, verify=False)  # explicitly unchecked reads still open


def test_deleted_low_dim_chunk_is_detected(store):
    victim = _shard_files(store, "joint_positions")[0]
    victim.unlink()
    with pytest.raises(ArtifactError, match=r"data/joint_positions: chunk \(0, 0\) is missing"):
        verify_store(store)


def test_truncated_shard_is_detected(store):
    victim = _shard_files(store, "wrist_rgb")[0]
    data = victim.read_bytes()
    victim.write_bytes(data[:-100])
    with pytest.raises(ArtifactError, match="wrist_rgb.*(corrupt index|truncated)"):
        verify_store(store)


def test_missing_inner_chunk_is_detected(store):
    """Mark one inner chunk of a shard as absent in its (crc-protected) index."""
    import google_crc32c

    victim = _shard_files(store, "front_mask")[0]
    data = bytearray(victim.read_bytes())
    n = 64
    index = np.frombuffer(bytes(data[-(16 * n + 4):-4]), "<u8").reshape(n, 2).copy()
    index[5] = 2**64 - 1
    body = index.tobytes()
    data[-(16 * n + 4):] = body + google_crc32c.value(body).to_bytes(4, "little")
    victim.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"front_mask: chunk \(5, 0, 0\) is missing"):
        verify_store(store)


def test_bit_flip_is_detected_by_crc(store):
    victim = _shard_files(store, "right_shoulder_rgb")[0]
    data = bytearray(victim.read_bytes())
    data[40] ^= 0x10  # inside the first inner chunk's compressed bytes
    victim.write_bytes(bytes(data))
    verify_store(store)  # presence check passes: the file and the index are intact
    with pytest.raises(ArtifactError, match="right_shoulder_rgb.*corrupt"):
        verify_store(store, deep=True)
    with pytest.raises(Exception):
        DemoReader(store.parent).frames(0, 1, names=["right_shoulder_rgb"])


def test_waypoints_round_trip(tmp_path):
    ep = episodes(1)[0]
    ep.waypoints = [Waypoint(np.array([0.1, 0.2, 0.3]), np.array([0, 0, 0, 1.0]), True, False),
                    Waypoint(np.array([0.4, 0.5, 0.6]), np.array([0, 1.0, 0, 0]), False, True)]
    write_demos(tmp_path / "d", [ep], image_size=SIZE)
    r = DemoReader(tmp_path / "d")
    got = r.waypoints(0)
    assert [w.gripper_open for w in got] == [True, False] and [w.ignore_collisions for w in got] == [False, True]
    np.testing.assert_array_equal(r.waypoint_array(0), np.stack([w.as_array() for w in ep.waypoints]))
    assert os.path.isfile(tmp_path / "d" / MANIFEST_NAME)


def test_batched_reads_across_shards_and_chunks(store):
    r = DemoReader(store.parent)
    assert r.num_frames > 64
    idx = np.random.default_rng(0).integers(0, r.num_frames, 50)
    idx[:3] = [r.num_frames - 1, 0, 63]
    names = ["front_rgb", "wrist_depth", "joint_positions", "gripper_open", "front_extrinsics"]
    batch = r.read_frames(idx, names)
    full = r.frames(names=names)
    for n in names:
        assert batch[n].dtype == full[n].dtype
        np.testing.assert_array_equal(batch[n], full[n][idx])
    assert r.read_frames([], ["front_rgb"])["front_rgb"].shape == (0, SIZE, SIZE, 3)
    with pytest.raises(IndexError):
        r.read_frames([r.num_frames])
