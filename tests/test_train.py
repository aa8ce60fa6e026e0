"""Training: checkpoints, exact resume, contract checks, NaN stop, DDP replicas."""
import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from peract_cli.main import cli
from peract_data.errors import ArtifactError
from peract_data.dataset import check_contract
from peract_model.checkpoint import read_checkpoint_meta
from peract_model.optim import Optimizer
from peract_model.registry import load_model, load_policy
from stages.train import TrainConfig, read_metrics, train
from stages.voxelize import VoxelizeConfig, voxelize_demos

SMOKE = dict(model="smoke", batch_size=2, checkpoint_every=4)
WSD = Optimizer(lr=1e-3, lr_schedule="wsd")
WSD_OVERRIDES = {"optimizer": {"lr": 1e-3, "lr_schedule": "wsd"}}


@pytest.fixture(scope="module")
def shards(small_demos, small_keyframes, tmp_path_factory):
    d = tmp_path_factory.mktemp("train")
    voxelize_demos(small_demos, small_keyframes, d / "vox", VoxelizeConfig(voxel_size=20, language_encoder="hash"))
    return d / "vox"


def _weights_digest(path):
    w = load_file(str(path / "model.safetensors"))
    h = hashlib.sha256()
    for k in sorted(w):
        h.update(k.encode())
        h.update(w[k].numpy().tobytes())
    return h.hexdigest()


def test_resume_continues_bit_for_bit(shards, tmp_path):
    torch.set_num_threads(1)
    train(shards, tmp_path / "straight", TrainConfig(iterations=8, **SMOKE), progress=False)
    train(shards, tmp_path / "resumed", TrainConfig(iterations=4, **SMOKE), progress=False)
    train(shards, tmp_path / "resumed", TrainConfig(iterations=8, **SMOKE), resume=True, progress=False)
    a = tmp_path / "straight/checkpoints/step-0000008"
    b = tmp_path / "resumed/checkpoints/step-0000008"
    assert _weights_digest(a) == _weights_digest(b)
    ma = [r["loss"] for r in read_metrics(tmp_path / "straight/metrics.jsonl")]
    mb = [r["loss"] for r in read_metrics(tmp_path / "resumed/metrics.jsonl")]
    assert ma == mb and len(ma) == 8
    # A different seed really trains differently (the check above could not pass by accident).
    train(shards, tmp_path / "other", TrainConfig(iterations=8, seed=1, **SMOKE), progress=False)
    assert _weights_digest(tmp_path / "other/checkpoints/step-0000008") != _weights_digest(a)


def test_checkpoint_layout_and_contract(shards, tmp_path):
    train(shards, tmp_path / "run", TrainConfig(iterations=5, **SMOKE), progress=False)
    ckpts = tmp_path / "run/checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["last", "step-0000004", "step-0000005"]
    assert os.readlink(ckpts / "last") == "step-0000005"
    meta = read_checkpoint_meta(tmp_path / "run")
    contract = meta["data_contract"]
    assert contract["voxel_size"] == 20 and contract["rotation_bins"] == 72
    assert contract["tasks"] == ["slide_block_to_color_target"] and contract["language_encoder"].startswith("hash")
    assert len(contract["cameras"]) == 4
    model, _ = load_model(tmp_path / "run")
    assert model.cfg.voxel_size == 20
    assert (tmp_path / "run/loss.png").stat().st_size > 1000
    rows = read_metrics(tmp_path / "run/metrics.jsonl")
    assert {"loss_trans", "loss_rot", "loss_grip", "loss_collide", "acc_trans_1vox", "step_time", "data_time"} <= set(rows[0])


def test_contract_mismatch_names_the_fields():
    base = {"voxel_size": 100, "scene_bounds": [0, 0, 0, 1, 1, 1], "cameras": ["front"], "tasks": ["a", "b"],
            "language_encoder": "minilm", "language_dim": 384, "rotation_bins": 72}
    check_contract(base, {**base, "tasks": ["a"]}, "eval")  # a subset of the trained tasks is fine
    with pytest.raises(ArtifactError, match="voxel_size.*language_encoder|language_encoder.*voxel_size") as e:
        check_contract(base, {**base, "voxel_size": 50, "language_encoder": "clip"}, "shards")
    assert "tasks" not in str(e.value)
    with pytest.raises(ArtifactError, match=r"tasks \['c'\] not trained"):
        check_contract(base, {**base, "tasks": ["a", "c"]}, "eval")


