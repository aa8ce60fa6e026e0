"""The paper's baselines (Image-BC CNN / ViT, C2F-ARM-BC): the frames artifact, each method trained,
resumed bit for bit and evaluated through the same loop as PerAct, and the paper-ordered table."""
import hashlib
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from peract_cli.main import cli
from peract_data.errors import ArtifactError
from peract_model.registry import load_policy
from stages.evaluate import EvalConfig, evaluate_checkpoint, evaluate_test_split
from stages.report import paper_table
from stages.frames import FramesConfig, extract_frames
from stages.train import TrainConfig, read_metrics, train

BASELINES = ("image_bc_cnn", "image_bc_vit", "c2farm_bc")
TASK = "slide_block_to_color_target"


@pytest.fixture(scope="module")
def frames(small_demos, small_keyframes, tmp_path_factory):
    out = tmp_path_factory.mktemp("baselines") / "frames"
    extract_frames(small_demos, small_keyframes, out, FramesConfig(language_encoder="hash"))
    return out


def _digest(ckpt):
    w = load_file(str(ckpt / "model.safetensors"))
    h = hashlib.sha256()
    for k in sorted(w):
        h.update(k.encode())
        h.update(w[k].numpy().tobytes())
    return h.hexdigest()


def _config(method, iterations):
    return TrainConfig(method=method, model="smoke", iterations=iterations, batch_size=2, checkpoint_every=2,
                       bf16=False)


LR = {"optimizer": {"lr": 1e-3}}


@pytest.mark.parametrize("method", BASELINES)
def test_baseline_trains_resumes_bit_for_bit_and_is_evaluated(frames, tmp_path, method):
    torch.set_num_threads(1)
    train(frames, tmp_path / "straight", _config(method, 4), method_overrides=LR, progress=False)
    train(frames, tmp_path / "resumed", _config(method, 2), method_overrides=LR, progress=False)
    train(frames, tmp_path / "resumed", _config(method, 4), method_overrides=LR, resume=True, progress=False)
    a, b = (tmp_path / name / "checkpoints/step-0000004" for name in ("straight", "resumed"))
    assert _digest(a) == _digest(b)
    la = [r["loss"] for r in read_metrics(tmp_path / "straight/metrics.jsonl")]
    assert la == [r["loss"] for r in read_metrics(tmp_path / "resumed/metrics.jsonl")] and len(la) == 4
    assert all(np.isfinite(la))
    meta = json.loads((a / "checkpoint.json").read_text())
    assert meta["train_config"]["method"] == method and meta["data_contract"]["tasks"] == [TASK]

    with pytest.raises(ArtifactError, match="--record logs PerAct's"):
        evaluate_checkpoint(a, EvalConfig(split="test", episodes=1), recording=object())
    with pytest.raises(ArtifactError, match="not a peract one"):
        load_policy(a, method="peract")
    res = evaluate_test_split(a, EvalConfig(split="test", episodes=1, episode_length=2), tmp_path / "eval")
    assert res["method"] == method and res["per_task"][TASK]["episodes"] == 1
    episode = res["per_episode"][0]
    assert episode["success"] or episode["failure_reason"] in ("ik_unreachable", "plan_failed", "max_steps", "collision")
    step = episode["actions"][0]
    assert len(step["position"]) == 3 and abs(np.linalg.norm(step["quaternion"]) - 1) < 1e-3
    title = {"image_bc_cnn": "Image-BC (CNN)", "image_bc_vit": "Image-BC (ViT)", "c2farm_bc": "C2F-ARM-BC"}[method]
    assert f"| {title} |" in (tmp_path / "eval/results.md").read_text()


def test_frames_artifact_holds_the_keyframe_samples_and_their_images(frames, small_keyframes):
    from peract_data.frames import FrameSamples, frames_contract
    from peract_data.keyframes import open_keyframes

    fs = FrameSamples(frames)
    kf = open_keyframes(small_keyframes)
    assert len(fs) == len(kf.samples["episode"])
    np.testing.assert_array_equal(fs.columns["frame"], kf.samples["frame"])
    b = fs.batch([0, 1, 1], cameras=["front"])
    assert b["front_rgb"].shape == (3, 32, 32, 3) and b["front_depth"].shape == (3, 32, 32)
    assert "wrist_rgb" not in b and b["lang_tokens"].shape[0] == 3
    assert np.all(b["target_pose"][:, 6].numpy() >= 0)                    # canonical quaternions
    contract = frames_contract(fs)
    assert contract["cameras"] == ["front", "left_shoulder", "right_shoulder", "wrist"]
    assert contract["image_size"] == 32 and "voxel_size" not in contract


