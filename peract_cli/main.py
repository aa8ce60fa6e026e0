"""The ``peract`` command line. This layer only parses options and calls the stages; every check
lives in the stage functions, whose ArtifactErrors become one-line ``Error: ...`` messages."""
from __future__ import annotations

import json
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
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
@click.option("--resume", is_flag=True, help="Continue an interrupted run of the same command.")
@click.option("--recorder", default=None, hidden=True,
              help="module:function recording one demo (default peract_data.sim.recorder:record_demo).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar.")
def generate(tasks, episodes, split, seed, out, workers, shard, max_attempts, image_size, overwrite, resume,
             recorder, progress) -> None:
    """Record oracle demonstrations into a demos artifact."""
    from stages.generate import (  # noqa: PLC0415 - keep `peract --help` fast
        GenerateConfig, format_summary, generate_demos, parse_shard, tasks_from_spec,
    )
    try:
        shard_t = parse_shard(shard)
        task_list = tasks_from_spec(tasks, recorder)
        config = GenerateConfig(tasks=task_list, episodes=episodes, split=split, seed=seed, workers=workers,
                                shard=shard_t, max_attempts_per_episode=max_attempts, image_size=image_size)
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
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (only once the new one is complete).")
def keyframe(demos, out, velocity_threshold, refractory_frames, every_n, overwrite) -> None:
    """Extract keyframes and training samples from a demos artifact."""
    from stages.keyframe import KeyframeStageConfig, extract_keyframes, format_keyframe_summary  # noqa: PLC0415

    try:
        manifest = extract_keyframes(demos, out, KeyframeStageConfig(velocity_threshold, refractory_frames, every_n),
                                     overwrite=overwrite)
    except ArtifactError as e:
        raise _fail(e) from None
    click.echo(format_keyframe_summary(manifest))


@cli.command()
@click.option("--preset", default="default", show_default=True, help="A preset in stages/presets/.")
@click.option("--out", required=True, type=click.Path(dir_okay=True, file_okay=False), help="Folder for all artifacts.")
@click.option("--progress/--no-progress", default=True, help="Show progress bars.")
def pipeline(preset, out, progress) -> None:
    """Run the whole chain from a preset; finished stages are skipped on a rerun."""
    from stages.pipeline import load_preset, run_pipeline  # noqa: PLC0415

    try:
        timings = run_pipeline(load_preset(preset), out, progress=progress)
    except ArtifactError as e:
        raise _fail(e) from None
    for stage, seconds in timings.items():
        click.echo(f"{stage:12s} {seconds:8.1f} s")


def main() -> None:  # pragma: no cover
    cli(prog_name="peract")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
