"""Closed-loop evaluation: the observe-act loop, validation over checkpoints, results files."""
import json
import os
from dataclasses import asdict

import numpy as np
import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.errors import ArtifactError
from peract_data.parallel import SpawnPool
from stages.evaluate import EvalConfig, episode_seeds, evaluate_test_split, load_policy, run_episode, validate_run
from stages.report import variation_table
from stages.train import TrainConfig, train
from stages.voxelize import VoxelizeConfig, voxelize_demos

TASK = "slide_block_to_color_target"


def timeless(episodes):
    """Episodes without their wall times (the one field that differs between equal runs)."""
    return [{k: v for k, v in e.items() if k != "wall_s"} for e in episodes]


@pytest.fixture(scope="module")
def run(small_demos, small_keyframes, tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    voxelize_demos(small_demos, small_keyframes, d / "vox", VoxelizeConfig(voxel_size=20, language_encoder="hash"))
    train(d / "vox", d / "run", TrainConfig(model="smoke", iterations=4, batch_size=2, checkpoint_every=2),
          progress=False)
    return d / "run"


def test_episode_is_deterministic_and_logged(run):
    policy = load_policy(run / "checkpoints/last")
    cfg = EvalConfig(episode_length=3)
    a = run_episode(policy, TASK, 0, 1_000_123, cfg)
    b = run_episode(policy, TASK, 0, 1_000_123, cfg)
    assert a.actions == b.actions and a.success == b.success
    assert 1 <= a.steps <= 3
    assert a.success or a.failure_reason in ("ik_unreachable", "plan_failed", "max_steps", "collision")
    first = a.actions[0]
    assert {"position", "quaternion", "gripper_open", "ignore_collisions", "q_max", "motion_error"} <= set(first)


class OraclePolicy:
    """Stands in for the network beside the real-network tests above: it replays the task's oracle
    through the agent's action discretisation, to show that the loop executes actions and detects
    success (a policy that acts right must succeed)."""

    def __init__(self, voxel_size):
        from peract_data.actions import ActionSpace
        from peract_data.scene import SCENE_BOUNDS

        self.space = ActionSpace(bounds=SCENE_BOUNDS, voxel_size=voxel_size)
        self.contract = {"image_size": 32, "cameras": [], "scene_bounds": list(SCENE_BOUNDS), "voxel_size": voxel_size}
        self.plan = None

    def observe(self, images, gripper_open, fingers, step):
        return None, None, None

    def act_on_goal(self, voxels, proprio, goal):
        import torch

        from peract_data.actions import continuous, discretize

        wp = self.plan.pop(0)
        a = discretize(wp.position, wp.quaternion, wp.gripper_open, wp.ignore_collisions, self.space)
        pos, quat = continuous(a, self.space)
        return {"position": [pos], "quaternion": [quat], "gripper_open": [a.gripper_open],
                "ignore_collisions": [a.ignore_collisions], "q_trans": torch.zeros(1, 2, 2, 2),
                "trans_index": torch.tensor([a.translation]), "rot_bins": torch.tensor([a.rotation])}


def test_loop_succeeds_with_a_policy_that_acts_right():
    from peract_data.episodes import make_task, variation_for_seed
    from peract_data.sim.world import World

    seed = 1_000_007
    t = make_task(TASK)
    variation, rng = variation_for_seed(type(t), seed)
    w = World()
    t.reset(w, variation, rng)
    w.step(t.settle_steps)
    policy = OraclePolicy(100)
    policy.plan = list(t.oracle(w))  # the oracle reads object poses only: no motion happens here
    w.close()
    res = run_episode(policy, TASK, 0, seed, EvalConfig(episode_length=25))
    assert res.success and 2 <= res.steps <= 4 and res.failure_reason is None  # ends as soon as it succeeds


def test_validate_marks_best_and_skips_done_checkpoints(run):
    cfg = EvalConfig(split="val", episodes=1, episode_length=2)
    scores = validate_run(run, cfg, progress=False)
    assert set(scores) == {"step-0000002", "step-0000004"}
    assert os.readlink(run / "best").startswith("checkpoints/step-")
    first = (run / "eval/val/step-0000002.json").stat().st_mtime_ns
    validate_run(run, cfg, progress=False)
    assert (run / "eval/val/step-0000002.json").stat().st_mtime_ns == first
    res = json.loads((run / "eval/val/step-0000002.json").read_text())
    assert res["per_task"][TASK]["episodes"] == 1 and res["config"]["split"] == "val"
    assert (run / "eval/val/success_vs_step.png").exists()


def test_a_runs_identity_leaves_out_its_seed_and_where_it_ran():
    from stages.report import run_identity
    from stages.train import TrainConfig

    base = asdict(TrainConfig())
    moved = {**base, "seed": 3, "device": "cuda", "log": "tensorboard"}
    assert run_identity({"train_config": moved})["config_id"] == run_identity({"train_config": base})["config_id"]
    other = {**base, "iterations": base["iterations"] + 1}
    assert run_identity({"train_config": other})["config_id"] != run_identity({"train_config": base})["config_id"]


def test_test_split_writes_results_like_lerobot(run, tmp_path):
    out = tmp_path / "results"
    res = evaluate_test_split(run / "checkpoints/last", EvalConfig(split="test", episodes=2, episode_length=2), out)
    saved = json.loads((out / "results.json").read_text())
    assert saved["per_task"][TASK]["episodes"] == 2
    meta = json.loads((run / "checkpoints/last/checkpoint.json").read_text())
    assert saved["run"]["run_id"] == meta["run_id"] and saved["run"]["seed"] == meta["train_config"]["seed"]
    assert saved["run"]["iterations"] == meta["train_config"]["iterations"] and len(saved["run"]["config_id"]) == 12
    assert saved["run"]["model"] == meta["train_config"]["model"]
    seeds = [e["seed"] for e in saved["per_episode"]]
    assert seeds == [2_000_000, 2_000_001], "test episodes draw from the test seed range"
    assert {"seed", "variation", "goal", "success", "steps", "failure_reason", "wall_s"} <= set(saved["per_episode"][0])
    assert "| Method |" in (out / "results.md").read_text()
    assert res["aggregated"]["episodes"] == 2
    # wall times per episode and in total
    walls = [e["wall_s"] for e in saved["per_episode"]]
    assert all(w > 0 for w in walls) and saved["wall_s"] >= sum(walls) * 0.99
    assert saved["aggregated"]["episode_wall_s"] == pytest.approx(sum(walls), abs=0.01)
    assert saved["per_task"][TASK]["mean_wall_s"] == pytest.approx(sum(walls) / 2, abs=0.01)
    # paths relative to the results folder
    assert not os.path.isabs(saved["checkpoint"])
    assert os.path.samefile(out / saved["checkpoint"], run / "checkpoints/last")
    # an existing results folder is refused without overwrite, and kept
    before = (out / "results.json").read_bytes()
    with pytest.raises(ArtifactError, match="already holds results.json; pass --overwrite"):
        evaluate_test_split(run / "checkpoints/last", EvalConfig(split="test", episodes=1, episode_length=1), out)
    assert (out / "results.json").read_bytes() == before
    evaluate_test_split(run / "checkpoints/last", EvalConfig(split="test", episodes=1, episode_length=1), out,
                        overwrite=True)
    assert json.loads((out / "results.json").read_text())["aggregated"]["episodes"] == 1


@pytest.mark.slow
def test_workers_get_the_goal_features_and_give_the_same_episodes(run):
    from stages.evaluate import encode_goals

    ckpt = run / "checkpoints/last"
    jobs = [{"task": TASK, "seed": s} for s in episode_seeds(EvalConfig(split="val", episodes=2))]
    encode_goals(jobs, "hash")
    policy = load_policy(ckpt)
    for j in jobs:
        tokens, mask = policy.language(j["goal"])          # the policy's own encoder
        assert j["goal_features"][0].shape == tuple(tokens.shape)
        np.testing.assert_array_equal(j["goal_features"][0], tokens.numpy())
        np.testing.assert_array_equal(j["goal_features"][1], mask.numpy())
    assert policy._encoder is not None
    handed = load_policy(ckpt)
    handed.language(jobs[0]["goal"], jobs[0]["goal_features"])
    assert handed._encoder is None                          # handed features: no encoder loaded
    from stages.evaluate import evaluate_checkpoint

    one = evaluate_checkpoint(ckpt, EvalConfig(split="val", episodes=2, episode_length=2, workers=1), progress=False)
    two = evaluate_checkpoint(ckpt, EvalConfig(split="val", episodes=2, episode_length=2, workers=2), progress=False)
    assert timeless(one["per_episode"]) == timeless(two["per_episode"]) and len(two["per_episode"]) == 2
    with SpawnPool(2) as pool:                              # kept across calls, as the pipeline does
        no_lang = evaluate_checkpoint(ckpt, EvalConfig(split="val", episodes=2, episode_length=2, workers=2,
                                                       no_language=True), progress=False, executor=pool)
        processes = pool._pool
        pooled = evaluate_checkpoint(ckpt, EvalConfig(split="val", episodes=2, episode_length=2, workers=2),
                                     progress=False, executor=pool)
        assert pool._pool is processes
    assert timeless(pooled["per_episode"]) == timeless(one["per_episode"])  # the worker's no-language policy was replaced
    assert no_lang["config"]["no_language"] and not pooled["config"]["no_language"]


def test_evaluation_draws_the_robot_as_the_training_demos_did(run):
    from peract_data.sim.world import sim_config_of

    contract = load_policy(run / "checkpoints/last").contract
    assert contract["robot_visual_meshes"] == "collision"       # from the demos, through the voxels
    assert sim_config_of(contract).robot_visual_meshes == "collision"
    assert sim_config_of(contract).image_size == contract["image_size"] == 32
    older = {k: v for k, v in contract.items() if k != "robot_visual_meshes"}
    assert sim_config_of(older).robot_visual_meshes == "visual"  # trained before the low-poly robot


def test_no_language_changes_the_inputs(run):
    with_lang, without = load_policy(run / "checkpoints/last"), load_policy(run / "checkpoints/last", no_language=True)
    a, am = with_lang.language("slide the block to red target")
    b, bm = without.language("slide the block to red target")
    assert a.abs().sum() > 0 and b.abs().sum() == 0 and bm.sum() == 1


def test_bad_input(run, tmp_path):
    with pytest.raises(ArtifactError, match="no seeds left"):
        episode_seeds(EvalConfig(split="val", episodes=5, seed=999_999))
    with pytest.raises(ArtifactError, match="unknown tasks"):
        evaluate_test_split(run / "checkpoints/last", EvalConfig(tasks=("fly_to_moon",), episodes=1), tmp_path / "a")
    with pytest.raises(ArtifactError, match="not trained"):
        evaluate_test_split(run / "checkpoints/last", EvalConfig(tasks=("open_drawer",), episodes=1), tmp_path / "b")
    import shutil

    old = tmp_path / "old_ckpt"
    shutil.copytree(run / "checkpoints/last", old)
    meta = json.loads((old / "checkpoint.json").read_text())
    assert meta["data_contract"].pop("rotation_convention") == "euler-xyz-centred"
    (old / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="rotation bins 'euler-xyz-floor'.*retrain"):
        evaluate_test_split(old, EvalConfig(episodes=1), tmp_path / "c")
    assert not (tmp_path / "c").exists()
    r = CliRunner().invoke(cli, ["eval", "--run", str(tmp_path / "missing")])
    assert r.exit_code != 0 and "no run at" in r.output and len(r.output.strip().splitlines()) == 1
    assert np.all(np.array(episode_seeds(EvalConfig(split="test", episodes=3))) >= 2_000_000)


def test_eval_command_refuses_to_replace_results_and_a_misplaced_out(run, tmp_path):
    out = tmp_path / "ev"
    args = ["eval", "--checkpoint", str(run / "checkpoints/last"), "--split", "test", "--episodes", "1",
            "--episode-length", "1", "--out", str(out), "--no-progress", "--device", "cpu"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "1 episode(s) in" in r.output and "on cpu" in r.output
    stamp = (out / "results.json").stat().st_mtime_ns
    r = CliRunner().invoke(cli, args)
    assert r.exit_code != 0 and "already holds results.json; pass --overwrite" in r.output
    assert len(r.output.strip().splitlines()) == 1 and (out / "results.json").stat().st_mtime_ns == stamp
    r = CliRunner().invoke(cli, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert (out / "results.json").stat().st_mtime_ns != stamp
    r = CliRunner().invoke(cli, ["eval", "--run", str(run), "--out", str(tmp_path / "elsewhere"), "--no-progress"])
    assert r.exit_code != 0 and "--out works with --checkpoint" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "elsewhere").exists()


def test_eval_device(run, tmp_path):
    import torch

    policy = load_policy(run / "checkpoints/last", device="cpu")
    assert policy.device.type == "cpu"
    vox, _, _ = policy.observe(*_blank_observation(policy))
    assert vox.device == policy.device
    res = evaluate_checkpoint_on(run, "auto")
    assert res["config"]["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")
    assert "device" not in EvalConfig(device="cuda").identity()      # the same episodes wherever they run
    if not torch.cuda.is_available():
        with pytest.raises(ArtifactError, match="no CUDA device"):
            evaluate_checkpoint_on(run, "cuda")
        r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(run), "--device", "cuda", "--episodes", "1",
                                     "--out", str(tmp_path / "gpu"), "--no-progress"])
        assert r.exit_code != 0 and "no CUDA device" in r.output and not (tmp_path / "gpu").exists()


