"""Training-loader throughput: dense batches from a voxels artifact (``peract_data.dataset``).

    .venv/bin/python bench/loader.py                         # generates small demos under runs/bench_loader
    .venv/bin/python bench/loader.py --demos runs/demos_train --voxel-sizes 100,40 --batches 40

Pipeline: demos (``--demos``, or ``--tasks``/``--episodes`` generated at ``--image-size`` into
``--work``, reused on a rerun) -> keyframes -> one voxels artifact per voxel size (reused when its
manifest matches). Then, for each voxel size, with and without on-the-fly SE(3) augmentation:
``--batches`` batches of ``--batch-size`` drawn by ``TaskUniformSampler`` and built by
``VoxelShards.batch`` (sparse zarr reads + one ``densify_batch``), after 2 warm-up batches.
Prints samples/s, the time split (sparse read / augmentation / densify), and bytes per sample
on disk vs the dense float32 grid.

Target: 10x the model's train-step rate at that grid, so the loader never limits training; the
step times are ``STEP_SECONDS`` (``--step-seconds`` overrides them for every size). Language
features come from ``hash:384`` (the MiniLM dimension, no model load: the loader cost does not
depend on the encoder). Results: docs/experiments.md, "Loader and storage".
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402


STEP_SECONDS = {40: 0.44, 50: 0.97, 100: 4.9}   # train step at batch 4 (field notes)


def _prepare(args) -> tuple[Path, Path]:
    from peract_data.storage import read_manifest
    from stages.keyframe import extract_keyframes

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.demos:
        demos = Path(args.demos)
    else:
        from stages.generate import GenerateConfig, generate_demos

        demos = work / f"demos_{args.image_size}"
        t = time.perf_counter()
        generate_demos(GenerateConfig(tasks=tuple(args.tasks.split(",")), episodes=args.episodes, split="train",
                                      image_size=args.image_size, workers=args.workers),
                       demos, resume=True, progress=True)
        print(f"demos: {demos} ({time.perf_counter() - t:.1f} s)")
    kf = work / f"keyframes_{read_manifest(demos)['content_id']}"
    if not (kf / "manifest.json").exists():
        extract_keyframes(demos, kf)
    return demos, kf


def _voxels(args, demos: Path, kf: Path, V: int) -> Path:
    from peract_data.storage import read_manifest
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    out = Path(args.work) / f"voxels_{V}_{read_manifest(kf)['content_id']}"
    if not (out / "manifest.json").exists():
        t = time.perf_counter()
        voxelize_demos(demos, kf, out, VoxelizeConfig(voxel_size=V, language_encoder="hash:384",
                                                      workers=args.workers), progress=True)
        print(f"voxelize {V}^3: {time.perf_counter() - t:.1f} s")
    return out


def _measure(ds, batches: int, batch_size: int, augment, seed: int = 0) -> dict:
    from peract_data.augmentation import AugmentConfig
    from peract_data.dataset import TaskUniformSampler
    from peract_data.voxels import densify_batch

    sampler = TaskUniformSampler(ds.task_ids, batch_size, seed)
    rng = np.random.default_rng(seed)
    aug = AugmentConfig() if augment else None
    for _ in range(2):  # warm-up (thread pool, THP, first chunk decodes)
        ds.batch(next(sampler), augment=aug, rng=rng)
    times = []
    start = time.perf_counter()
    for _ in range(batches):
        t0 = time.perf_counter()
        b = ds.batch(next(sampler), augment=aug, rng=rng)
        times.append(time.perf_counter() - t0)
        del b
    total = time.perf_counter() - start
    # time split on separate batches: sparse read, densify (augmentation = the rest)
    idx = [next(sampler) for _ in range(max(4, batches // 4))]
    t0 = time.perf_counter()
    sp = [ds.sparse(i) for i in idx]
    t_read = (time.perf_counter() - t0) / len(idx)
    t0 = time.perf_counter()
    for s in sp:
        densify_batch(s, ds.voxel_size, ds.bounds)
    t_dense = (time.perf_counter() - t0) / len(idx)
    per_batch = statistics.median(times)
    return {"samples_per_s": batches * batch_size / total, "median_samples_per_s": batch_size / per_batch,
            "median_batch_s": per_batch,
            "read_ms": 1e3 * t_read, "densify_ms": 1e3 * t_dense,
            "other_ms": max(0.0, 1e3 * (per_batch - t_read - t_dense))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", default=None, help="an existing demos artifact (default: generate one)")
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_loader"))
    ap.add_argument("--tasks", default="slide_block_to_color_target,open_drawer")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--voxel-sizes", default=None, help="default: 100 and the cpu preset's")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--threads", default="1,2", help="torch thread counts to measure (comma-separated)")
    ap.add_argument("--workers", type=int, default=2, help="processes for generate/voxelize")
    ap.add_argument("--step-seconds", type=float, default=None,
                    help="model train-step time at --batch-size (default: the field notes' batch-4 times per grid)")
    args = ap.parse_args()
    threads = [int(t) for t in str(args.threads).split(",")]

    if args.voxel_sizes:
        sizes = [int(v) for v in args.voxel_sizes.split(",")]
    else:
        try:
            from peract_model.peract.config import CPU
            cpu_v = int(CPU.voxel_size)
        except Exception:  # noqa: BLE001 - the model package may be absent
            cpu_v = 40
        sizes = [100, cpu_v]
    demos, kf = _prepare(args)
    from peract_data.dataset import VoxelShards

    def target(V: int) -> float:
        step = args.step_seconds or STEP_SECONDS.get(V, STEP_SECONDS[40]) * args.batch_size / 4
        return 10 * args.batch_size / step

    paths = {V: _voxels(args, demos, kf, V) for V in sizes}
    print(f"\ntorch {torch.__version__}; batch {args.batch_size}; {args.batches} batches; target = 10 x the "
          "train-step rate: " + ", ".join(f"{V}^3 {target(V):.0f} samples/s" for V in sizes))
    print("samples/s: over the whole run (mean) and from the median batch time (less sensitive to other "
          "processes on a shared machine)")
    print(f"{'V':>4} {'thr':>3} {'aug':>4} {'mean/s':>8} {'median/s':>9} {'batch ms':>9} {'read ms':>8} "
          f"{'densify ms':>10} {'aug+rest ms':>11} {'vs target':>9}")
    sizes_rows = []
    for V in sizes:
        ds = VoxelShards(paths[V])
        s = ds.manifest["summary"]
        sizes_rows.append((V, len(ds), s["bytes_per_sample"], s["sparse_bytes_per_sample"],
                           s["dense_bytes_per_sample"], s["occupancy"]["voxels_per_sample"]))
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            for augment in (False, True):
                r = _measure(ds, args.batches, args.batch_size, augment)
                print(f"{V:>4} {n_threads:>3} {'on' if augment else 'off':>4} {r['samples_per_s']:>8.1f} "
                      f"{r['median_samples_per_s']:>9.1f} {1e3 * r['median_batch_s']:>9.1f} {r['read_ms']:>8.1f} "
                      f"{r['densify_ms']:>10.1f} {r['other_ms']:>11.1f} {r['median_samples_per_s'] / target(V):>8.1f}x")
        ds.close()
    print(f"\n{'V':>4} {'samples':>8} {'voxels/sample':>13} {'disk B/sample':>13} {'sparse B':>9} "
          f"{'dense B':>11} {'dense/disk':>10}")
    for V, n, disk, sparse, dense, vps in sizes_rows:
        print(f"{V:>4} {n:>8} {vps:>13.0f} {disk:>13.0f} {sparse:>9.0f} {dense:>11} {dense / disk:>9.0f}x")


if __name__ == "__main__":
    main()
