"""The smoke pipeline end to end through the CLI, and its resume-by-skipping."""
import json
import os

from click.testing import CliRunner

from peract_cli.main import cli
from peract_model.presets import MODEL_PRESETS
from stages.pipeline import load_preset, preset_names, train_config_of


def test_every_shipped_preset_loads_and_names_known_parts():
    names = preset_names()
    assert {"default", "smoke"} <= set(names)
    for name in names:
        p = load_preset(name)
        assert p.model_preset in MODEL_PRESETS, name
        train_config_of(p)   # validated: a bad lr, schedule or augmentation range raises


def test_smoke_pipeline_end_to_end_and_rerun_skips(tmp_path):
    out = tmp_path / "pipe"
    r = CliRunner().invoke(cli, ["pipeline", "--preset", "smoke", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "PerAct (peract)" in r.output and "PerAct w/o Lang" in r.output
    for artifact in ("demos_train", "keyframes", "voxels"):
        assert (out / artifact / "manifest.json").exists()
    run = out / "run"
    assert os.readlink(run / "best").startswith("checkpoints/step-")
    res = json.loads((run / "eval/test/results.json").read_text())
    assert res["per_task"]["slide_block_to_color_target"]["episodes"] == 2
    assert json.loads((run / "eval/test-nolang/results.json").read_text())["config"]["no_language"] is True
    # the preset's training fields reach the run (the augmentation ranges included)
    preset = load_preset("smoke")
    trained = json.loads((run / "train_config.json").read_text())["train_config"]
    assert (trained["augment_yaw_degrees"], trained["augment_translation"], trained["iterations"]) == \
        (preset.augment_yaw_degrees, preset.augment_translation, preset.iterations)
    stamp = (run / "checkpoints/last/model.safetensors").stat().st_mtime_ns
    r = CliRunner().invoke(cli, ["pipeline", "--preset", "smoke", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert (run / "checkpoints/last/model.safetensors").stat().st_mtime_ns == stamp, "training was not redone"


def test_unknown_preset_is_one_line_error(tmp_path):
    r = CliRunner().invoke(cli, ["pipeline", "--preset", "huge", "--out", str(tmp_path / "p")])
    assert r.exit_code != 0 and "unknown preset 'huge'" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "p").exists()
