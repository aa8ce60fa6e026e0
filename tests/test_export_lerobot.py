"""``peract export --format lerobot``: the dataset is written by LeRobot's writer and loads in LeRobot's
``LeRobotDataset`` (the real library: the optional extra ``[lerobot]``, installed by ``make install``)."""
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.demo_store import DemoReader
from peract_data.keyframes import KeyframeSet, discover_keyframes
from peract_data.lerobot import lerobot_dataset_class
from peract_data.storage import read_manifest
from stages.export import ExportConfig, export_demos

REPO = "peract/test-demos"


@pytest.fixture(scope="module")
def exported(small_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    manifest = export_demos(small_demos, out, ExportConfig(repo_id=REPO))
    return out, manifest


def test_export_loads_in_lerobot_dataset(exported, small_demos, small_keyframes):
    out, manifest = exported
    r = DemoReader(small_demos)
    ds = lerobot_dataset_class()(REPO, root=out, video_backend="pyav")
    assert (ds.num_episodes, ds.num_frames) == (r.num_episodes, r.num_frames) == (manifest["summary"]["episodes"],
                                                                                  manifest["summary"]["frames"])
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "panda"
    assert {f"observation.images.{c}" for c in r.cameras} | {"observation.state", "action", "is_keyframe",
                                                             "keyframe_action"} <= set(info["features"])
    assert info["features"]["observation.images.front"]["dtype"] == "image"
    assert set(ds.meta.tasks.index) == set(r.goals)                 # tasks = the language goals
    assert (out / "meta" / "stats.json").is_file() and list((out / "data").glob("chunk-*/file-*.parquet"))
    assert read_manifest(out)["inputs"] == {"demos": read_manifest(small_demos)["content_id"]}
    kfs = KeyframeSet(small_keyframes)
    n_keyframes = 0
    for e in range(r.num_episodes):
        m = r.episode_meta(e)
        low = r.episode_frames(e)
        kf = discover_keyframes(low["joint_velocities"], low["gripper_open"])
        assert kf == kfs.keyframes(e).tolist()                      # the keyframe stage's heuristic
        n_keyframes += len(kf)
        T = m["num_frames"]
        flags = np.array([bool(ds[m["frame_start"] + t]["is_keyframe"]) for t in range(T)])
        assert np.flatnonzero(flags).tolist() == kf
        for t in (0, kf[0], T - 1):
            x = ds[m["frame_start"] + t]
            assert int(x["episode_index"]) == e and int(x["frame_index"]) == t and x["task"] == m["goal"]
            assert float(x["timestamp"]) == pytest.approx(t / 10)
            np.testing.assert_allclose(x["observation.state"].numpy(),
                                       np.r_[low["joint_positions"][t], low["finger_positions"][t]], atol=1e-6)
            nxt = min(t + 1, T - 1)
            np.testing.assert_allclose(x["action"].numpy(),
                                       np.r_[low["joint_positions"][nxt], low["gripper_open"][nxt]], atol=1e-6)
            k = next((j for j in kf if j > t), kf[-1])
            np.testing.assert_allclose(x["keyframe_action"].numpy(),
                                       np.r_[low["gripper_pose"][k], low["gripper_open"][k], low["ignore_collisions"][k]],
                                       atol=1e-6)
            for c in r.cameras:
                img = x[f"observation.images.{c}"].numpy()             # (3, S, S) in [0, 1]
                np.testing.assert_allclose(img, low[f"{c}_rgb"][t].transpose(2, 0, 1) / 255.0, atol=1e-6)
    assert manifest["summary"]["keyframes"] == n_keyframes
    assert (manifest["config"]["velocity_threshold"], manifest["config"]["refractory_frames"]) == (0.1, 4)  # flat


def test_export_cli_refuses_existing_out_and_bad_camera(exported, small_demos, tmp_path):
    out, _ = exported
    r = CliRunner().invoke(cli, ["export", str(small_demos), "--format", "lerobot", "--out", str(out), "--no-progress"])
    assert r.exit_code != 0 and "already exists" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli, ["export", str(small_demos), "--cameras", "front,overhead", "--out",
                                 str(tmp_path / "x"), "--no-progress"])
    assert r.exit_code != 0 and "unknown camera(s) overhead" in r.output and not (tmp_path / "x").exists()
    r = CliRunner().invoke(cli, ["export", str(small_demos), "--velocity-threshold", "0", "--out", str(tmp_path / "y"),
                                 "--no-progress"])
    assert r.exit_code != 0 and "--velocity-threshold must be" in r.output and not (tmp_path / "y").exists()
    helps = {p.name: p.help for p in cli.commands["export"].params}
    assert helps["velocity_threshold"].endswith("[default: 0.1]")
    assert helps["refractory_frames"].endswith("[default: 4]")