def test_wrong_inputs_are_refused_with_the_fix(frames, small_demos, small_keyframes, tmp_path):
    with pytest.raises(ArtifactError, match="--method peract trains on a voxels artifact .*is a frames artifact"):
        train(frames, tmp_path / "a", TrainConfig(model="smoke", iterations=1), progress=False)
    with pytest.raises(ArtifactError, match="--method must be one of"):
        train(frames, tmp_path / "b", TrainConfig(method="bc_z", model="smoke", iterations=1), progress=False)
    side = tmp_path / "side"
    extract_frames(small_demos, small_keyframes, side, FramesConfig(cameras=("wrist",), language_encoder="hash"))
    with pytest.raises(ArtifactError, match="rerun peract frames with --cameras front"):
        train(side, tmp_path / "c", _config("image_bc_cnn", 1), progress=False)
    with pytest.raises(ArtifactError, match="--cameras nose"):
        extract_frames(small_demos, small_keyframes, tmp_path / "d", FramesConfig(cameras=("nose",)))
    assert not (tmp_path / "c" / "checkpoints").exists() and not (tmp_path / "d").exists()


def test_image_bc_targets_decode_back_to_the_pose():
    from peract_data.scene import SCENE_BOUNDS
    from peract_model.image_bc.modeling import action_targets, decode_action

    # a top-down grasp with w slightly negative, one with w slightly positive: one target quaternion
    poses = torch.tensor([[0.4, 0.1, 0.2, 0.98, 0.2, 0.0, -1e-7], [0.3, -0.2, 0.5, -0.98, -0.2, 0.0, 1e-7]],
                         dtype=torch.float64)
    t = action_targets(poses, torch.tensor([1, 0]), torch.tensor([0, 1]), SCENE_BOUNDS)
    assert t.shape == (2, 9) and torch.allclose(t[0, 3:7], t[1, 3:7], atol=1e-6) and t[0, 3] > 0
    out = decode_action(t, SCENE_BOUNDS)
    np.testing.assert_allclose(out["position"], poses[:, :3].numpy(), atol=1e-6)
    dots = np.abs((out["quaternion"] * (poses[:, 3:] / poses[:, 3:].norm(dim=-1, keepdim=True)).numpy()).sum(-1))
    np.testing.assert_allclose(dots, 1, atol=1e-6)
    assert out["gripper_open"].tolist() == [1, 0] and out["ignore_collisions"].tolist() == [0, 1]


def test_c2farm_levels_zoom_in_on_the_target(frames):
    from peract_data.frames import FrameSamples
    from peract_data.voxels import voxel_center
    from peract_model.registry import get_method

    m = get_method("c2farm_bc")
    fs = FrameSamples(frames)
    cfg = m.model_config("paper", m.contract(fs))          # the paper's 32^3 levels and 0.15 m cube
    b = m.batch(fs, np.array([0, 3]), cfg, None, np.random.default_rng(0))
    assert [tuple(g.shape) for g in b["grids"]] == [(2, 10, 32, 32, 32)] * 2
    assert float(b["grids"][1][:, 6].sum()) > 0                           # points inside the crop
    pose = fs.columns["target_pose"][[0, 3], :3]
    centre = voxel_center(b["trans_index0"].numpy(), fs.bounds, 32)
    assert np.all(np.abs(pose - centre) <= 1 / 64 + 1e-9)                 # within half a coarse voxel
    fine = voxel_center(b["trans_index1"].numpy(), np.concatenate([centre - 0.075, centre + 0.075], -1)[0], 32)
    assert np.abs(pose[0] - fine[0]).max() <= 0.15 / 64 + 1e-9            # 0.47 cm cells


def test_paper_table_orders_the_methods_as_table_1():
    def res(method, no_language=False, rate=10.0):
        return {"method": method, "config": {"no_language": no_language},
                "per_task": {TASK: {"success_rate": rate}}, "aggregated": {"mean_success_rate": rate}}

    table = paper_table([res("peract"), res("c2farm_bc"), res("peract", True), res("image_bc_vit"), res("image_bc_cnn")])
    rows = [line.split("|")[1].strip() for line in table.splitlines()[2:]]
    assert rows == ["Image-BC (CNN)", "Image-BC (ViT)", "C2F-ARM-BC", "PerAct w/o Lang", "PerAct (peract)"]


def test_table_1_columns_follow_the_paper_and_the_distance_row_is_peract_minus_the_paper():
    def res(method, rates, no_language=False):
        return {"method": method, "config": {"no_language": no_language},
                "per_task": {t: {"success_rate": r} for t, r in rates.items()},
                "aggregated": {"mean_success_rate": sum(rates.values()) / len(rates)}}

    ours = {"push_buttons": 60.0, "open_drawer": 80.0, "my_task": 10.0}       # paper: 56 and 68; my_task unknown
    table = paper_table([res("peract", ours), res("image_bc_cnn", dict.fromkeys(ours, 0.0))], paper=True)
    lines = table.splitlines()
    assert lines[0] == "| Method | open drawer | push buttons | my task | mean |"
    assert lines[-2] == "| paper, 10 demos | 68 | 56 | - | 62.0 |"
    assert lines[-1] == "| PerAct (peract) − paper | +12 | +4 | - | +8.0 |"     # PerAct's row, not the first


