"""The ``peract`` command line. This layer only parses options and calls the stages; every check
lives in the stage functions, whose ArtifactErrors become one-line ``Error: ...`` messages. A stage
command's settings come from ``--recipe`` (``stages/recipes``), overridden by the options that
``peract_cli.options`` generates from the stage's config dataclass."""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import click
from click.core import ParameterSource

from peract_cli.options import apply_options, config_options, given_options
from peract_data.errors import ArtifactError
from peract_data.keyframes import KeyframeConfig, format_keyframe_summary
from peract_model.checkpoint import method_of
from peract_model.losses import Targets
from peract_model.optim import Optimizer
from peract_model.registry import method_title
from stages.evaluate import EvalConfig, evaluate_test_split, run_dir_of, validate_run
from stages.export import ExportConfig, export_demos, format_export_summary
from stages.frames import FramesConfig, extract_frames, format_frames_summary
from stages.generate import GenerateConfig, format_summary, generate_demos, merge_demos, tasks_from_spec
from stages.import_rlbench import RLBenchImportConfig, format_import_summary, import_rlbench
from stages.info import format_info, info as info_fn
from stages.keyframe import KeyframeStageConfig, extract_keyframes
from stages.pipeline import report_name, report_text, run_pipeline
from stages.recipes import DEFAULT_RECIPE, load_recipe
from stages.report import results_table
from stages.train import RESUME_CHANGEABLE, TrainConfig, run_shards, run_train_config, train
from stages.voxelize import VoxelizeConfig, format_voxelize_summary, voxelize_demos


def _fail(e: Exception) -> "click.ClickException":
    return click.ClickException(str(e).splitlines()[0] if str(e) else type(e).__name__)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="peract", prog_name="peract")
def cli() -> None:
    """PerAct on PyBullet: one verb per stage, every output an artifact folder with a manifest."""


def _recipe_option(fn):
    return click.option("--recipe", default=DEFAULT_RECIPE, show_default=True,
                        help="Recipe (stages/recipes/NAME.json or a path: a recipe file, a pipeline's OUT/recipe.json "
                             "or a run's RUN/train_config.json) whose settings the options override.")(fn)