def _blank_observation(policy):
    from peract_data.sim.cameras import CameraImage

    n = policy.contract["image_size"]
    K = np.array([[n, 0, n / 2], [0, n, n / 2], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[2, 3] = 1.0
    images = {c: CameraImage(np.zeros((n, n, 3), np.uint8), np.full((n, n), 0.5, np.float32),
                             np.zeros((n, n), np.int32), K, T) for c in policy.contract["cameras"]}
    return images, True, np.zeros(2), 0


def evaluate_checkpoint_on(run, device):
    from stages.evaluate import evaluate_checkpoint

    return evaluate_checkpoint(run / "checkpoints/last", EvalConfig(episodes=1, episode_length=1, device=device),
                               progress=False)


def test_validation_figure_has_a_curve_per_task(run):
    import matplotlib.pyplot as plt

    from stages.report import validation_figure

    fig = validation_figure({"step-0000002": 50.0, "step-0000004": 25.0},
                            {"step-0000002": {"open_drawer": 100.0, TASK: 0.0},
                             "step-0000004": {"open_drawer": 50.0, TASK: 0.0}}, best="step-0000002", title="run x")
    ax = fig.axes[0]
    assert ax.get_title() == "run x" and ax.get_xlabel() and ax.get_ylabel() == "success rate (%)"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["open drawer", TASK.replace("_", " "), "mean over tasks"]
    assert [list(line.get_ydata()) for line in ax.get_lines()[:3]] == [[100.0, 50.0], [0.0, 0.0], [50.0, 25.0]]
    plt.close(fig)


def test_info_describes_a_run_a_checkpoint_and_evaluation_folders(run, tmp_path):
    from stages.info import info

    validate_run(run, EvalConfig(split="val", episodes=1, episode_length=2), progress=False)
    evaluate_test_split(run / "best", EvalConfig(split="test", episodes=1, episode_length=1), tmp_path / "ev")
    d = info(run)
    assert d["kind"] == "run" and d["steps_done"] == 4 and d["iterations"] == 4
    assert d["checkpoints"] == ["step-0000002", "step-0000004"] and d["last"]["checkpoint"] == "step-0000004"
    assert d["best"]["checkpoint"] in d["checkpoints"] and "val" in d["best"]["validation"]
    assert d["data_contract"]["tasks"] == [TASK] and d["train_config"]["model"] == "smoke"
    assert "loss.png" in d["files"]
    c = info(run / "checkpoints/step-0000002")
    assert c["kind"] == "checkpoint" and c["step"] == 2 and c["parameters"] > 0 and "loss" in c["metrics"]
    assert c["data_contract"]["voxel_size"] == 20 and c["run"] == str(run.resolve())
    e = info(tmp_path / "ev")
    assert e["kind"] == "evaluation" and e["split"] == "test" and e["episodes"] == 1 and e["wall_s"] > 0
    assert set(e["per_task"]) == {TASK} and len(e["episode_wall_s"]) == 1
    v = info(run / "eval/val")
    assert v["kind"] == "validation" and set(v["scores"]) == {"step-0000002", "step-0000004"}
    for path, needles in ((run, ["training run", "steps done: 4 of 4", "best: step-", "data contract: 20^3"]),
                          (run / "best", ["checkpoint", "step ", "parameters"]),
                          (tmp_path / "ev", ["evaluation results", "mean success", "s in total", TASK]),
                          (run / "eval/val", ["validation results", "<- best"])):
        r = CliRunner().invoke(cli, ["info", str(path)])
        assert r.exit_code == 0, r.output
        for n in needles:
            assert n in r.output, (path, n, r.output)
        r = CliRunner().invoke(cli, ["info", str(path), "--json"])
        assert r.exit_code == 0 and json.loads(r.output)["kind"] in ("run", "checkpoint", "evaluation", "validation")


def test_variation_table_lists_variations_in_numeric_order():
    per_variation = {v: {"success_rate": 50.0, "episodes": 2} for v in ("10", "2", "0")}   # as read back from JSON
    text = variation_table({"per_task": {"push_buttons": {"per_variation": per_variation}}})
    assert text == "- push_buttons: 0: 50 (2), 2: 50 (2), 10: 50 (2)\n"