def test_bad_input_is_refused(shards, tmp_path):
    with pytest.raises(ArtifactError, match="expects 40\\^3 voxels"):
        train(shards, tmp_path / "x", TrainConfig(model="cpu", iterations=1), progress=False)
    assert not (tmp_path / "x" / "checkpoints").exists()
    train(shards, tmp_path / "run", TrainConfig(iterations=2, **SMOKE), progress=False)
    with pytest.raises(ArtifactError, match="already holds checkpoints"):
        train(shards, tmp_path / "run", TrainConfig(iterations=2, **SMOKE), progress=False)
    with pytest.raises(ArtifactError, match="--resume cannot change weight_decay"):
        train(shards, tmp_path / "run", TrainConfig(iterations=4, **SMOKE),
              method_overrides={"optimizer": {"weight_decay": 1e-3}}, resume=True, progress=False)
    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "y"), "--model", "nope"])
    assert r.exit_code != 0 and "unknown model preset" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "z"), "--model", "smoke",
                                 "--augment-yaw-degrees", "-1"])
    assert r.exit_code != 0 and "--augment-yaw-degrees must be >= 0" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "z" / "checkpoints").exists()


def test_augmentation_ranges_are_config_and_old_checkpoints_resume(shards, tmp_path):
    with pytest.raises(ArtifactError, match="--augment-translation and --augment-yaw-degrees must be >= 0"):
        train(shards, tmp_path / "bad", TrainConfig(iterations=1, augment_yaw_degrees=-5, **SMOKE), progress=False)
    # a different yaw range trains differently (the option reaches the augmentation)
    train(shards, tmp_path / "a", TrainConfig(iterations=3, **SMOKE), progress=False)
    train(shards, tmp_path / "b", TrainConfig(iterations=3, augment_yaw_degrees=0.0, **SMOKE), progress=False)
    la = [r["loss"] for r in read_metrics(tmp_path / "a/metrics.jsonl")]
    lb = [r["loss"] for r in read_metrics(tmp_path / "b/metrics.jsonl")]
    assert la != lb
    # a checkpoint written before the fields existed resumes as if it had the defaults
    ckpt = tmp_path / "a/checkpoints/step-0000003/checkpoint.json"
    meta = json.loads(ckpt.read_text())
    del meta["train_config"]["augment_yaw_degrees"], meta["train_config"]["augment_translation"]
    ckpt.write_text(json.dumps(meta))
    train(shards, tmp_path / "a", TrainConfig(iterations=4, **SMOKE), resume=True, progress=False)
    assert len(read_metrics(tmp_path / "a/metrics.jsonl")) == 4
    with pytest.raises(ArtifactError, match="--resume cannot change augment_yaw_degrees"):
        train(shards, tmp_path / "a", TrainConfig(iterations=5, augment_yaw_degrees=10.0, **SMOKE), resume=True,
              progress=False)


def test_wsd_schedule_holds_then_decays_linearly_over_the_last_quarter(shards, tmp_path):
    cfg = TrainConfig(iterations=8, **SMOKE)
    lrs = [WSD.learning_rate(s, 8) for s in range(8)]
    assert lrs[:6] == [1e-3] * 6 and lrs[6:] == pytest.approx([1e-3, 5e-4])
    long = [Optimizer(lr=4e-3, lr_schedule="wsd").learning_rate(s, 1600) for s in (1199, 1200, 1400, 1599)]
    assert long == pytest.approx([4e-3, 4e-3, 2e-3, 1e-5])
    train(shards, tmp_path / "run", cfg, method_overrides=WSD_OVERRIDES, progress=False)
    assert [r["lr"] for r in read_metrics(tmp_path / "run/metrics.jsonl")] == lrs


