"""Rerun logging cost: a 100^3 voxel sample as Boxes3D, a translation Q-map's top-k, and the
`peract view` demo recording.

    python bench/view.py                          # records one slide_block demo at 128 px first
    python bench/view.py --demos runs/demos       # or view an existing demos artifact
    python bench/view.py --image-size 64 --voxels 24000 --voxel-frames 10
    python bench/view.py --no-demo --top-k 1000     # parts 1 and 1b only (no simulator)

Part 1 (synthetic, no simulator): ``--voxels`` occupied voxels of a ``--voxel-size``^3 grid over
SCENE_BOUNDS (a table layer plus a few boxes, random colours), logged ``--voxel-frames`` times
with ``visualize.log_voxels`` into an .rrd: time per log call and file bytes per voxel frame.
Part 1b: a random ``--voxel-size``^3 Q-map logged with ``visualize.log_q_map`` (softmax over all
voxels, top ``--top-k``) plus the rotation / gripper / collide ``BarChart``s
(``log_action_distributions``), as ``peract view --checkpoint`` and ``peract eval --record`` do each
step: time per call and bytes per frame.
Part 2: ``stages.view.view_demos`` on one episode with the default options and with parts turned
off: seconds and .rrd bytes per demo frame.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from peract_data import visualize as viz
from peract_data.scene import SCENE_BOUNDS
from peract_data.voxels import unflatten_index


def synthetic_occupancy(n: int, V: int, seed: int = 0) -> np.ndarray:
    """(n, 3) distinct voxel indices: ~60 % a two-voxel-thick table top, the rest box surfaces."""
    rng = np.random.default_rng(seed)
    z0 = int(round(0.05 / 1.0 * V))  # the table surface: 5 cm above the grid's floor
    table = [(i, j, k) for k in (z0 - 1, z0) for i in range(int(0.05 * V), int(0.95 * V))
             for j in range(int(0.05 * V), int(0.95 * V))]
    table = np.asarray(table, np.int64)
    table = table[rng.permutation(len(table))[: int(n * 0.6)]]
    rest = rng.integers([int(0.2 * V), int(0.2 * V), z0], [int(0.8 * V), int(0.8 * V), int(0.5 * V)], (4 * n, 3))
    flat = np.unique(np.concatenate([table, rest]) @ np.array([V * V, V, 1]))
    flat = flat[rng.permutation(len(flat))[:n]]
    return unflatten_index(np.sort(flat), V)


def empty_and_new_recording(tmp: Path, name: str):
    """(bytes of an empty .rrd, the path of a new one named ``name``, its recording): what a
    benchmark logs is measured as the new file's size beyond the empty one's."""
    empty = tmp / f"empty-{name}.rrd"
    rec = viz.new_recording("bench")
    viz.attach_sinks(rec, save=empty)
    rec.disconnect()
    path = tmp / f"{name}.rrd"
    rec = viz.new_recording("bench")
    viz.attach_sinks(rec, save=path)
    return empty.stat().st_size, path, rec


def bench_voxels(V: int, n: int, frames: int, tmp: Path) -> None:
    idx = synthetic_occupancy(n, V)
    colors = np.random.default_rng(1).integers(0, 256, (len(idx), 3)).astype(np.uint8)
    empty_bytes, path, rec = empty_and_new_recording(tmp, "voxels")
    ts = []
    for f in range(frames):
        rec.set_time("frame", sequence=f)
        t = time.perf_counter()
        viz.log_voxels(rec, viz.VOXELS, idx, colors, V, SCENE_BOUNDS)
        ts.append(time.perf_counter() - t)
    t = time.perf_counter()
    rec.flush()
    rec.disconnect()
    t_flush = time.perf_counter() - t
    per_frame = (path.stat().st_size - empty_bytes) / frames
    print(f"voxels: {len(idx)} occupied of {V}^3, {frames} frames: log_voxels median {np.median(ts) * 1e3:.1f} ms "
          f"(min {np.min(ts) * 1e3:.1f}), flush+close {t_flush * 1e3:.0f} ms for all; "
          f"{per_frame / 1e6:.3f} MB per voxel frame ({per_frame / len(idx):.1f} B/voxel)")


def bench_q_map(V: int, k: int, frames: int, tmp: Path) -> None:
    rng = np.random.default_rng(2)
    qs = [rng.normal(size=(V, V, V)).astype(np.float32) for _ in range(min(frames, 2))]
    rot, grip, col = rng.normal(size=(3, 72)), rng.normal(size=2), rng.normal(size=2)
    empty_bytes, path, rec = empty_and_new_recording(tmp, "q_map")
    tq, tb = [], []
    for f in range(frames):
        rec.set_time("step", sequence=f)
        t = time.perf_counter()
        viz.log_q_map(rec, viz.Q_MAP, qs[f % len(qs)], SCENE_BOUNDS, k)
        tq.append(time.perf_counter() - t)
        t = time.perf_counter()
        viz.log_action_distributions(rec, viz.Q, rot, grip, col)
        tb.append(time.perf_counter() - t)
    rec.flush()
    rec.disconnect()
    per_frame = (path.stat().st_size - empty_bytes) / frames
    print(f"q-map: top {k} of {V}^3, {frames} frames: log_q_map median {np.median(tq) * 1e3:.1f} ms, "
          f"bar charts {np.median(tb) * 1e3:.1f} ms; {per_frame / 1e3:.1f} kB per frame "
          f"({per_frame / k:.1f} B per Q-map voxel, bar charts included)")


def bench_demo(demos: Path, tmp: Path) -> None:
    from stages.view import ViewConfig, view_demos

    base = ViewConfig()
    runs = [("default", base), ("--point-stride 2", replace(base, point_stride=2)),
            ("--no-points", replace(base, points=False)), ("--no-images", replace(base, images=False)),
            ("--no-images --no-points", replace(base, images=False, points=False))]
    for name, cfg in runs:
        out = tmp / "demo.rrd"
        t = time.perf_counter()
        s = view_demos(demos, save=out, config=cfg, overwrite=True)
        dt = time.perf_counter() - t
        n = s["frames"]
        print(f"demo {name:26s}: {n} frames at {s['image_size']} px, {s['points_per_frame']:6d} points/frame: "
              f"{dt / n * 1e3:6.1f} ms/frame, {s['bytes'] / n / 1e6:6.3f} MB/frame ({s['bytes'] / 1e6:.1f} MB total)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-size", type=int, default=100)
    ap.add_argument("--voxels", type=int, default=24000)
    ap.add_argument("--voxel-frames", type=int, default=5)
    ap.add_argument("--demos", type=Path, default=None, help="A demos artifact (default: record one demo)")
    ap.add_argument("--image-size", type=int, default=128, help="Image size of the recorded demo")
    ap.add_argument("--top-k", type=int, default=1000, help="Q-map voxels logged per frame")
    ap.add_argument("--no-demo", action="store_true", help="Skip part 2 (the demo recording)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_view_"))
    try:
        bench_voxels(args.voxel_size, args.voxels, args.voxel_frames, tmp)
        bench_q_map(args.voxel_size, args.top_k, args.voxel_frames, tmp)
        if args.no_demo:
            return
        demos = args.demos
        if demos is None:
            from stages.generate import GenerateConfig, generate_demos

            demos = tmp / "demos"
            t = time.perf_counter()
            generate_demos(GenerateConfig(tasks=("slide_block_to_color_target",), episodes=1, split="train",
                                          image_size=args.image_size), demos, progress=False)
            print(f"recorded one demo at {args.image_size} px in {time.perf_counter() - t:.1f} s")
        bench_demo(demos, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
