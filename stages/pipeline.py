"""The whole chain from a recipe (``stages/recipes``):

    generate (train demos) -> keyframe -> voxelize -> train -> eval val (every checkpoint, best)
      -> eval test (best) -> eval test without language (the ablation, same seeds)

A baseline (``train.method`` other than peract) runs the frames stage instead of voxelize and
trains into ``out/run-<method>``, so every method of one recipe shares its demos and keyframes.

Every stage writes under ``out/`` and is skipped when its output is already there for the same
inputs and settings, so rerunning after an interruption resumes: generate and train resume
mid-way, validation skips checkpoints already evaluated, and the other stages leave a marker
``out/.done/<stage>.json`` holding the content key of what they made. Each stage's wall time,
summed over the runs that worked on the same inputs, is kept in ``out/.done/times.json`` for the
report. The pipeline composes the stages (the one module here that imports them); the resolved
recipe is saved as ``out/recipe.json``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

from peract_data.errors import ArtifactError
from peract_data.storage import (canonical_sha256, check_writable, make_dirs, read_manifest, write_error,
                                 write_json_atomic)
from stages.recipes import Recipe


def _key(*parts) -> str:
    return canonical_sha256(list(parts))[:16]


def _done(out: Path, stage: str, key: str) -> bool:
    marker = out / ".done" / f"{stage}.json"
    return marker.exists() and json.loads(marker.read_text()).get("key") == key


def _mark(out: Path, stage: str, key: str) -> None:
    (out / ".done").mkdir(exist_ok=True)
    write_json_atomic(out / ".done" / f"{stage}.json", {"key": key})


def run_pipeline(recipe: Recipe, out: str | os.PathLike, *, progress: bool = True) -> dict:
    """Run every stage of ``recipe`` into ``out``; returns {"timings": {stage: s}, "test": results,
    "test_no_language": results}. A file, an impossible or read-only ``out`` is a one-line error."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"--out {out} is a file; choose a folder for the pipeline's artifacts")
    make_dirs(out, for_out=out)
    check_writable(out)
    try:
        return _run_pipeline(recipe, out, progress)
    except OSError as e:
        raise write_error(e, out) from None


