"""Demo-generation throughput and where the time goes.

    python bench/generate.py --tasks all --episodes 10 --workers 2

Part 1 (one process, a few demos per task): the fraction of time spent in rendering, physics,
IK and planning, measured by wrapping those functions with exclusive timers; once per
``--robot-meshes`` variant (``SimConfig.robot_visual_meshes``), with the rendering-time ratio
against the first.
Part 2: the real ``generate`` stage with ``--workers`` processes: demos/min and frames/s.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections import defaultdict

import pybullet as p


class ExclusiveTimers:
    """Wall time per category, excluding time spent in nested timed calls."""

    def __init__(self):
        self.total = defaultdict(float)
        self.stack: list[list] = []

    def wrap(self, category: str, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            self.stack.append([category, 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                _, nested = self.stack.pop()
                elapsed = time.perf_counter() - start
                self.total[category] += elapsed - nested
                if self.stack:
                    self.stack[-1][1] += elapsed
        return timed


def profile(tasks: list[str], episodes: int, image_size: int, robot_meshes: str = "collision") -> dict:
    import peract_data.sim.cameras as cameras
    import peract_data.sim.executor as executor
    import peract_data.sim.kinematics as kinematics
    import peract_data.sim.world as world

    timers = ExclusiveTimers()
    originals = (world.p, cameras.CameraRig.render, kinematics.PandaKinematics.ik, executor.plan_joint_path,
                 executor.cartesian_path)
    world.p = _PatchedPybullet(timers)
    cameras.CameraRig.render = timers.wrap("rendering", cameras.CameraRig.render)
    kinematics.PandaKinematics.ik = timers.wrap("ik", kinematics.PandaKinematics.ik)
    executor.plan_joint_path = timers.wrap("planning", executor.plan_joint_path)
    executor.cartesian_path = timers.wrap("planning", executor.cartesian_path)
    try:
        return _profiled_demos(tasks, episodes, image_size, robot_meshes, timers)
    finally:
        (world.p, cameras.CameraRig.render, kinematics.PandaKinematics.ik, executor.plan_joint_path,
         executor.cartesian_path) = originals


def _profiled_demos(tasks, episodes, image_size, robot_meshes, timers) -> dict:
    from peract_data.errors import DemoFailure
    from peract_data.episodes import record_demo
    from peract_data.sim.world import SimConfig

    frames = demos = 0
    start = time.perf_counter()
    for task in tasks:
        for seed in range(episodes):
            try:
                ep = record_demo(task, seed, image_size=image_size,
                                 sim_config=SimConfig(image_size=image_size, robot_visual_meshes=robot_meshes))
            except DemoFailure:
                continue
            demos += 1
            frames += ep.num_frames
    wall = time.perf_counter() - start
    print(f"profile: {demos} demos, {frames} frames in {wall:.1f} s (1 process, {image_size}px, "
          f"robot drawn with its {robot_meshes} meshes)")
    accounted = 0.0
    for cat in ("rendering", "physics", "ik", "planning"):
        accounted += timers.total[cat]
        print(f"  {cat:10s} {timers.total[cat]:7.1f} s  {timers.total[cat] / wall:6.1%}")
    print(f"  {'other':10s} {wall - accounted:7.1f} s  {(wall - accounted) / wall:6.1%}")
    return {"wall": wall, "frames": frames, **timers.total}


class _PatchedPybullet:
    """pybullet with stepSimulation timed as physics (the world module's view of it)."""

    def __init__(self, timers):
        self._step = timers.wrap("physics", p.stepSimulation)

    def __getattr__(self, name):
        return self._step if name == "stepSimulation" else getattr(p, name)


def throughput(tasks: list[str], episodes: int, workers: int, image_size: int) -> None:
    from stages.generate import GenerateConfig, generate_demos

    out = tempfile.mkdtemp(prefix="peract-bench-")
    try:
        cfg = GenerateConfig(tasks=tuple(tasks), episodes=episodes, split="train", seed=0, workers=workers,
                             image_size=image_size)
        start = time.perf_counter()
        generate_demos(cfg, f"{out}/demos")
        wall = time.perf_counter() - start
        from peract_data.storage import read_manifest

        summary = read_manifest(f"{out}/demos")["summary"]
        n = sum(t["episodes"] for t in summary["tasks"].values())
        frames = sum(t["frames"] for t in summary["tasks"].values())
        print(f"generate: {n} demos ({len(tasks)} tasks x {episodes}), {frames} frames, workers={workers}: "
              f"{wall:.1f} s = {n / wall * 60:.1f} demos/min, {frames / wall:.1f} frames/s")
        for name, t in summary["tasks"].items():
            print(f"  {name:32s} stored {t['episodes']:3d} attempts {t['attempts']:3d} frames {t['frames']:5d}")
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    from peract_data.tasks import TASKS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--episodes", type=int, default=10, help="per task, for the throughput run")
    ap.add_argument("--profile-episodes", type=int, default=2, help="per task, for the time breakdown")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--robot-meshes", default="visual,collision",
                    help="comma-separated SimConfig.robot_visual_meshes variants to profile")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args()
    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    variants = args.robot_meshes.split(",")
    runs = {v: profile(tasks, args.profile_episodes, args.image_size, v) for v in variants}
    base = runs[variants[0]]
    for v in variants[1:]:
        r = runs[v]
        print(f"{v} vs {variants[0]} meshes: rendering per frame {base['rendering'] / base['frames'] * 1e3:.1f} -> "
              f"{r['rendering'] / r['frames'] * 1e3:.1f} ms ({base['rendering'] / base['frames'] / (r['rendering'] / r['frames']):.2f}x), "
              f"whole demo {base['wall'] / base['frames'] / (r['wall'] / r['frames']):.2f}x")
    if not args.skip_throughput:
        throughput(tasks, args.episodes, args.workers, args.image_size)


if __name__ == "__main__":
    main()
