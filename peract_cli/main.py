"""The ``peract`` command line. This layer only parses options and calls the stages; every check
lives in the stage functions, whose ArtifactErrors become one-line ``Error: ...`` messages."""
from __future__ import annotations

import json
import os
import sys

import click

from peract_data.errors import ArtifactError


def _fail(e: Exception) -> "click.ClickException":
    return click.ClickException(str(e).splitlines()[0] if str(e) else type(e).__name__)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="peract", prog_name="peract")
def cli() -> None:
    """PerAct on PyBullet: one verb per stage, every output an artifact folder with a manifest."""


@cli.command()
@click.option("--tasks", required=True, help="Comma-separated task names, or 'all'.")
@click.option("--episodes", required=True, type=int, help="Successful episodes per task (>= 1).")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True,
              help="Seed range to draw from (disjoint per split).")
@click.option("--seed", type=int, default=0, show_default=True, help="Base seed inside the split's range.")
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (spawn).")
@click.option("--shard", default="0/1", show_default=True, help="i/n: record episode indices with index % n == i.")
@click.option("--max-attempts", "max_attempts", type=int, default=10, show_default=True,
              help="Seeds tried per episode before failing.")
@click.option("--image-size", "image_size", type=int, default=128, show_default=True, help="Camera image size (pixels).")
@click.option("--variations", type=click.Choice(["seeded", "balanced"]), default="seeded", show_default=True,
              help="seeded: each episode's variation from its seed; balanced: every variation, dealt out evenly.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--resume", is_flag=True, help="Continue an interrupted run of the same command.")
@click.option("--recorder", default=None, hidden=True,
              help="module:function recording one demo (default peract_data.sim.recorder:record_demo).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def generate(tasks, episodes, split, seed, out, workers, shard, max_attempts, image_size, variations, overwrite,
             resume, recorder, progress) -> None:
    """Record oracle demonstrations into a demos artifact."""
    from stages.generate import (  # noqa: PLC0415 - keep `peract --help` fast
        GenerateConfig, format_summary, generate_demos, parse_shard, tasks_from_spec,
    )
    try:
        shard_t = parse_shard(shard)
        task_list = tasks_from_spec(tasks, recorder)
        config = GenerateConfig(tasks=task_list, episodes=episodes, split=split, seed=seed, workers=workers,
                                shard=shard_t, max_attempts_per_episode=max_attempts, image_size=image_size,
                                variations=variations)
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
    """Describe an artifact: kind, content id, config, and per-kind contents."""
    from stages.info import format_info, info as info_fn  # noqa: PLC0415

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
    from stages.generate import format_summary, merge_demos  # noqa: PLC0415

    try:
        manifest = merge_demos(list(paths), out, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_summary(manifest, out))


@cli.command("tasks")
@click.option("--json", "as_json", is_flag=True, help="Print the list as JSON.")
def tasks_command(as_json) -> None:
    """List the task suite: name, number of variations, language template."""
    from peract_data.tasks import TASKS  # noqa: PLC0415

    rows = [{"name": n, "variations": t.num_variations, "template": t.template, "example": t().goal(0)}
            for n, t in TASKS.items()]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    width = max(len(r["name"]) for r in rows)
    click.echo(f"{'task':{width}s}  variations  template")
    for r in rows:
        click.echo(f"{r['name']:{width}s}  {r['variations']:10d}  {r['template']}")


@cli.command()
@click.argument("demos", type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--velocity-threshold", type=float, default=0.1, show_default=True,
              help="Joint speed (rad/s) under which the arm counts as stopped.")
@click.option("--refractory-frames", type=int, default=4, show_default=True,
              help="Frames after a keyframe in which no stop is detected.")
@click.option("--every-n", type=int, default=10, show_default=True,
              help="Demo augmentation: also pair every n-th frame with the next keyframe (0 = off).")
@click.option("--augment-min-gap", type=int, default=0, show_default=True,
              help="Demo augmentation skips frames fewer than this many frames before their keyframe (0 = the paper).")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