def test_wsd_run_resumes_bit_for_bit_and_is_tied_to_its_length(shards, tmp_path):
    cfg = TrainConfig(iterations=8, **SMOKE)
    lrs = [WSD.learning_rate(s, 8) for s in range(8)]
    assert {Optimizer(lr=1e-3).learning_rate(s, 8) for s in range(8)} == {1e-3}
    train(shards, tmp_path / "straight", cfg, method_overrides=WSD_OVERRIDES, progress=False)
    rows = read_metrics(tmp_path / "straight/metrics.jsonl")
    assert [r["lr"] for r in rows] == lrs                        # the optimiser really used them
    # a crash after step 4: only that checkpoint and its metrics are left
    shutil.copytree(tmp_path / "straight", tmp_path / "resumed", symlinks=True)
    ckpts = tmp_path / "resumed/checkpoints"
    shutil.rmtree(ckpts / "step-0000008")
    (ckpts / "last").unlink()
    os.symlink("step-0000004", ckpts / "last")
    metrics = tmp_path / "resumed/metrics.jsonl"
    metrics.write_text("".join(metrics.read_text().splitlines(keepends=True)[:4]))
    train(shards, tmp_path / "resumed", cfg, method_overrides=WSD_OVERRIDES, resume=True, progress=False)
    assert _weights_digest(ckpts / "step-0000008") == _weights_digest(tmp_path / "straight/checkpoints/step-0000008")
    assert [r["lr"] for r in read_metrics(metrics)] == lrs
    assert "changed" not in read_checkpoint_meta(tmp_path / "resumed")["data_lineage"][-1]   # nothing changed
    # a longer resume stretches the schedule from the resumed step on, and the lineage says so
    train(shards, tmp_path / "resumed", TrainConfig(iterations=12, **SMOKE), method_overrides=WSD_OVERRIDES,
          resume=True, progress=False)
    assert [r["lr"] for r in read_metrics(metrics)][8:] == [WSD.learning_rate(s, 12) for s in range(8, 12)]
    assert read_checkpoint_meta(tmp_path / "resumed")["data_lineage"][-1]["changed"] == {"iterations": [8, 12]}
    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "z"), "--model", "smoke",
                                 "--lr-schedule", "linear"])
    assert r.exit_code != 0 and "--lr-schedule must be one of constant, wsd" in r.output
    assert not (tmp_path / "z" / "checkpoints").exists()


