"""Recipes, the pipeline through the CLI, and the same chain stage by stage: they must agree."""
import ast
import hashlib
import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner
from safetensors.torch import load_file

from peract_cli.main import cli
from peract_model.peract.config import PRESETS as MODEL_PRESETS
from peract_model.registry import get_method
from stages.recipes import load_recipe, recipe_names

STAGES = Path(__file__).resolve().parents[1] / "stages"


def _ok(args):
    r = CliRunner().invoke(cli, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


def _content_id(folder):
    return json.loads((Path(folder) / "manifest.json").read_text())["content_id"]


def _digest(ckpt):
    w = load_file(str(Path(ckpt) / "model.safetensors"))
    return hashlib.sha256(b"".join(k.encode() + w[k].numpy().tobytes() for k in sorted(w))).hexdigest()


def test_every_shipped_recipe_loads_and_names_known_parts():
    names = recipe_names()
    assert {"default", "paper", "smoke"} <= set(names)
    for name in names:
        r = load_recipe(name)
        method = get_method(r.train.validated().method)   # a bad lr, schedule or augmentation range raises
        assert r.train.model in method.presets, name
        r.voxelize.validated()
        r.frames.validated()
        if method.name == "peract":
            model = MODEL_PRESETS[r.train.model]
            assert (r.voxelize.voxel_size, r.voxelize.patch_size) == (model.voxel_size, model.patch_size), name
        assert len(r.description.split(". ")) <= 2, f"{name}: the description is at most two sentences"
    paper = load_recipe("paper").train
    preset = MODEL_PRESETS[paper.model]
    assert (preset.optimizer.lr, preset.optimizer.lr_schedule, paper.augment_yaw_degrees,
            preset.targets.trans_label_sigma) == (5e-4, "constant", 45.0, 0.0)


def test_recipe_errors_are_one_line(tmp_path):
    r = CliRunner().invoke(cli, ["pipeline", "--recipe", "huge", "--out", str(tmp_path / "p")])
    assert r.exit_code != 0 and "unknown recipe 'huge'" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "p").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"tasks": ["open_drawer"], "train": {"learning_rate": 1}}))
    r = CliRunner().invoke(cli, ["train", str(tmp_path / "v"), "--recipe", str(bad), "--out", str(tmp_path / "r")])
    assert r.exit_code != 0 and "unknown fields ['learning_rate']" in r.output and len(r.output.strip().splitlines()) == 1


def test_a_recipe_overrides_the_presets_training_groups_and_saves_them(tmp_path):
    """A train section's nested optimizer/targets override the model preset's; the resolved recipe
    (a pipeline's recipe.json) keeps them and reads back the same; a wrong field is one line."""
    from peract_data.errors import ArtifactError

    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"base": "smoke", "train": {"optimizer": {"lr": 1e-3},
                                                          "targets": {"trans_label_sigma": 1.0}}}))
    r = load_recipe(mine)
    assert r.method_overrides == {"optimizer": {"lr": 1e-3}, "targets": {"trans_label_sigma": 1.0}}
    assert r.train == load_recipe("smoke").train
    saved = tmp_path / "recipe.json"
    saved.write_text(json.dumps(r.to_dict()))
    assert json.loads(saved.read_text())["train"]["optimizer"] == {"lr": 1e-3} and load_recipe(saved) == r
    mine.write_text(json.dumps({"train": {"optimizer": {"learning_rate": 1e-3}}}))
    with pytest.raises(ArtifactError, match="section train.optimizer must be an object of"):
        load_recipe(mine)


def test_stage_options_are_generated_from_the_config_fields():
    """One declaration per setting: each stage command has an option per config field, with its doc."""
    from peract_cli.options import field_docs, option_fields
    from stages.recipes import SECTIONS

    commands = {"generate": "generate", "keyframe": "keyframe", "voxelize": "voxelize", "frames": "frames",
                "train": "train", "eval": "eval"}
    for section, cls in SECTIONS.items():
        params = {p.name: p for p in cli.commands[commands[section]].params}
        for owner, f, _ in option_fields(cls):                              # a nested config's fields too
            assert f.name in params, (section, f.name)
            assert params[f.name].default is None, (section, f.name)       # unset: the recipe decides
            doc = field_docs(owner).get(f.name, "")
            assert doc and doc.replace("``", "").split(". ")[0].rstrip(".") in params[f.name].help, (section, f.name)
    r = CliRunner().invoke(cli, ["generate", "--out", "/nonexistent/x", "--shard", "x/y"])
    assert r.exit_code != 0 and r.output.strip().splitlines()[-1].startswith("Error: --shard 'x/y' is invalid")


