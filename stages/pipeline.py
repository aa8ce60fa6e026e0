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

from typing import Any, Callable

from peract_data.errors import ArtifactError, option_int
from peract_data.machine import cpu_kind
from peract_data.parallel import open_executor
from peract_data.storage import (canonical_sha256, check_writable, make_dirs, read_manifest, write_atomic, write_error,
                                 write_json_atomic)
from peract_model.checkpoint import training_settings
from peract_model.registry import get_method, method_title
from stages.evaluate import evaluate_test_split, validate_run
from stages.frames import extract_frames
from stages.generate import generate_demos
from stages.keyframe import extract_keyframes
from stages.recipes import Recipe
from stages.report import results_table, variation_table
from stages.train import train, with_method_overrides
from stages.voxelize import voxelize_demos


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
    check_recipe(recipe)
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"--out {out} is a file; choose a folder for the pipeline's artifacts")
    make_dirs(out, for_out=out)
    check_writable(out)
    try:
        return _run_pipeline(recipe, out, progress)
    except OSError as e:
        raise write_error(e, out) from None


def check_recipe(recipe: Recipe) -> None:
    """Every stage's settings checked before the first stage runs (one-line ArtifactError naming the
    field): a bad number for a late stage must not cost the early stages' hours first."""
    recipe.generate.validated()
    recipe.keyframe.validated()
    method = get_method(recipe.train.validated().method)
    (recipe.voxelize if method.data_kind == "voxels" else recipe.frames).validated()
    for split, field in (("val", "val_episodes"), ("test", "test_episodes")):
        episodes = option_int(getattr(recipe, field), f"recipe {recipe.name}: {field}", 1)
        dataclasses.replace(recipe.eval, split=split, episodes=episodes).validated()


def _run_pipeline(recipe: Recipe, out: Path, progress: bool) -> dict:
    write_json_atomic(out / "recipe.json", recipe.to_dict())
    stages = _Stages(out)
    demos, kf = out / "demos_train", out / "keyframes"
    stages.once("generate", _key(asdict(recipe.generate)),
                lambda: generate_demos(recipe.generate, demos, resume=True, progress=progress), demos / "manifest.json")
    demos_id = read_manifest(demos)["content_id"]

    kf_config = recipe.keyframe.validated()
    kf_key = _key(asdict(kf_config), demos_id)
    stages.once("keyframe", kf_key, lambda: extract_keyframes(demos, kf, kf_config, overwrite=True))

    train_config = recipe.train.validated()
    method = get_method(train_config.method)
    if method.data_kind == "voxels":
        stage, data, data_config, make = "voxelize", out / "voxels", recipe.voxelize.validated(), voxelize_demos
        kw = {"progress": progress}
    else:
        stage, data, data_config, make, kw = "frames", out / "frames", recipe.frames.validated(), extract_frames, {}
    data_key = _key(asdict(data_config), demos_id, read_manifest(kf)["content_id"])
    stages.once(stage, data_key, lambda: make(demos, kf, data, data_config, overwrite=True, **kw))

    # the run-specific stages of a baseline keep markers of their own: PerAct's and each baseline's
    # runs in one folder do not invalidate each other
    tag = "" if train_config.method == "peract" else f"-{train_config.method}"
    run = out / ("run" + tag)
    # where it runs and what it logs to do not change what is trained: not part of the key
    model_config = with_method_overrides(method.preset(train_config.model), recipe.method_overrides)
    train_key = _key(training_settings(asdict(train_config), model_config.to_dict()), read_manifest(data)["content_id"])
    stages.timed("train", train_key, lambda: _train_once(stages, run, data, train_config, recipe.method_overrides,
                                                         train_key, tag, progress), "train" + tag)
    results = _evaluate(stages, recipe, run, train_key, tag, progress)
    report = {"timings": stages.timings, "test": results["eval_test"], "test_no_language": results["eval_test_no_language"]}
    write_report(recipe, report, out / report_name(train_config.method))
    return report