def _run_pipeline(recipe: Recipe, out: Path, progress: bool) -> dict:
    from peract_data.parallel import SpawnPool
    from stages.evaluate import evaluate_test_split, validate_run
    from stages.generate import generate_demos
    from stages.keyframe import extract_keyframes
    from stages.train import train
    from peract_model.checkpoint import training_settings
    from peract_model.registry import get_method
    from stages.frames import extract_frames
    from stages.voxelize import voxelize_demos

    write_json_atomic(out / "recipe.json", recipe.to_dict())
    timings: dict[str, float] = {}
    demos, kf, vox, run = out / "demos_train", out / "keyframes", out / "voxels", out / "run"

    times_file = out / ".done" / "times.json"
    recorded = json.loads(times_file.read_text()) if times_file.exists() else {}

    def timed(stage, key, fn, marker=None):
        """Run ``fn`` and add its wall time to what earlier runs of the same stage and inputs spent
        (recorded under ``marker``, default the stage's name), so the report of a resumed pipeline
        keeps the time the work took."""
        marker = marker or stage
        start = time.perf_counter()
        fn()
        before = recorded.get(marker, {})
        seconds = (before.get("seconds", 0.0) if before.get("key") == key else 0.0) + time.perf_counter() - start
        recorded[marker] = {"key": key, "seconds": seconds}
        (out / ".done").mkdir(exist_ok=True)
        write_json_atomic(times_file, recorded)
        timings[stage] = round(seconds, 1)

    timed("generate", _key(asdict(recipe.generate)),
          lambda: generate_demos(recipe.generate, demos, resume=True, progress=progress))
    demos_id = read_manifest(demos)["content_id"]

    kf_config = recipe.keyframe.validated()
    kf_key = _key(asdict(kf_config), demos_id)

    def keyframe():
        if not _done(out, "keyframe", kf_key):
            extract_keyframes(demos, kf, kf_config, overwrite=True)
            _mark(out, "keyframe", kf_key)
    timed("keyframe", kf_key, keyframe)

    train_config = recipe.train.validated()
    method = get_method(train_config.method)
    if method.data_kind == "voxels":
        data, data_config, make = vox, recipe.voxelize.validated(), voxelize_demos
        kw = {"progress": progress}
    else:
        data, data_config, make, kw = out / "frames", recipe.frames.validated(), extract_frames, {}
    stage = "voxelize" if make is voxelize_demos else "frames"
    data_key = _key(asdict(data_config), demos_id, read_manifest(kf)["content_id"])

    def build_data():
        if not _done(out, stage, data_key):
            make(demos, kf, data, data_config, overwrite=True, **kw)
            _mark(out, stage, data_key)
    timed(stage, data_key, build_data)

    # the run-specific stages of a baseline keep markers of their own: PerAct's and each baseline's
    # runs in one folder do not invalidate each other
    tag = "" if train_config.method == "peract" else f"-{train_config.method}"
    if tag:
        run = out / f"run-{train_config.method}"
    # where it runs and what it logs to do not change what is trained: not part of the key
    train_key = _key(training_settings(asdict(train_config), method.preset(train_config.model).to_dict()),
                     read_manifest(data)["content_id"])

    def training():
        if _done(out, "train" + tag, train_key):
            return
        resumable = (run / "checkpoints" / "last").exists() and (run / ".pipeline_key").exists() \
            and (run / ".pipeline_key").read_text() == train_key
        if not resumable:
            run.mkdir(parents=True, exist_ok=True)
            (run / ".pipeline_key").write_text(train_key)
        train(data, run, train_config, resume=resumable, overwrite=not resumable, progress=progress)
        _mark(out, "train" + tag, train_key)
    timed("train", train_key, training, "train" + tag)

    results = {}
    evaluation = recipe.eval
    # One set of evaluation workers for validation and both test runs: each worker imports torch
    # once instead of once per checkpoint and per test run.
    with SpawnPool(evaluation.workers) as pool:
        val = dataclasses.replace(evaluation, split="val", episodes=recipe.val_episodes)
        timed("eval_val", _key(val.identity(), train_key), lambda: validate_run(run, val, progress=progress, pool=pool),
              "eval_val" + tag)
        for stage, no_lang in (("eval_test", False), ("eval_test_no_language", True)):
            config = dataclasses.replace(evaluation, split="test", episodes=recipe.test_episodes, no_language=no_lang)
            folder = run / "eval" / ("test-nolang" if no_lang else "test")
            best = os.path.realpath(run / "best")
            key = _key(config.identity(), best, train_key)

            def test(config=config, folder=folder, key=key, stage=stage, no_lang=no_lang):
                if not _done(out, stage + tag, key):
                    evaluate_test_split(run / "best", config, folder, progress=progress, pool=pool, overwrite=True)
                    _mark(out, stage + tag, key)
                results[stage] = json.loads((folder / "results.json").read_text())
            timed(stage, key, test, stage + tag)
    report = {"timings": timings, "test": results["eval_test"], "test_no_language": results["eval_test_no_language"]}
    write_report(recipe, report, out / report_name(train_config.method))
    return report


def report_name(method: str = "peract") -> str:
    """The pipeline's report file under its folder: results.md for PerAct, results-METHOD.md for a
    baseline (trained into run-METHOD beside run)."""
    return "results.md" if method == "peract" else f"results-{method}.md"


def report_text(recipe: Recipe, report: dict) -> str:
    """Table 1's layout (tasks as columns, mean last) with the ablation and the paper's 10-demo row,
    success per variation, the machine and each stage's time."""
    from peract_data.machine import cpu_kind
    from peract_model.registry import method_title
    from stages.evaluate import results_table, variation_table

    test = report["test"]
    method = test.get("method", "peract")
    return (f"# Recipe `{recipe.name}`: test success (%), {recipe.test_episodes} episodes a task, "
            f"step {test['step']}\n\n"
            + results_table(test, method_title(method), (method_title(method, True), report["test_no_language"]), paper=True)
            + "\nPer variation (success %, episodes):\n\n" + variation_table(test)
            + f"\nMachine: {cpu_kind()}\n\nStage times (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in report["timings"].items())
            + f"; total {sum(report['timings'].values()):.1f}\n")


def write_report(recipe: Recipe, report: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(report_text(recipe, report))
    os.replace(tmp, path)
