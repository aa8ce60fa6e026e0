"""The keyframe stage on real demos: agreement with the oracle, sample pairs, bad input."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError
from peract_data.storage import read_manifest
from peract_data.keyframes import KeyframeConfig, open_keyframes
from stages.keyframe import KIND_AUGMENTED, KIND_KEYFRAME, KeyframeStageConfig, episode_samples, extract_keyframes


@pytest.fixture(scope="module")
def keyframes(small_keyframes):
    return small_keyframes


def test_keyframes_match_oracle_waypoints(small_demos, keyframes):
    kf = open_keyframes(keyframes)
    demos = DemoReader(small_demos)
    assert kf.demos_content_id == read_manifest(small_demos)["content_id"]
    assert kf.match.all()
    for e in range(demos.num_episodes):
        frames = kf.keyframes(e)
        pose = demos.episode_frames(e, ["gripper_pose"])["gripper_pose"]
        wps = demos.waypoint_array(e)
        assert len(frames) == len(wps)
        assert np.all(np.linalg.norm(pose[frames, :3] - wps[:, :3], axis=1) <= 0.01)


def test_samples_chain_keyframes_and_augment_every_n(small_demos, keyframes):
    kf = open_keyframes(keyframes)
    s = kf.samples
    for e in range(kf.num_episodes):
        frames = kf.keyframes(e)
        mine = s["episode"] == e
        key = mine & (s["kind"] == KIND_KEYFRAME)
        assert s["target"][key].tolist() == frames.tolist()
        assert s["frame"][key].tolist() == [0, *frames[:-1].tolist()]
        aug = mine & (s["kind"] == KIND_AUGMENTED)
        assert np.all(s["frame"][aug] % 10 == 0)
        for f, t in zip(s["frame"][aug], s["target"][aug]):
            assert t == frames[frames > f][0], "an augmented frame targets the next keyframe"


def test_episode_samples_without_augmentation():
    pairs = episode_samples(np.array([5, 12, 20]), 21, every_n=0)
    assert pairs == [(0, 5, 0), (5, 12, 0), (12, 20, 0)]


def test_augment_min_gap_drops_frames_just_before_their_keyframe():
    kf = np.array([14, 25, 40])
    every = episode_samples(kf, 41, every_n=5)
    aug = [(f, t) for f, t, kind in every if kind == 1]
    assert aug == [(5, 14), (10, 14), (15, 25), (20, 25), (30, 40), (35, 40)]
    gapped = [(f, t) for f, t, kind in episode_samples(kf, 41, every_n=5, min_gap=5) if kind == 1]
    assert gapped == [(5, 14), (15, 25), (20, 25), (30, 40), (35, 40)]   # 10 is 4 frames before 14
    assert [p for p in every if p[2] == 0] == [p for p in episode_samples(kf, 41, 5, 5) if p[2] == 0]


def test_manifest_records_thresholds_and_input(small_demos, keyframes):
    m = read_manifest(keyframes, kind="keyframes")
    assert m["config"]["velocity_threshold"] == 0.1 and m["config"]["refractory_frames"] == 4
    assert m["inputs"]["demos"] == read_manifest(small_demos)["content_id"]
    t = m["summary"]["tasks"]["slide_block_to_color_target"]
    assert t["match_rate"] == 1.0 and t["paper_avg_keyframes"] == 4.7


def test_heuristic_options_and_recipe_section_reach_the_nested_config(small_demos, tmp_path):
    """--velocity-threshold / --refractory-frames set the nested heuristic over the recipe's nested
    section, field by field; the manifest records the thresholds flat, as before the nesting."""
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"keyframe": {"heuristic": {"refractory_frames": 6}, "every_n": 0}}))
    r = CliRunner().invoke(cli, ["keyframe", str(small_demos), "--recipe", str(recipe), "--velocity-threshold", "0.2",
                                 "--out", str(tmp_path / "kf")])
    assert r.exit_code == 0, r.output
    assert read_manifest(tmp_path / "kf")["config"] == {"velocity_threshold": 0.2, "refractory_frames": 6, "every_n": 0,
                                                        "augment_min_gap": 0, "match_tolerance": 0.01}
    recipe.write_text(json.dumps({"keyframe": {"heuristic": {"stopping_delta": 0.2}}}))
    r = CliRunner().invoke(cli, ["keyframe", str(small_demos), "--recipe", str(recipe), "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and "unknown fields ['stopping_delta']" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_a_stricter_threshold_breaks_agreement(small_demos, tmp_path):
    # With an impossible stop threshold only gripper changes and the last frame remain.
    stricter = KeyframeStageConfig(heuristic=KeyframeConfig(velocity_threshold=1e-9))
    m = extract_keyframes(small_demos, tmp_path / "kf", stricter)
    assert m["summary"]["tasks"]["slide_block_to_color_target"]["match_rate"] < 1.0


def test_bad_input_writes_nothing(small_demos, keyframes, tmp_path):
    with pytest.raises(ArtifactError, match="expected 'demos'"):
        extract_keyframes(keyframes, tmp_path / "x")
    assert not (tmp_path / "x").exists()
    with pytest.raises(ArtifactError):
        extract_keyframes(small_demos, tmp_path / "y", KeyframeStageConfig(heuristic=KeyframeConfig(-1.0)))
    assert not (tmp_path / "y").exists()
    r = CliRunner().invoke(cli, ["keyframe", str(small_demos), "--out", str(keyframes)])
    assert r.exit_code != 0 and "already exists" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli, ["keyframe", str(tmp_path / "missing"), "--out", str(tmp_path / "z")])
    assert r.exit_code != 0 and not (tmp_path / "z").exists()