class _Stages:
    """The pipeline's bookkeeping under ``out/.done``: a stage's marker (the content key of what it
    made) and its wall time, summed over the runs that worked on the same inputs, so the report of a
    resumed pipeline keeps the time the work took."""

    def __init__(self, out: Path):
        self.out = out
        self.times_file = out / ".done" / "times.json"
        self.recorded = json.loads(self.times_file.read_text()) if self.times_file.exists() else {}
        self.timings: dict[str, float] = {}

    def done(self, marker: str, key: str) -> bool:
        return _done(self.out, marker, key)

    def mark(self, marker: str, key: str) -> None:
        _mark(self.out, marker, key)

    def recorded_seconds(self, marker: str, key: str) -> float:
        """The wall time earlier runs spent on ``marker``'s stage with inputs ``key`` (0 for others)."""
        before = self.recorded.get(marker, {})
        return before.get("seconds", 0.0) if before.get("key") == key else 0.0

    def timed(self, stage: str, key: str, fn: Callable[[], Any], marker: str | None = None) -> None:
        """Run ``fn`` and add its wall time to what earlier runs of the same stage and inputs spent
        (recorded under ``marker``, default the stage's name)."""
        marker = marker or stage
        start = time.perf_counter()
        fn()
        seconds = self.recorded_seconds(marker, key) + time.perf_counter() - start
        self.recorded[marker] = {"key": key, "seconds": seconds}
        (self.out / ".done").mkdir(exist_ok=True)
        write_json_atomic(self.times_file, self.recorded)
        self.timings[stage] = round(seconds, 1)

    def once(self, stage: str, key: str, fn: Callable[[], Any], output: Path | None = None) -> None:
        """:meth:`timed` ``fn`` unless the stage's marker holds ``key`` (and ``output`` exists, when
        given): then the time recorded for it, the skip adding none; then mark it."""
        if self.done(stage, key) and (output is None or output.exists()):
            self.timings[stage] = round(self.recorded_seconds(stage, key), 1)
            return

        def run():
            fn()
            self.mark(stage, key)
        self.timed(stage, key, run)


def _train_once(stages: _Stages, run: Path, data: Path, train_config, overrides: dict, train_key: str, tag: str,
                progress: bool) -> None:
    """Train into ``run`` unless done for ``train_key``; resume a run of the same key mid-way."""
    if stages.done("train" + tag, train_key):
        return
    resumable = (run / "checkpoints" / "last").exists() and (run / ".pipeline_key").exists() \
        and (run / ".pipeline_key").read_text() == train_key
    if not resumable:
        run.mkdir(parents=True, exist_ok=True)
        (run / ".pipeline_key").write_text(train_key)
    train(data, run, train_config, method_overrides=overrides, resume=resumable, overwrite=not resumable,
          progress=progress)
    stages.mark("train" + tag, train_key)


def _evaluate(stages: _Stages, recipe: Recipe, run: Path, train_key: str, tag: str, progress: bool) -> dict:
    """Validation of every checkpoint, then the test of the best with and without language: the
    test results by stage name."""
    results = {}
    evaluation = recipe.eval
    # One executor for validation and both test runs: each worker imports torch once instead of
    # once per checkpoint and per test run.
    with open_executor(evaluation.backend, evaluation.workers) as executor:
        val = dataclasses.replace(evaluation, split="val", episodes=recipe.val_episodes)
        stages.timed("eval_val", _key(val.identity(), train_key),
                     lambda: validate_run(run, val, progress=progress, executor=executor), "eval_val" + tag)
        for stage, no_lang in (("eval_test", False), ("eval_test_no_language", True)):
            config = dataclasses.replace(evaluation, split="test", episodes=recipe.test_episodes, no_language=no_lang)
            folder = run / "eval" / ("test-nolang" if no_lang else "test")
            key = _key(config.identity(), os.path.realpath(run / "best"), train_key)

            def test(config=config, folder=folder, key=key, stage=stage):
                if not stages.done(stage + tag, key):
                    evaluate_test_split(run / "best", config, folder, progress=progress, executor=executor,
                                        overwrite=True)
                    stages.mark(stage + tag, key)
                results[stage] = json.loads((folder / "results.json").read_text())
            stages.timed(stage, key, test, stage + tag)
    return results


def report_name(method: str = "peract") -> str:
    """The pipeline's report file under its folder: results.md for PerAct, results-METHOD.md for a
    baseline (trained into run-METHOD beside run)."""
    return "results.md" if method == "peract" else f"results-{method}.md"


def report_text(recipe: Recipe, report: dict) -> str:
    """Table 1's layout (tasks as columns, mean last) with the ablation and the paper's 10-demo row,
    success per variation, the machine and each stage's time."""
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
    write_atomic(path, report_text(recipe, report))