def test_voxels_with_floored_rotation_bins_are_refused(shards, tmp_path):
    """Stores written before the bins were centred carry no ``rotation_convention``: their labels
    are a half bin off what this code decodes, so training on them must stop with the fix."""
    import shutil

    from peract_data.storage import attributes_sha256, open_group

    old = tmp_path / "old_vox"
    shutil.copytree(shards, old)
    g = open_group(old / "shards.zarr", "r+")
    assert g.attrs["rotation_convention"] == "euler-xyz-centred"
    attrs = dict(g.attrs)
    del attrs["rotation_convention"]
    g.attrs.clear()
    g.update_attributes(attrs)
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["attributes_sha256"] = attributes_sha256(attrs)  # consistent: only the convention is old
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match="'euler-xyz-floor'.*rerun peract voxelize"):
        train(old, tmp_path / "run", TrainConfig(iterations=1, **SMOKE), progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_nan_loss_stops_and_keeps_last_good_checkpoint(shards, tmp_path, monkeypatch):
    import peract_model.peract.modeling as losses   # where the method calls the loss

    real = losses.peract_loss
    calls = {"n": 0}

    def poisoned(out, targets, *a, **k):
        res = real(out, targets, *a, **k)
        calls["n"] += 1
        if calls["n"] == 6:
            res["loss"] = res["loss"] * float("nan")
        return res

    monkeypatch.setattr(losses, "peract_loss", poisoned)
    with pytest.raises(ArtifactError, match="loss became nan at step 5"):
        train(shards, tmp_path / "run", TrainConfig(iterations=10, **SMOKE), progress=False)
    assert os.readlink(tmp_path / "run/checkpoints/last") == "step-0000004"
    assert read_checkpoint_meta(tmp_path / "run")["step"] == 4
    assert (tmp_path / "run/loss.png").stat().st_size > 1000    # drawn at the checkpoint, not only at the end


_DDP_SCRIPT = """
import json, os, sys, torch
from stages.train import TrainConfig, train
torch.set_num_threads(1)
row = train(sys.argv[1], sys.argv[2], TrainConfig(model="smoke", iterations=3, batch_size=2, checkpoint_every=3),
            progress=False)
open(os.path.join(sys.argv[2], "rank" + os.environ["RANK"] + ".json"), "w").write(json.dumps(row))
"""


@pytest.mark.slow
def test_ddp_two_cpu_processes_keep_replicas_equal(shards, tmp_path):
    run = tmp_path / "ddp"
    run.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with socket.socket() as s:       # a free port: another run on the machine may hold a fixed one
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(port),
                    "--no-python", sys.executable, "-c", _DDP_SCRIPT, str(shards), str(run)],
                   check=True, env=env, capture_output=True, timeout=240)
    rows = [json.loads((run / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert rows[0]["replica_max_diff"] == 0.0 and rows[1]["replica_max_diff"] == 0.0
    assert rows[0]["last_indices"] != rows[1]["last_indices"] or rows[0]["loss"] != rows[1]["loss"], \
        "the ranks should have trained on different batches"
    meta = json.loads((run / "checkpoints/last/checkpoint.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == 3


@pytest.mark.skipif(not os.path.exists("/proc/cpuinfo"), reason="reads the Linux CPU flags")
def test_native_bf16_probe_agrees_with_the_cpu_flags():
    # Presets turn bf16 on only where it pays (emulated bf16 is ~2x slower than fp32), so the
    # probe must match what the kernel reports about this CPU.
    from peract_model.device import bf16_native
    flags = set()
    for line in open("/proc/cpuinfo"):
        if line.startswith("flags"):
            flags |= set(line.split(":", 1)[1].split())
    assert bf16_native("cpu") == bool(flags & {"avx512_bf16", "amx_bf16", "amx_tile"})


def test_subvoxel_targets_reach_the_loss_and_the_checkpoint(shards, tmp_path):
    with pytest.raises(ArtifactError, match="--subvoxel-targets needs Gaussian translation targets"):
        train(shards, tmp_path / "bad", TrainConfig(iterations=1, **SMOKE),
              method_overrides={"targets": {"subvoxel_targets": True}}, progress=False)
    assert not (tmp_path / "bad" / "checkpoints").exists()
    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "bad2"), "--model", "smoke",
                                 "--subvoxel-targets", "--trans-label-sigma", "0"])
    assert r.exit_code != 0 and "--trans-label-sigma" in r.output and len(r.output.strip().splitlines()) == 1
    train(shards, tmp_path / "soft", TrainConfig(iterations=2, **SMOKE),
          method_overrides={"targets": {"trans_label_sigma": 1.0}}, progress=False)
    train(shards, tmp_path / "sub", TrainConfig(iterations=2, **SMOKE),
          method_overrides={"targets": {"trans_label_sigma": 1.0, "subvoxel_targets": True}}, progress=False)
    soft = [r["loss_trans"] for r in read_metrics(tmp_path / "soft/metrics.jsonl")]
    sub = [r["loss_trans"] for r in read_metrics(tmp_path / "sub/metrics.jsonl")]
    assert soft[0] != sub[0]                              # same weights and batch at step 1: other targets
    assert load_policy(tmp_path / "sub").subvoxel_sigma == 1.0   # decoding follows the targets
    assert load_policy(tmp_path / "soft").subvoxel_sigma == 0.0


def test_resume_keeps_the_network_the_run_started_with(shards, tmp_path, monkeypatch):
    from peract_model.peract import config as presets

    train(shards, tmp_path / "run", TrainConfig(iterations=2, **SMOKE), progress=False)
    # the preset loses a layer after the run started: the resumed run still loads and trains its own
    monkeypatch.setitem(presets.PRESETS, "smoke", presets.PRESETS["smoke"].with_extensions(subpatch_logits=False))
    train(shards, tmp_path / "run", TrainConfig(iterations=3, **SMOKE), resume=True, progress=False)
    model, meta = load_model(tmp_path / "run")
    assert meta["step"] == 3 and model.subpatch is not None and model.cfg.extensions.subpatch_logits



def test_device_option(shards, tmp_path):
    """--device auto|cpu|cuda[:i]: cpu trains here, a bad name or an absent GPU is a one-line error
    before anything is written, and a resumed run may move to another device."""
    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "bad"), "--recipe", "smoke",
                                 "--device", "tpu", "--no-progress"])
    assert r.exit_code != 0 and "--device must be auto, cpu, cuda or cuda:i" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()
    if not torch.cuda.is_available():
        r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "gpu"), "--recipe", "smoke",
                                     "--device", "cuda:0", "--no-progress"])
        assert r.exit_code != 0 and "no CUDA device" in r.output and len(r.output.strip().splitlines()) == 1
        assert not (tmp_path / "gpu").exists()
        from peract_model.device import resolve_device

        assert resolve_device("auto").type == "cpu"
    train(shards, tmp_path / "run", TrainConfig(iterations=2, device="cpu", **SMOKE), progress=False)
    assert read_checkpoint_meta(tmp_path / "run")["train_config"]["device"] == "cpu"
    train(shards, tmp_path / "run", TrainConfig(iterations=3, device="auto", **SMOKE), resume=True, progress=False)
    assert read_checkpoint_meta(tmp_path / "run")["step"] == 3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_training_checkpoints_resume_on_cpu_and_evaluate_on_gpu(shards, tmp_path):
    from stages.evaluate import EvalConfig, evaluate_checkpoint

    train(shards, tmp_path / "run", TrainConfig(iterations=2, device="cuda", bf16=True, **SMOKE), progress=False)
    w = load_file(str(tmp_path / "run/checkpoints/last/model.safetensors"))
    assert all(t.device.type == "cpu" for t in w.values())           # device-independent weights
    opt = torch.load(tmp_path / "run/checkpoints/last/optimizer.pt", weights_only=True)
    assert all(v.device.type == "cpu" for s in opt["state"].values() for v in s.values() if torch.is_tensor(v))
    train(shards, tmp_path / "run", TrainConfig(iterations=4, device="cpu", bf16=True, **SMOKE), resume=True,
          progress=False)
    assert read_checkpoint_meta(tmp_path / "run")["step"] == 4
    res = evaluate_checkpoint(tmp_path / "run", EvalConfig(episodes=1, episode_length=1, device="cuda"), progress=False)
    assert res["config"]["device"].startswith("cuda") and res["aggregated"]["episodes"] == 1