SHARED = {"report"}
"""Modules under stages/ that are no stage: stages may import them, and they import no stage."""


def test_no_stage_imports_another():
    """Stages share library code, never each other; the pipeline and the recipes compose them."""
    assert SHARED <= {p.stem for p in STAGES.glob("*.py")}
    stages = {p.stem for p in STAGES.glob("*.py")} - {"__init__"} - SHARED
    for path in STAGES.glob("*.py"):
        if path.stem in ("pipeline", "__init__"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                parts = name.split(".")
                assert not (parts[0] == "stages" and len(parts) > 1 and parts[1] in stages), \
                    f"{path.name} imports {name}"


@pytest.mark.slow
def test_smoke_recipe_pipeline_and_stage_by_stage_agree(tmp_path):
    import torch

    threads = torch.get_num_threads()   # in-process evaluation sets 1; training results depend on it
    out = tmp_path / "pipe"
    output = _ok(["pipeline", "--recipe", "smoke", "--out", out, "--no-progress"])
    assert "PerAct (peract)" in output and "PerAct w/o Lang" in output
    run = out / "run"
    assert os.readlink(run / "best").startswith("checkpoints/step-")
    res = json.loads((run / "eval/test/results.json").read_text())
    assert res["per_task"]["slide_block_to_color_target"]["episodes"] == 2
    assert json.loads((run / "eval/test-nolang/results.json").read_text())["config"]["no_language"] is True
    recipe = load_recipe("smoke")
    assert json.loads((out / "recipe.json").read_text()) == recipe.to_dict()
    # the saved configurations are recipes: the pipeline's recipe.json, the run's train_config.json
    assert load_recipe(out / "recipe.json") == recipe
    from_run = load_recipe(run / "train_config.json")
    assert (from_run.train, from_run.tasks, from_run.generate.image_size, from_run.voxelize.language_encoder) == \
        (recipe.train, recipe.tasks, recipe.generate.image_size, recipe.voxelize.language_encoder)
    trained = json.loads((run / "train_config.json").read_text())["train_config"]
    assert (trained["augment_yaw_degrees"], trained["model"], trained["iterations"]) == \
        (recipe.train.augment_yaw_degrees, recipe.train.model, recipe.train.iterations)
    stamp = (run / "checkpoints/last/model.safetensors").stat().st_mtime_ns
    _ok(["pipeline", "--recipe", "smoke", "--out", out, "--no-progress"])
    assert (run / "checkpoints/last/model.safetensors").stat().st_mtime_ns == stamp, "training was not redone"

    # The README's stages, one by one, with the same recipe and no other setting.
    s = tmp_path / "stages"
    _ok(["generate", "--recipe", out / "recipe.json", "--out", s / "demos", "--no-progress"])
    _ok(["keyframe", s / "demos", "--recipe", "smoke", "--out", s / "keyframes"])
    _ok(["voxelize", s / "demos", s / "keyframes", "--recipe", "smoke", "--out", s / "voxels", "--no-progress"])
    for a, b in (("demos", "demos_train"), ("keyframes", "keyframes"), ("voxels", "voxels")):
        assert _content_id(s / a) == _content_id(out / b), a
    torch.set_num_threads(threads)
    _ok(["train", s / "voxels", "--recipe", "smoke", "--out", s / "run", "--no-progress"])
    assert _digest(s / "run/checkpoints/last") == _digest(run / "checkpoints/last")
    _ok(["eval", "--run", s / "run", "--recipe", "smoke", "--no-progress"])
    _ok(["eval", "--checkpoint", s / "run/best", "--split", "test", "--recipe", "smoke", "--no-progress"])
    mine = json.loads((s / "run/eval/test/results.json").read_text())
    assert [e["actions"] for e in mine["per_episode"]] == [e["actions"] for e in res["per_episode"]]
    # an explicit option overrides the recipe's field
    _ok(["train", s / "voxels", "--recipe", "smoke", "--iterations", "2", "--out", s / "short", "--no-progress"])
    assert json.loads((s / "short/train_config.json").read_text())["train_config"]["iterations"] == 2


@pytest.mark.slow
def test_suite_recipe_at_smoke_size_runs_the_same_code_path(tmp_path):
    """The suite recipe shrunk to 2 tasks and a few steps: balanced evaluation variations, the
    per-variation table, the paper's row, the machine and the stage times in results.md; a rerun skips
    every stage and keeps the stage times of the run that did the work."""
    import dataclasses

    from stages.pipeline import run_pipeline

    suite = load_recipe("suite")
    assert set(suite.tasks) == set(__import__("peract_data.tasks", fromlist=["TASKS"]).TASKS)
    assert suite.eval.variations == "balanced" and suite.test_episodes == 25
    tasks = ("open_drawer", "slide_block_to_color_target")
    small = dataclasses.replace(
        suite, tasks=tasks,
        generate=dataclasses.replace(suite.generate, tasks=tasks, episodes=1, image_size=32, workers=1),
        voxelize=dataclasses.replace(suite.voxelize, voxel_size=20, patch_size=5, language_encoder="hash", workers=1),
        train=dataclasses.replace(suite.train, model="smoke", iterations=2, checkpoint_every=2, bf16=False),
        eval=dataclasses.replace(suite.eval, workers=1, episode_length=2), val_episodes=1, test_episodes=4)
    report = run_pipeline(small, tmp_path / "suite", progress=False)
    per_variation = report["test"]["per_task"]["slide_block_to_color_target"]["per_variation"]
    assert sorted(per_variation) == ["0", "1", "2", "3"]                      # 4 episodes: each variation once
    assert all(v["episodes"] == 1 for v in per_variation.values())
    text = (tmp_path / "suite/results.md").read_text()
    assert "| paper, 10 demos | 68 | 32 | 50.0 |" in text and "PerAct w/o Lang" in text
    assert "Machine: " in text and "native bf16" in text and "eval_test" in text
    assert "| PerAct (peract) − paper |" in text

    again = run_pipeline(small, tmp_path / "suite", progress=False)       # a rerun skips every stage...
    assert again["test"]["per_task"] == report["test"]["per_task"]
    for stage, seconds in report["timings"].items():                       # ...and reports the time the work took
        assert again["timings"][stage] >= seconds
    assert report["timings"]["train"] > 0

    # make reproduce-rvt: the suite_rvt recipe into the same folder trains RVT on the suite's demos
    rvt = load_recipe("suite_rvt")
    assert (rvt.train.method, rvt.test_episodes, rvt.eval.variations) == ("rvt", 25, "balanced")
    assert (rvt.tasks, rvt.generate, rvt.keyframe) == (suite.tasks, suite.generate, suite.keyframe)
    zoom = load_recipe("suite_rvt_zoom")      # the successor's zoom: the same demos, frames and protocol
    assert (zoom.train.model, zoom.frames, zoom.eval, zoom.test_episodes) == ("cpu_zoom", rvt.frames, rvt.eval, 25)
    assert (zoom.tasks, zoom.generate, zoom.keyframe) == (suite.tasks, suite.generate, suite.keyframe)
    demos_id = json.loads((tmp_path / "suite/demos_train/manifest.json").read_text())["content_id"]
    peract_report = (tmp_path / "suite/results.md").read_text()
    small_rvt = dataclasses.replace(
        small, train=dataclasses.replace(rvt.train, model="smoke", iterations=2, checkpoint_every=2, batch_size=2,
                                         bf16=False),
        frames=dataclasses.replace(rvt.frames, language_encoder="hash"))
    report_rvt = run_pipeline(small_rvt, tmp_path / "suite", progress=False)
    assert json.loads((tmp_path / "suite/demos_train/manifest.json").read_text())["content_id"] == demos_id
    assert report_rvt["timings"]["generate"] == again["timings"]["generate"]   # the demos were not made again
    assert report_rvt["test"]["method"] == "rvt" and (tmp_path / "suite/run-rvt/best").exists()
    assert "| RVT |" in (tmp_path / "suite/results-rvt.md").read_text()
    assert (tmp_path / "suite/results.md").read_text() == peract_report       # PerAct's report left as it was