def test_video_export_and_dataset_card(exported, small_demos, tmp_path):
    """--video: one AV1 stream per camera, written by LeRobot's encoder (decoded here with PyAV, the
    library it encodes with), every frame close to the demos' image; both exports carry a dataset
    card naming the features, the tasks and how the data was made."""
    import av

    r = DemoReader(small_demos)
    out = tmp_path / "video"
    res = CliRunner().invoke(cli, ["export", str(small_demos), "--video", "--repo-id", REPO, "--out", str(out),
                                   "--no-progress"])
    assert res.exit_code == 0 and "cameras as video" in res.output, res.output
    assert "Svt[" not in res.output and "moov atom" not in res.output     # the encoder's notes are not shown
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    parquet_bytes = [sum(p.stat().st_size for p in d.glob("data/*/*.parquet")) for d in (out, exported[0])]
    assert parquet_bytes[0] * 5 < parquet_bytes[1]                         # no images in the parquet files
    assert read_manifest(out)["config"]["video_codec"] == "libsvtav1"
    assert "video" not in read_manifest(exported[0])["config"]     # image exports keep their configuration
    for c in r.cameras:
        with av.open(str(next((out / "videos" / f"observation.images.{c}").glob("chunk-*/file-*.mp4")))) as v:
            frames = np.stack([f.to_ndarray(format="rgb24") for f in v.decode(video=0)])
        original = r.frames(names=[f"{c}_rgb"])[f"{c}_rgb"]
        assert frames.shape == original.shape
        assert np.abs(frames.astype(int) - original.astype(int)).mean() < 8     # lossy, as LeRobot's videos are
    for folder in (out, exported[0]):
        card = (folder / "README.md").read_text()
        assert card.startswith("---\n") and "- LeRobot" in card and "task_categories:\n- robotics" in card
        assert "`observation.state` | float32 | [9] |" in card and "`is_keyframe` | bool |" in card
        assert all(f"| {g} |" in card for g in r.goals) and read_manifest(small_demos)["content_id"] in card
        assert "Oracle demonstrations recorded by `peract generate` in PyBullet" in card


LEROBOT_PYTHON = Path(__file__).resolve().parents[1] / ".venv-lerobot" / "bin" / "python"


@pytest.mark.slow
@pytest.mark.skipif(not LEROBOT_PYTHON.exists(), reason="needs LeRobot's own environment (make lerobot-check)")
def test_lerobot_itself_loads_the_video_export_and_trains_act(small_demos, tmp_path):
    """In `lerobot` 0.4.4's own environment (its torch pin, torchvision): LeRobotDataset loads the
    export and lerobot-train trains a small ACT on it (tools/lerobot_check.py)."""
    out = tmp_path / "video"
    export_demos(small_demos, out, ExportConfig(repo_id=REPO, video=True))
    p = subprocess.run([str(LEROBOT_PYTHON), str(LEROBOT_PYTHON.parents[2] / "tools" / "lerobot_check.py"), str(out),
                        "--steps", "2"], capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"LeRobotDataset({REPO!r}, root={str(out)!r}): 2 episodes" in p.stdout and "as video" in p.stdout
    losses = [float(x) for x in re.findall(r"^step \d+: loss (\S+)$", p.stdout, re.M)]
    assert len(losses) == 2 and all(np.isfinite(losses)) and "lerobot 0.4.4" in p.stdout