def test_table_1_gives_each_training_seed_a_row_and_measures_the_distance_from_their_mean():
    def res(method, rate, seed, no_language=False):
        return {"method": method, "config": {"no_language": no_language}, "run": {"run_id": f"r{seed}", "seed": seed},
                "per_task": {"open_drawer": {"success_rate": rate}}, "aggregated": {"mean_success_rate": rate}}

    table = paper_table([res("peract", 80.0, 1), res("peract", 0.0, 0, True), res("peract", 60.0, 0)], paper=True)
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in table.splitlines()[2:]]
    assert rows == [["PerAct w/o Lang", "0", "0.0"], ["PerAct (peract), seed 0", "60", "60.0"],
                    ["PerAct (peract), seed 1", "80", "80.0"], ["PerAct (peract), mean of 2 seeds", "70", "70.0"],
                    ["paper, 10 demos", "68", "68.0"], ["PerAct (peract), mean of 2 seeds − paper", "+2", "+2.0"]]

    # another configuration of the same method is not averaged in: its rows say its steps
    longer = res("peract", 40.0, 0)
    longer["run"].update(iterations=8000, config_id="b")
    shorter = [res("peract", 80.0, 1), res("peract", 60.0, 0)]
    for r in shorter:
        r["run"].update(iterations=5000, config_id="a")
    rows = [line.split("|")[1].strip() for line in paper_table([longer, *shorter]).splitlines()[2:]]
    assert rows == ["PerAct (peract), 5000 steps, seed 0", "PerAct (peract), 5000 steps, seed 1",
                    "PerAct (peract), 5000 steps, mean of 2 seeds", "PerAct (peract), 8000 steps"]

    # two model presets at the same steps: their rows say the preset
    paper_cpu = res("peract", 20.0, 0)
    paper_cpu["run"].update(iterations=5000, config_id="c", model="paper_cpu")
    for r in shorter:
        r["run"]["model"] = "cpu"
    rows = [line.split("|")[1].strip() for line in paper_table([paper_cpu, *shorter]).splitlines()[2:]]
    assert rows == ["PerAct (peract) `cpu`, seed 0", "PerAct (peract) `cpu`, seed 1",
                    "PerAct (peract) `cpu`, mean of 2 seeds", "PerAct (peract) `paper_cpu`"]


def test_cli_frames_and_train_with_a_method(small_demos, small_keyframes, tmp_path):
    r = CliRunner().invoke(cli, ["frames", str(small_demos), str(small_keyframes), "--out", str(tmp_path / "fr"),
                                 "--recipe", "smoke", "--cameras", "front"])
    assert r.exit_code == 0, r.output
    assert "cameras front" in r.output
    r = CliRunner().invoke(cli, ["train", str(tmp_path / "fr"), "--out", str(tmp_path / "run"), "--recipe", "smoke",
                                 "--method", "image_bc_vit", "--iterations", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "position error" in r.output
    assert json.loads((tmp_path / "run/checkpoints/last/checkpoint.json").read_text())["train_config"]["method"] \
        == "image_bc_vit"


@pytest.mark.slow
def test_pipeline_trains_a_baseline_beside_peract(tmp_path):
    out = tmp_path / "pipe"
    r = CliRunner().invoke(cli, ["pipeline", "--recipe", "smoke", "--out", str(out), "--method", "image_bc_cnn",
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "Image-BC (CNN)" in r.output and "Image-BC (CNN) w/o Lang" in r.output
    run = out / "run-image_bc_cnn"
    res = json.loads((run / "eval/test/results.json").read_text())
    assert res["method"] == "image_bc_cnn" and res["per_task"][TASK]["episodes"] == 2
    assert (out / "frames/manifest.json").exists() and not (out / "voxels").exists() and not (out / "run").exists()
    from tools.table1 import find_test_results

    assert [x["method"] for x in find_test_results([str(out)])] == ["image_bc_cnn", "image_bc_cnn"]

    # PerAct's run in the same folder leaves the baseline's stages done: a rerun of it evaluates nothing
    r = CliRunner().invoke(cli, ["pipeline", "--recipe", "smoke", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    stamp = (run / "eval/test/results.json").stat().st_mtime_ns
    r = CliRunner().invoke(cli, ["pipeline", "--recipe", "smoke", "--out", str(out), "--method", "image_bc_cnn",
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    assert (run / "eval/test/results.json").stat().st_mtime_ns == stamp