def test_recipe_from_a_path_and_resume_from_the_runs_saved_config(shards, tmp_path, monkeypatch):
    """--recipe ./mine.json is read from the path; --resume starts from RUN/train_config.json, so
    neither SHARDS nor any option has to be retyped; options given still override, and a change
    that alters the computation is still refused."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.json").write_text(json.dumps({"description": "mine", "train": {
        "model": "smoke", "iterations": 2, "batch_size": 2, "checkpoint_every": 2, "seed": 3}}))
    run = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", str(shards), "--recipe", "./mine.json", "--out", str(run), "--lr", "1e-3",
                                 "--no-progress"])
    assert r.exit_code == 0, r.output
    saved = json.loads((run / "train_config.json").read_text())
    assert (saved["model_config"]["optimizer"]["lr"], saved["train_config"]["seed"],
            saved["train_config"]["iterations"]) == (1e-3, 3, 2)
    # no SHARDS, no recipe, no option but the new length: the run's own settings
    r = CliRunner().invoke(cli, ["train", "--out", str(run), "--resume", "--iterations", "4", "--no-progress"])
    assert r.exit_code == 0, r.output
    meta = read_checkpoint_meta(run)
    assert meta["step"] == 4 and meta["model_config"]["optimizer"]["lr"] == 1e-3 and meta["train_config"]["seed"] == 3
    assert "changed" not in meta["data_lineage"][-1]     # running longer at a constant lr: the same run
    # the learning rate, the length, the threads may change (recorded); a batch size may not
    r = CliRunner().invoke(cli, ["train", "--out", str(run), "--resume", "--lr", "2e-3", "--iterations", "5",
                                 "--threads", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert f"wrote {run / 'checkpoints' / 'last'} in " in r.output
    meta = read_checkpoint_meta(run)
    assert meta["model_config"]["optimizer"]["lr"] == 2e-3 and read_metrics(run / "metrics.jsonl")[-1]["lr"] == 2e-3
    assert meta["data_lineage"][-1] == {"shards": meta["shards"]["content_id"], "from_step": 4,
                                        "changed": {"lr": [1e-3, 2e-3], "threads": [0, 1]}}
    r = CliRunner().invoke(cli, ["train", "--out", str(run), "--resume", "--batch-size", "3", "--iterations", "6"])
    assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1, r.output
    assert "--resume cannot change batch_size (batch_size was 2, now 3)" in r.output
    assert f"--recipe {run / 'train_config.json'} --batch-size 3 --out NEW_RUN" in r.output
    # the run's train_config.json is a recipe: a new run like it, one setting changed
    r = CliRunner().invoke(cli, ["train", str(shards), "--recipe", str(run / "train_config.json"), "--seed", "4",
                                 "--iterations", "2", "--out", str(tmp_path / "like"), "--no-progress"])
    assert r.exit_code == 0, r.output
    like = read_checkpoint_meta(tmp_path / "like")
    assert (like["model_config"]["optimizer"]["lr"], like["train_config"]["seed"], like["train_config"]["batch_size"],
            like["train_config"]["threads"]) == (2e-3, 4, 2, 1)
    r = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "new")])
    assert r.exit_code != 0 and "missing SHARDS" in r.output
    # a method setting in a recipe's train section is refused, naming where it lives
    (tmp_path / "old.json").write_text(json.dumps({"train": {"model": "smoke", "lr": 1e-3}}))
    r = CliRunner().invoke(cli, ["train", str(shards), "--recipe", "./old.json", "--out", str(tmp_path / "old")])
    assert r.exit_code != 0 and "model preset" in r.output and "--lr" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_tensorboard_log_beside_the_metrics(shards, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    r = CliRunner().invoke(cli, ["train", str(shards), "--out", str(tmp_path / "bad"), "--recipe", "smoke",
                                 "--log", "wandb", "--no-progress"])
    assert r.exit_code != 0 and "--log must be one of jsonl, tensorboard" in r.output
    run = tmp_path / "run"
    train(shards, run, TrainConfig(iterations=3, log="tensorboard", **SMOKE), progress=False)
    train(shards, run, TrainConfig(iterations=5, log="tensorboard", **SMOKE), resume=True, progress=False)
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    rows = read_metrics(run / "metrics.jsonl")
    assert {"loss/total", "loss/trans", "accuracy/trans_1vox", "lr", "time/step_s"} <= set(events.Tags()["scalars"])
    logged = events.Scalars("loss/total")
    assert [e.step for e in logged] == [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    assert [e.value for e in logged] == pytest.approx([r["loss"] for r in rows])


def test_loss_figure_has_titles_labels_and_every_curve(shards, tmp_path):
    import matplotlib.pyplot as plt

    from stages.train import ACCURACY_CURVES, LOSS_CURVES, loss_figure

    train(shards, tmp_path / "run", TrainConfig(iterations=3, **SMOKE), progress=False)
    fig = loss_figure(read_metrics(tmp_path / "run/metrics.jsonl"), title="run x")
    loss_ax, acc_ax = fig.axes[:2]
    assert loss_ax.get_title() and acc_ax.get_title() and "run x" in fig._suptitle.get_text()
    for ax in (loss_ax, acc_ax):
        assert ax.get_xlabel() == "training step" and ax.get_ylabel()
    assert [t.get_text() for t in loss_ax.get_legend().get_texts()] == list(LOSS_CURVES.values())
    assert [t.get_text() for t in acc_ax.get_legend().get_texts()] == list(ACCURACY_CURVES.values())
    plt.close(fig)


def test_batches_made_ahead_are_each_steps_own_and_fail_at_their_step():
    """The loop's background batches: take(step) is make(step), made in step order one ahead, and
    a batch that cannot be made raises when its step takes it, not while the step before trains."""
    import threading

    from stages.train import _BatchesAhead

    made, threads = [], set()

    def make(step):
        threads.add(threading.get_ident())
        made.append(step)
        if step == 3:
            raise ArtifactError("shard 3 is damaged")
        return step * 10

    ahead = _BatchesAhead(make, 1, 5)
    try:
        assert ahead.take(1) == 10 and ahead.take(2) == 20        # step 3's is being made now
        with pytest.raises(ArtifactError, match="shard 3"):
            ahead.take(3)
    finally:
        ahead.close()
    assert made == [1, 2, 3] and threading.get_ident() not in threads
    empty = _BatchesAhead(make, 5, 5)                             # a resumed run that is already done
    empty.close()
    assert made == [1, 2, 3]