def keyframe(demos, out, velocity_threshold, refractory_frames, every_n, augment_min_gap, overwrite) -> None:
    """Extract keyframes and training samples from a demos artifact."""
    from stages.keyframe import KeyframeStageConfig, extract_keyframes, format_keyframe_summary  # noqa: PLC0415

    try:
        config = KeyframeStageConfig(velocity_threshold, refractory_frames, every_n, augment_min_gap=augment_min_gap)
        manifest = extract_keyframes(demos, out, config, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_keyframe_summary(manifest))


@cli.command("train")
@click.argument("shards", type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Run folder.")
@click.option("--preset", default="cpu", show_default=True, help="Model preset: smoke, cpu, cpu_large, paper, reference.")
@click.option("--iterations", type=int, default=2000, show_default=True, help="Total optimiser steps.")
@click.option("--batch-size", type=int, default=4, show_default=True, help="Samples per step (per process).")
@click.option("--lr", type=float, default=5e-4, show_default=True, help="LAMB learning rate.")
@click.option("--lr-schedule", default="constant", show_default=True,
              help="constant (the paper's code), cosine (decays to 0 at the last step) or wsd (constant, then linear to 0 over the last quarter).")
@click.option("--checkpoint-every", type=int, default=500, show_default=True, help="Steps between checkpoints.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--augment/--no-augment", default=True, show_default=True, help="On-the-fly SE(3) augmentation.")
@click.option("--augment-translation", type=float, default=0.125, show_default=True, help="Augmentation: +- metres per axis.")
@click.option("--augment-yaw", type=float, default=45.0, show_default=True, help="Augmentation: +- degrees of yaw (5-degree steps).")
@click.option("--trans-label-sigma", type=float, default=0.0, show_default=True,
              help="Gaussian translation target, std in voxels (0 = one-hot, the paper's).")
@click.option("--rot-label-sigma", type=float, default=0.0, show_default=True,
              help="Circular Gaussian rotation target, std in bins (0 = one-hot, the paper's).")
@click.option("--subvoxel-targets", is_flag=True,
              help="Centre the Gaussian translation target on the continuous position; the agent then acts within its argmax voxel (needs --trans-label-sigma).")
@click.option("--no-language", is_flag=True, help="Zero the language features (the w/o-language ablation).")
@click.option("--bf16", is_flag=True, help="bfloat16 autocast on CPU: 2x faster where the CPU has native bf16 (AVX512-BF16, AMX), 2x slower elsewhere.")
@click.option("--threads", type=int, default=0, help="torch threads (0 = torch's default).")
@click.option("--resume", is_flag=True, help="Continue from RUN/checkpoints/last, bit for bit.")
@click.option("--overwrite", is_flag=True, help="Discard the run's checkpoints and metrics and start over.")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def train_command(shards, out, preset, iterations, batch_size, lr, lr_schedule, checkpoint_every, seed, augment,
                  augment_translation, augment_yaw, trans_label_sigma, rot_label_sigma, subvoxel_targets, no_language,
                  bf16, threads, resume, overwrite, progress) -> None:
    """Train the PerAct agent on a voxels artifact (DDP: launch with torchrun)."""
    from stages.train import TrainConfig, train  # noqa: PLC0415

    try:
        row = train(shards, out, TrainConfig(preset=preset, iterations=iterations, batch_size=batch_size, lr=lr, lr_schedule=lr_schedule,
                                             checkpoint_every=checkpoint_every, seed=seed, augment=augment,
                                             augment_translation=augment_translation,
                                             augment_yaw_degrees=augment_yaw, trans_label_sigma=trans_label_sigma,
                                             rot_label_sigma=rot_label_sigma, subvoxel_targets=subvoxel_targets,
                                             no_language=no_language, bf16=bf16,
                                             threads=threads),
                    resume=resume, overwrite=overwrite, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    if row:
        click.echo(f"step {row['step']}: loss {row['loss']:.4f}, translation within 1 voxel {row['acc_trans_1vox']:.2f}")


@cli.command("eval")
@click.option("--run", "run_dir", type=click.Path(), default=None,
              help="Validate every checkpoint of this run and mark the best as RUN/best.")
@click.option("--checkpoint", type=click.Path(), default=None, help="Evaluate one checkpoint (e.g. RUN/best).")
@click.option("--split", type=click.Choice(["val", "test"]), default="val", show_default=True)
@click.option("--episodes", type=int, default=25, show_default=True, help="Episodes per task.")
@click.option("--tasks", default="", help="Comma-separated tasks (default: the checkpoint's).")
@click.option("--max-steps", type=int, default=25, show_default=True, help="Actions per episode.")
@click.option("--seed", type=int, default=0, show_default=True, help="Base seed inside the split's range.")
@click.option("--workers", type=int, default=1, show_default=True)
@click.option("--shard", default="0/1", show_default=True, help="i/n: episode indices with index % n == i.")
@click.option("--no-language", is_flag=True, help="Neutral goal features (the w/o-language ablation).")
@click.option("--out", type=click.Path(), default=None, help="With --checkpoint: results folder (default RUN/eval/SPLIT).")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="With --checkpoint: also write a Rerun recording of every step of every episode to this .rrd "
                   "(cameras, voxels, Q-map, action, outcome; replaced when complete). Needs --workers 1.")
@click.option("--record-top-k", "record_top_k", type=int, default=1000, show_default=True,
              help="With --record: Q-map voxels logged per step (the most probable).")
@click.option("--progress/--no-progress", default=True)
def eval_command(run_dir, checkpoint, split, episodes, tasks, max_steps, seed, workers, shard, no_language, out,
                 record, record_top_k, progress) -> None:
    """Closed-loop evaluation: --run validates all checkpoints, --checkpoint tests one."""
    from stages.evaluate import EvalConfig, results_table, run_dir_of, evaluate_test_split, validate_run  # noqa: PLC0415
    from stages.generate import parse_shard  # noqa: PLC0415

    try:
        if (run_dir is None) == (checkpoint is None):
            raise ArtifactError("pass exactly one of --run RUN (validate every checkpoint) or --checkpoint CKPT")
        config = EvalConfig(split=split, episodes=episodes, tasks=tuple(t for t in tasks.split(",") if t),
                            max_steps=max_steps, seed=seed, no_language=no_language, workers=workers,
                            shard=parse_shard(shard))
        if run_dir is not None and record is not None:
            raise ArtifactError("--record works with --checkpoint CKPT (one checkpoint), not with --run")
        if run_dir is not None:
            scores = validate_run(run_dir, config, progress=progress)
            for name, score in scores.items():
                click.echo(f"{name}  {score:6.1f} %")
            click.echo(f"best: {max(scores, key=lambda n: (scores[n], n))} -> {os.path.join(run_dir, 'best')}")
        else:
            suffix = "-nolang" if no_language else ""
            out = out or os.path.join(run_dir_of(checkpoint), "eval", split + suffix)
            res = evaluate_test_split(checkpoint, config, out, progress=progress,
                                  name="PerAct w/o Lang" if no_language else "PerAct (peract)",
                                  record=record, record_top_k=record_top_k)
            click.echo(results_table(res, "PerAct w/o Lang" if no_language else "PerAct (peract)"))
            click.echo(f"wrote {os.path.join(out, 'results.json')} and results.md")
            if res.get("recording"):
                r = res["recording"]
                click.echo(f"wrote {r['path']} ({r['bytes'] / 1e6:.1f} MB, {r['episodes']} episode(s), "
                           f"{r['steps']} step(s)); open it with: rerun {r['path']}")
    except ArtifactError as e:
        raise _fail(e) from None


@cli.command()
@click.option("--preset", default="default", show_default=True, help="A preset in stages/presets/.")
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Folder for all artifacts.")
@click.option("--progress/--no-progress", default=True, help="Show progress bars.")
def pipeline(preset, out, progress) -> None:
    """Run the whole chain from a preset; finished stages are skipped on a rerun."""
    from stages.evaluate import results_table  # noqa: PLC0415
    from stages.pipeline import load_preset, run_pipeline  # noqa: PLC0415

    try:
        report = run_pipeline(load_preset(preset), out, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(f"\ntest success (%), best checkpoint ({os.path.join(out, 'run', 'best')}):")
    click.echo(results_table(report["test"], "PerAct (peract)", ("PerAct w/o Lang", report["test_no_language"])))
    click.echo("stage times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in report["timings"].items()))


@cli.command()
@click.argument("demos", type=click.Path())
@click.argument("keyframes", type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Output artifact folder.")
@click.option("--voxel-size", "voxel_size", type=int, default=100, show_default=True,
              help="Voxels per axis over the scene bounds (a multiple of --patch-size).")
@click.option("--augment-copies", "augment_copies", type=int, default=0, show_default=True,
              help="SE(3)-augmented copies stored per sample.")
@click.option("--shard-size", "shard_size", type=int, default=512, show_default=True,
              help="Samples per chunk of the per-sample columns.")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (spawn), over episodes.")
@click.option("--language-encoder", "language_encoder", default="minilm", show_default=True,
              help="minilm, hash, hash:DIM or clip:PATH.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the augmented copies.")
@click.option("--patch-size", "patch_size", type=int, default=5, show_default=True,
              help="The model's patch size (checked against --voxel-size).")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def voxelize(demos, keyframes, out, voxel_size, augment_copies, shard_size, workers, language_encoder, seed,
             patch_size, overwrite, progress) -> None:
    """Voxelize the keyframe samples of DEMOS (KEYFRAMES from `peract keyframe`) into training shards."""
    from stages.voxelize import VoxelizeConfig, format_voxelize_summary, voxelize_demos  # noqa: PLC0415

    try:
        config = VoxelizeConfig(voxel_size=voxel_size, augment_copies=augment_copies, shard_size=shard_size,
                                workers=workers, language_encoder=language_encoder, seed=seed,
                                patch_size=patch_size)
        manifest = voxelize_demos(demos, keyframes, out, config, overwrite=overwrite, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_voxelize_summary(manifest, out))


@cli.command()
@click.argument("artifact", metavar="DEMOS|SHARDS", type=click.Path())
@click.option("--episode", type=int, default=0, show_default=True,
              help="Demos: episode to show (counted among --task's episodes when given).")
@click.option("--task", default=None, help="Demos: pick the episode among this task's episodes.")
@click.option("--keyframes", type=click.Path(), default=None,
              help="Demos: their keyframes artifact (`peract keyframe`), to mark keyframes and the next target.")
@click.option("--sample", type=int, default=None,
              help="Shards (`peract voxelize` output): sample to show [0]; demos with --checkpoint: frame of the episode.")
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
def view(artifact, episode, task, keyframes, sample, augmented, seed, save, spawn, connect, images, points,
         point_stride, checkpoint, top_k, overwrite) -> None:
    """Show a demo episode (cameras, fused point cloud, gripper, trajectory, keyframes) or a training
    sample (voxels, target; with --checkpoint the model's prediction) in Rerun; by default writes an
    .rrd file to open with `rerun FILE`."""
    from stages.view import ViewConfig, format_view_summary, view_artifact  # noqa: PLC0415

    try:
        config = ViewConfig(episode=episode, task=task, images=images, points=points, point_stride=point_stride)
        summary = view_artifact(artifact, sample=sample, augmented=augmented, seed=seed, keyframes=keyframes,
                                config=config, checkpoint=checkpoint, top_k=top_k, save=save, spawn=spawn,
                                connect=connect, overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_view_summary(summary))


def main() -> None:  # pragma: no cover
    cli(prog_name="peract")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
