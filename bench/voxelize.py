"""Voxelization throughput against the NumPy ``np.add.at`` reference measured in the same run:
``voxelize_points`` (a fresh torch grid), ``VoxelGridBuffer`` (a reused grid: the compiled CPU
kernel, and its torch path), ``sparse_from_points``; and the size and densify time of the sparse
storage.

    python bench/voxelize.py                      # renders a tabletop scene with peract_data.sim
    python bench/voxelize.py --synthetic          # no PyBullet: a synthetic table + boxes cloud

One frame = 4 cameras x 128^2 = 65,536 points -> a 100^3 x 10 float32 grid (40 MB). Timings are the
median of ``--reps`` runs on ``--threads`` CPU threads (2 by default, like the target machine).
On a shared, loaded 2-core machine 2 threads can be far slower and noisier than 1 (every small op
waits for a descheduled OpenMP worker): compare with ``--threads 1``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from peract_data.scene import SCENE_BOUNDS
from peract_data.voxels import (
    CH_OCC, VoxelGridBuffer, densify_batch, points_from_cameras, sparse_from_points, to_sparse,
    voxelize_points, voxelize_points_numpy,
)


def render_scene(image_size: int):
    """4 RGB-D cameras of the PyBullet table with the robot and a few boxes."""
    from peract_data.sim.cameras import CameraRig
    from peract_data.sim.world import HAND_LINK, World

    world = World()
    try:
        boxes = [((0.03, 0.03, 0.03), (0.45, 0.10, 0.03), (0.9, 0.2, 0.2, 1)),
                 ((0.05, 0.02, 0.04), (0.55, -0.15, 0.04), (0.2, 0.8, 0.2, 1)),
                 ((0.08, 0.08, 0.005), (0.35, -0.05, 0.005), (0.2, 0.2, 0.9, 1)),
                 ((0.02, 0.02, 0.06), (0.65, 0.20, 0.06), (0.9, 0.9, 0.1, 1))]
        for i, (half, pos, rgba) in enumerate(boxes):
            world.add_box(f"box{i}", half, pos, rgba=rgba, mass=0.0)
        rig = CameraRig(world.client, image_size=image_size)
        images = rig.render(world.link_pose(HAND_LINK))
    finally:
        world.close()
    ims = list(images.values())
    rgb = np.stack([im.rgb for im in ims])[None]
    depth = np.stack([im.depth for im in ims])[None]
    K = np.stack([im.intrinsics for im in ims])[None]
    T = np.stack([im.extrinsics for im in ims])[None]
    return rgb, depth, K, T


def synthetic_points(n: int, seed: int = 0):
    """A table top, four boxes and some far background, as one frame of ``n`` points."""
    rng = np.random.default_rng(seed)
    parts = [(0.55, rng.uniform([0.0, -0.45, -0.002], [0.9, 0.45, 0.002], (int(n * 0.55), 3)))]
    for lo, hi in [([0.42, 0.07, 0.0], [0.48, 0.13, 0.06]), ([0.5, -0.17, 0], [0.6, -0.13, 0.08]),
                   ([0.27, -0.13, 0], [0.43, 0.03, 0.01]), ([0.63, 0.18, 0], [0.67, 0.22, 0.12])]:
        parts.append((0.08, rng.uniform(lo, hi, (int(n * 0.08), 3))))
    pts = np.concatenate([p for _, p in parts])
    pts = np.concatenate([pts, rng.uniform([-1, -2, -0.5], [3, 2, 2], (n - len(pts), 3))])
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return pts.astype(np.float32)[None], rgb[None]


def timeit(fn, reps: int, warmup: int = 1) -> tuple[float, float]:
    """(median, min) seconds over ``reps`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(np.min(ts))


def interleaved_ratio(slow, fast, fast_reps: int = 5) -> float:
    """Time one ``slow`` call and then ``fast_reps`` ``fast`` calls (median) back to back; return
    slow / fast."""
    t = time.perf_counter()
    slow()
    t_slow = time.perf_counter() - t
    ts = []
    for _ in range(fast_reps):
        t = time.perf_counter()
        fast()
        ts.append(time.perf_counter() - t)
    return t_slow / float(np.median(ts))


def ms(t: tuple[float, float]) -> str:
    return f"{t[0] * 1e3:7.2f} ms (min {t[1] * 1e3:6.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-size", type=int, default=100)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--threads", default="2,1", help="comma-separated torch thread counts to measure")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--numpy-reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--pairs", type=int, default=15, help="interleaved numpy/torch pairs for the ratio")
    ap.add_argument("--synthetic", action="store_true", help="skip PyBullet rendering")
    args = ap.parse_args()
    threads = [int(t) for t in str(args.threads).split(",") if t.strip()]
    torch.set_num_threads(threads[0])
    V, bounds = args.voxel_size, SCENE_BOUNDS

    pts_np, rgb_np, source = _scene(args)
    P = pts_np.shape[1]
    pts, rgbt = torch.from_numpy(pts_np), torch.from_numpy(np.ascontiguousarray(rgb_np))
    print(f"scene: {source}; {P} points -> {V}^3 x 10 grid; torch {torch.__version__}; "
          f"times are median (min) of {args.reps} torch / {args.numpy_reps} numpy runs")

    grid = voxelize_points(pts, rgbt, bounds, V)
    ref = voxelize_points_numpy(pts_np, rgb_np, bounds, V)
    print(f"torch vs numpy max |diff|: {np.abs(grid.numpy() - ref).max():.2e}")

    B = args.batch
    pts_b, rgb_b = pts.expand(B, -1, -1).contiguous(), rgbt.expand(B, -1, -1).contiguous()
    pts_bn, rgb_bn = np.repeat(pts_np, B, 0), np.repeat(rgb_np, B, 0)
    buf = torch.empty_like(grid)
    for th in threads:
        torch.set_num_threads(th)
        print(f"-- torch {th} thread(s); numpy measured right after, single-threaded")
        t_torch = timeit(lambda: voxelize_points(pts, rgbt, bounds, V), args.reps)
        t_np = timeit(lambda: voxelize_points_numpy(pts_np, rgb_np, bounds, V), args.numpy_reps)
        print(f"1 frame : torch {ms(t_torch)} {P / t_torch[0] / 1e6:5.2f} M points/s | numpy {ms(t_np)} "
              f"{P / t_np[0] / 1e6:5.2f} M points/s | speed-up {t_np[0] / t_torch[0]:4.1f}x "
              f"(min/min {t_np[1] / t_torch[1]:4.1f}x)")
        t_out = timeit(lambda: voxelize_points(pts, rgbt, bounds, V, out=buf), args.reps)
        t_sparse = timeit(lambda: sparse_from_points(pts[0], rgbt[0], bounds, V), args.reps)
        print(f"1 frame : torch into a reused out= buffer {ms(t_out)} -> {t_np[0] / t_out[0]:.1f}x; "
              f"straight to SparseVoxels (no dense grid) {ms(t_sparse)} -> {t_np[0] / t_sparse[0]:.1f}x")
        grid1, gridb = VoxelGridBuffer(1, V, bounds), VoxelGridBuffer(B, V, bounds)
        grid1_torch = VoxelGridBuffer(1, V, bounds, use_kernel=False)
        assert torch.equal(grid1_torch.voxelize(pts, rgbt), grid)
        print(f"VoxelGridBuffer max |diff| to the fresh torch grid: "
              f"{(grid1.voxelize(pts, rgbt) - grid).abs().max().item():.2e} (compiled kernel), 0 (torch path)")
        t_buf_torch = timeit(lambda: grid1_torch.voxelize(pts, rgbt), args.reps)
        print(f"VoxelGridBuffer, torch path (use_kernel=False): 1 frame {ms(t_buf_torch)} -> "
              f"{t_np[0] / t_buf_torch[0]:.1f}x")
        t_buf = timeit(lambda: grid1.voxelize(pts, rgbt), args.reps)
        t_buf_b = timeit(lambda: gridb.voxelize(pts_b, rgb_b), args.reps)
        print(f"VoxelGridBuffer (the same dense grid, clearing only the voxels the previous frame "
              f"occupied): 1 frame {ms(t_buf)} -> {t_np[0] / t_buf[0]:.1f}x; {B} frames "
              f"{t_buf_b[0] / B * 1e3:5.2f} ms/frame, {B * P / t_buf_b[0] / 1e6:5.2f} M points/s "
              f"-> {t_np[0] * B / t_buf_b[0]:.1f}x the numpy frame")
        # interleaved pairs: numpy and torch see the same machine load, so the ratio is steadier
        ratios = [interleaved_ratio(lambda: voxelize_points_numpy(pts_np, rgb_np, bounds, V),
                                    lambda: grid1.voxelize(pts, rgbt)) for _ in range(args.pairs)]
        print(f"VoxelGridBuffer vs numpy, {args.pairs} interleaved pairs: median {np.median(ratios):.1f}x "
              f"(min {np.min(ratios):.1f}x, max {np.max(ratios):.1f}x)")
        t_torch_b = timeit(lambda: voxelize_points(pts_b, rgb_b, bounds, V), max(3, args.reps // 2))
        t_np_b = timeit(lambda: voxelize_points_numpy(pts_bn, rgb_bn, bounds, V), max(2, args.numpy_reps // 2))
        print(f"{B} frames: torch {ms(t_torch_b)} = {t_torch_b[0] / B * 1e3:5.2f} ms/frame, "
              f"{B * P / t_torch_b[0] / 1e6:5.2f} M points/s | numpy {ms(t_np_b)} = "
              f"{t_np_b[0] / B * 1e3:5.2f} ms/frame | speed-up {t_np_b[0] / t_torch_b[0]:4.1f}x "
              f"(min/min {t_np_b[1] / t_torch_b[1]:4.1f}x)")

    _report_sparse(grid, bounds, V, B, args.reps)


def _scene(args):
    """(points (1, P, 3), colours (1, P, 3), what they are): a PyBullet render back-projected, or a
    synthetic scene when ``--synthetic`` is given or rendering fails."""
    if not args.synthetic:
        try:
            rgb, depth, K, T = render_scene(args.image_size)
        except Exception as e:  # noqa: BLE001 - fall back so the bench still runs
            print(f"rendering failed ({e}); using a synthetic scene")
        else:
            d, k, tt = torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T)
            print(f"back-projection (points_from_cameras, 4 cameras): "
                  f"{ms(timeit(lambda: points_from_cameras(d, k, tt), args.reps))}")
            return (points_from_cameras(d, k, tt).numpy(), rgb.reshape(1, -1, 3),
                    f"PyBullet render: table, Panda, 4 boxes, 4 cameras x {args.image_size}^2")
    pts_np, rgb_np = synthetic_points(4 * args.image_size ** 2)
    return pts_np, rgb_np, "synthetic table + 4 boxes"


def _report_sparse(grid, bounds, V: int, B: int, reps: int) -> None:
    """The sparse form of one frame's grid: its size against the dense grid, and densify times."""
    sp = to_sparse(grid[0], bounds)
    t_sp = timeit(lambda: to_sparse(grid[0], bounds), 3)
    dense_bytes = grid[0].numel() * 4
    occ = int(grid[0, CH_OCC].sum())
    print(f"sparse  : {len(sp)} occupied voxels ({100 * occ / V ** 3:.2f} %), {sp.nbytes / 1e3:.1f} kB "
          f"vs dense float32 {dense_bytes / 1e6:.1f} MB ({dense_bytes / sp.nbytes:.0f}x smaller); "
          f"to_sparse {ms(t_sp)}")
    t_d1 = timeit(lambda: densify_batch([sp], V, bounds), reps)
    t_db = timeit(lambda: densify_batch([sp] * B, V, bounds), max(3, reps // 2))
    print(f"densify ({torch.get_num_threads()} thread(s)): 1 sample {ms(t_d1)}, batch of {B} {ms(t_db)} "
          f"= {t_db[0] / B * 1e3:.2f} ms/sample")


if __name__ == "__main__":
    main()