@cli.command()
@_recipe_option
@config_options(GenerateConfig)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--resume", is_flag=True, help="Continue an interrupted run of the same command.")
@click.option("--recorder", default=None, hidden=True,
              help="module:function recording one demo (default peract_data.episodes:record_demo).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def generate(recipe, out, overwrite, resume, recorder, progress, **options) -> None:
    """Record oracle demonstrations into a demos artifact (tasks 'all' = the whole suite)."""

    try:
        given = given_options(GenerateConfig, options)
        base = load_recipe(recipe).generate
        modules = given.get("task_module", base.task_module)
        if modules:  # the user's own tasks join the registry before --tasks is checked against it
            from peract_data.tasks import load_task_modules  # noqa: PLC0415 - lazy: pulls in the simulator

            load_task_modules(modules)
        if "tasks" in given:
            given["tasks"] = tasks_from_spec(",".join(given["tasks"]), recorder)
        config = apply_options(base, given)
        manifest = generate_demos(config, out, overwrite=overwrite, resume=resume, recorder=recorder, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    except KeyboardInterrupt:
        raise click.ClickException("interrupted; rerun the same command with --resume to continue") from None
    click.echo(format_summary(manifest, out))


@cli.command()
@click.argument("path", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the description as JSON.")
@click.option("--verify", is_flag=True, help="Also decode every chunk (checks every checksum).")
def info(path, as_json, verify) -> None:
    """Describe any output: an artifact (demos, keyframes, voxels: kind, content id, config,
    contents), a training run, a checkpoint, or an evaluation folder."""

    try:
        d = info_fn(path, verify=verify)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(json.dumps(d, indent=2, sort_keys=False) if as_json else format_info(d))


@cli.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
def merge(paths, out, overwrite) -> None:
    """Merge the shard artifacts of one generate run (--shard 0/n .. n-1/n) into one."""
    try:
        manifest = merge_demos(list(paths), out, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_summary(manifest, out))


def _given(**values) -> dict:
    """The options given on the command line (click passes None for the others)."""
    return {k: v for k, v in values.items() if v is not None and v != ()}


@cli.command("export")
@click.argument("demos", type=click.Path())
@click.option("--format", "fmt", type=click.Choice(["lerobot"]), default="lerobot", show_default=True,
              help="lerobot: a LeRobot dataset (on-disk format v3.0) written with LeRobot's LeRobotDataset.")
@click.option("--repo-id", default=None, help="Dataset name recorded in it (load with LeRobotDataset(REPO_ID, root=OUT)). "
                                              "[default: peract/demos]")
@click.option("--fps", type=int, default=None, help="Frames per second. [default: the demos' recording rate]")
@click.option("--cameras", default=None, help="Comma-separated cameras to export. [default: all]")
@click.option("--video/--images", default=False, show_default=True,
              help="Camera streams as video files (LeRobot's encoder through PyAV, AV1), as LeRobot datasets usually "
                   "are, or as PNG images in the parquet files.")
@config_options(KeyframeConfig, from_recipe=False)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output dataset folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def export_command(demos, fmt, repo_id, fps, cameras, video, out, overwrite, progress, **options) -> None:
    """Export a demos artifact for another toolkit: --format lerobot writes a LeRobot dataset with
    per-frame is_keyframe, state/action columns, the goals as tasks, per-camera images or videos
    and a dataset card (README.md)."""
    try:
        cams = tuple(c.strip() for c in cameras.split(",") if c.strip()) if cameras else None
        config = ExportConfig(**_given(format=fmt, repo_id=repo_id, fps=fps, cameras=cams), video=video,
                              keyframes=KeyframeConfig(**given_options(KeyframeConfig, options)))
        manifest = export_demos(demos, out, config, overwrite=overwrite, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_export_summary(manifest, out))


@cli.group("import")
def import_group() -> None:
    """Import another toolkit's demonstrations as a demos artifact."""


@import_group.command("rlbench")
@click.argument("path", type=click.Path())
@click.option("--cameras", default=None,
              help="Comma-separated RLBench cameras to import. [default: front,left_shoulder,right_shoulder,wrist]")
@click.option("--tasks", default=None, help="Comma-separated task folders to import. [default: every task under PATH]")
@click.option("--world-offset", default=None,
              help="x,y,z metres added to RLBench world positions. [default: 0.25,0,-0.75, RLBench's PerAct "
                   "scene bounds onto peract's]")
@click.option("--fps", type=int, default=None, help="Frames per second of the demos. [default: 20]")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default=None,
              help="Split recorded in the artifact. [default: train]")
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output demos artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def import_rlbench_command(path, cameras, tasks, world_offset, fps, split, out, overwrite, progress) -> None:
    """Read RLBench's saved demos (PATH: a folder of <task>/variation<k>/episodes/episode<i>/) into a
    demos artifact for peract keyframe -> voxelize -> train. Pickles are read with a restricted
    unpickler (RLBench's Demo/Observation only; nothing runs)."""
    def split_list(text):
        return tuple(t.strip() for t in text.split(",") if t.strip()) if text else None

    try:
        config = RLBenchImportConfig(**_given(cameras=split_list(cameras), tasks=split_list(tasks),
                                              world_offset=split_list(world_offset), fps=fps, split=split))
        manifest = import_rlbench(path, out, config, overwrite=overwrite, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_import_summary(manifest, out))


@cli.command("tasks")
@click.option("--json", "as_json", is_flag=True, help="Print the list as JSON.")
def tasks_command(as_json) -> None:
    """List the task suite: name, number of variations, language template."""
    from peract_data.tasks import TASKS  # noqa: PLC0415 - lazy: pulls in the simulator

    rows = [{"name": n, "variations": t.num_variations, "template": t.template, "example": t().goal(0)}
            for n, t in TASKS.items()]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    width = max(len(r["name"]) for r in rows)
    click.echo(f"{'task':{width}s}  variations  template")
    for r in rows:
        click.echo(f"{r['name']:{width}s}  {r['variations']:10d}  {r['template']}")
    click.echo(f"{len(rows)} tasks, {sum(r['variations'] for r in rows)} variations")


@cli.command()
@click.argument("demos", type=click.Path())
@_recipe_option
@config_options(KeyframeStageConfig)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
def keyframe(demos, recipe, out, overwrite, **options) -> None:
    """Extract keyframes and training samples from a demos artifact."""

    try:
        config = apply_options(load_recipe(recipe).keyframe, given_options(KeyframeStageConfig, options))
        manifest = extract_keyframes(demos, out, config, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_keyframe_summary(manifest, out))


@cli.command("train")
@click.argument("shards", type=click.Path(), required=False)
@_recipe_option
@config_options(TrainConfig)
@config_options(Optimizer)
@config_options(Targets)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Run folder.")
@click.option("--resume", is_flag=True,
              help="Continue from RUN/checkpoints/last with the run's saved settings (RUN/train_config.json; "
                   "SHARDS may be left out), bit for bit when no option is given. Options may change "
                   f"{', '.join('--' + f.replace('_', '-') for f in RESUME_CHANGEABLE)} (recorded in the run's "
                   "lineage); any other is refused: start a new run with --recipe RUN/train_config.json and the option.")
@click.option("--overwrite", is_flag=True, help="Discard the run's checkpoints and metrics and start over "
              "(with --resume: discard the checkpoints after the resumed one).")
@click.option("--new-data", "new_data", is_flag=True,
              help="With --resume: continue on voxels other than the run's (same data contract, e.g. fine-tuning); "
                   "the checkpoints record it.")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def train_command(shards, recipe, out, resume, overwrite, new_data, progress, **options) -> None:
    """Train PerAct on a voxels artifact, or a baseline (--method) on a frames artifact (DDP: torchrun)."""



    try:
        given = given_options(TrainConfig, options)
        # the method preset's optimiser and targets, overridden where an option is given
        overrides = {"optimizer": given_options(Optimizer, options), "targets": given_options(Targets, options)}
        recipe_given = click.get_current_context().get_parameter_source("recipe") == ParameterSource.COMMANDLINE
        if resume and not recipe_given:
            base = run_train_config(out)      # the run's own settings (their overrides in the checkpoint)
        else:
            r = load_recipe(recipe)
            base = r.train
            overrides = {g: {**r.method_overrides.get(g, {}), **v} for g, v in overrides.items()}
        if shards is None:
            if not resume:
                raise ArtifactError("missing SHARDS: pass the voxels artifact (a frames artifact for a baseline) "
                                    "to train on (peract train SHARDS --out RUN)")
            shards = run_shards(out)
            if shards is None:
                raise ArtifactError(f"{out} does not say which data it was trained on; pass SHARDS")
        start = time.perf_counter()
        row = train(shards, out, apply_options(base, given), method_overrides=overrides, resume=resume,
                    overwrite=overwrite, new_data=new_data, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    if row:
        extra = (f", translation within 1 voxel {row['acc_trans_1vox']:.2f}" if "acc_trans_1vox" in row else
                 f", position error {row['pos_err_cm']:.1f} cm" if "pos_err_cm" in row else "")
        click.echo(f"step {row['step']}: loss {row['loss']:.4f}{extra}")
    click.echo(f"wrote {os.path.join(out, 'checkpoints', 'last')} in {time.perf_counter() - start:.1f} s")


@cli.command("eval")
@click.option("--run", "run_dir", type=click.Path(), default=None,
              help="Validate every checkpoint of this run and mark the best as RUN/best.")
@click.option("--checkpoint", type=click.Path(), default=None, help="Evaluate one checkpoint (e.g. RUN/best).")
@_recipe_option
@config_options(EvalConfig)
@click.option("--out", type=click.Path(), default=None,
              help="With --checkpoint: results folder (default RUN/eval/SPLIT); --run always writes RUN/eval/SPLIT.")
@click.option("--overwrite", is_flag=True, help="With --checkpoint: replace the results already in the results folder.")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="With --checkpoint: also write a Rerun recording of every step of every episode to this .rrd "
                   "(cameras, voxels, Q-map, action, outcome; replaced when complete). Needs --workers 1.")
@click.option("--record-top-k", "record_top_k", type=int, default=1000, show_default=True,
              help="With --record: Q-map voxels logged per step (the most probable).")
@click.option("--progress/--no-progress", default=True, help="Show progress bars.")
def eval_command(run_dir, checkpoint, recipe, out, overwrite, record, record_top_k, progress, **options) -> None:
    """Closed-loop evaluation: --run validates all checkpoints, --checkpoint tests one. Episodes
    default to the recipe's val_episodes / test_episodes for the split."""


    try:
        if (run_dir is None) == (checkpoint is None):
            raise ArtifactError("pass exactly one of --run RUN (validate every checkpoint) or --checkpoint CKPT")
        if run_dir is not None and record is not None:
            raise ArtifactError("--record works with --checkpoint CKPT (one checkpoint), not with --run")
        if run_dir is not None and out is not None:
            raise ArtifactError(f"--out works with --checkpoint CKPT; --run writes its validation to "
                                f"{os.path.join(run_dir, 'eval', 'SPLIT')}")
        if run_dir is not None and overwrite:
            raise ArtifactError("--overwrite works with --checkpoint CKPT; --run re-evaluates only what changed")
        r = load_recipe(recipe)
        given = given_options(EvalConfig, options)
        config = apply_options(r.eval, given)
        if "episodes" not in given:
            config = dataclasses.replace(config, episodes=r.val_episodes if config.split == "val" else r.test_episodes)
        if record is not None and "workers" not in given:
            config = dataclasses.replace(config, workers=1)   # a recording runs the episodes in this process
        if run_dir is not None:
            scores = validate_run(run_dir, config, progress=progress)
            for name, score in scores.items():
                click.echo(f"{name}  {score:6.1f} %")
            click.echo(f"best: {max(scores, key=lambda n: (scores[n], n))} -> {os.path.join(run_dir, 'best')}")
            return
        recording = None
        if record is not None:
            from stages.view import EvalRecording  # noqa: PLC0415 - rerun only where a recording is made

            recording = EvalRecording(record, top_k=record_top_k)  # checks the path before any work

        name = method_title(method_of(checkpoint), config.no_language)
        out = out or os.path.join(run_dir_of(checkpoint), "eval", config.split + ("-nolang" if config.no_language else ""))
        res = evaluate_test_split(checkpoint, config, out, progress=progress, name=name, recording=recording,
                                  overwrite=overwrite)
        click.echo(results_table(res, name))
        click.echo(f"wrote {os.path.join(out, 'results.json')} and results.md ({res['aggregated']['episodes']} "
                   f"episode(s) in {res['wall_s']:.1f} s on {res['config']['device']})")
        if res.get("recording"):
            rec = res["recording"]
            click.echo(f"wrote {record} ({rec['bytes'] / 1e6:.1f} MB, {rec['episodes']} episode(s), "
                       f"{rec['steps']} step(s)); open it with: rerun {record}")
    except ArtifactError as e:
        raise _fail(e) from None


@cli.command()
@_recipe_option
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Folder for all artifacts.")
@click.option("--method", default=None,
              help="Train this method instead of the recipe's (a baseline trains into OUT/run-METHOD beside OUT/run).")
@click.option("--progress/--no-progress", default=True, help="Show progress bars.")
def pipeline(recipe, out, method, progress) -> None:
    """Run the whole chain from a recipe; finished stages are skipped on a rerun."""


    try:
        r = load_recipe(recipe)
        if method is not None:
            r = dataclasses.replace(r, train=dataclasses.replace(r.train, method=method))
        report = run_pipeline(r, out, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    m = r.train.method
    run = os.path.join(out, "run" if m == "peract" else f"run-{m}")
    click.echo(f"\nbest checkpoint: {os.path.join(run, 'best')}; this report: {os.path.join(out, report_name(m))}\n")
    click.echo(report_text(r, report))


@cli.command()
@click.argument("demos", type=click.Path())
@click.argument("keyframes", type=click.Path())
@_recipe_option
@config_options(VoxelizeConfig)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def voxelize(demos, keyframes, recipe, out, overwrite, progress, **options) -> None:
    """Voxelize the keyframe samples of DEMOS (KEYFRAMES from `peract keyframe`) into training
    shards; the grid follows the recipe's model unless --voxel-size / --patch-size say otherwise."""

    try:
        config = apply_options(load_recipe(recipe).voxelize, given_options(VoxelizeConfig, options))
        manifest = voxelize_demos(demos, keyframes, out, config, overwrite=overwrite, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_voxelize_summary(manifest, out))


@cli.command()
@click.argument("demos", type=click.Path())
@click.argument("keyframes", type=click.Path())
@_recipe_option
@config_options(FramesConfig)
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
def frames(demos, keyframes, recipe, out, overwrite, **options) -> None:
    """Store the keyframe samples of DEMOS with their input frames' camera images: the training data
    of the baselines (train --method image_bc_cnn|image_bc_vit|c2farm_bc)."""

    try:
        config = apply_options(load_recipe(recipe).frames, given_options(FramesConfig, options))
        manifest = extract_frames(demos, keyframes, out, config, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_frames_summary(manifest, out))


@cli.command()
@click.argument("artifact", metavar="DEMOS|SHARDS", type=click.Path())
@click.option("--episode", type=int, default=0, show_default=True,
              help="Demos: episode to show (counted among --task's episodes when given).")
@click.option("--task", default=None, help="Demos: pick the episode among this task's episodes.")
@click.option("--keyframes", type=click.Path(), default=None,
              help="Demos: their keyframes artifact (`peract keyframe`), to mark keyframes and the next target.")
@click.option("--sample", type=int, default=None, help="Shards (`peract voxelize` output): sample to show [0].")
@click.option("--frame", type=int, default=None,
              help="Demos with --checkpoint: frame of the episode the model acts on [0].")
@click.option("--augmented", is_flag=True, help="Shards: show the training-time SE(3) augmentation beside the original.")
@click.option("--seed", type=int, default=0, show_default=True, help="Shards: seed of --augmented.")
@click.option("--save", type=click.Path(dir_okay=False), default=None,
              help="Write the recording to this .rrd file (default without --spawn/--connect: "
                   "<demos>-<task>-ep<i>.rrd or <shards>-sample<i>.rrd in the current folder).")
@click.option("--spawn", is_flag=True, help="Start a Rerun viewer and stream to it (needs a display).")
@click.option("--connect", metavar="ADDR", default=None,
              help="Stream to a running Rerun viewer: host:port or rerun+http://host:port/proxy.")
@click.option("--images/--no-images", default=True, show_default=True,
              help="Demos: log the camera images (most of the file).")
@click.option("--points/--no-points", default=True, show_default=True, help="Demos: log the fused point cloud.")
@click.option("--point-stride", "point_stride", type=int, default=1, show_default=True,
              help="Demos: keep every n-th pixel per image axis in the point cloud.")
@click.option("--checkpoint", type=click.Path(), default=None,
              help="Run this checkpoint (RUN, RUN/best, a step folder) on the shards sample or demo frame and show its Q-map, "
                   "predicted action and rotation/gripper/collide distributions.")
@click.option("--top-k", "top_k", type=int, default=1000, show_default=True,
              help="With --checkpoint: Q-map voxels shown (the most probable).")
@click.option("--overwrite", is_flag=True, help="Replace an existing .rrd file.")
def view(artifact, episode, task, keyframes, sample, frame, augmented, seed, save, spawn, connect, images, points,
         point_stride, checkpoint, top_k, overwrite) -> None:
    """Show a demo episode (cameras, fused point cloud, gripper, trajectory, keyframes) or a training
    sample (voxels, target; with --checkpoint the model's prediction) in Rerun; by default writes an
    .rrd file to open with `rerun FILE`."""
    from stages.view import ViewConfig, format_view_summary, view_artifact  # noqa: PLC0415 - rerun, only for view

    try:
        config = ViewConfig(episode=episode, task=task, images=images, points=points, point_stride=point_stride)
        summary = view_artifact(artifact, sample=sample, frame=frame, augmented=augmented, seed=seed, keyframes=keyframes,
                                config=config, checkpoint=checkpoint, top_k=top_k, save=save, spawn=spawn,
                                connect=connect, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_view_summary(summary))


def main() -> None:  # pragma: no cover
    cli(prog_name="peract")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
