"""Learning check (a script, not a timed test): train the ``cpu`` preset on one task's demos and
report held-out keyframe accuracy over training time.

    python tools/learning_check.py --task open_drawer --train-demos 10 --val-demos 5 --iterations 1000 [--lr 2e-3]

Held-out samples come from demos of the *val* seed range (new scenes), voxelized like the training
ones. Chance levels: translation within one voxel ~27 / V^3, a rotation bin 1/72.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from peract_data.dataset import VoxelShards, loss_targets
from peract_model.losses import peract_loss
from peract_model.peract.config import PRESETS
from peract_model.registry import load_model
from stages.generate import GenerateConfig, generate_demos
from stages.keyframe import extract_keyframes
from stages.train import TrainConfig, train
from stages.voxelize import VoxelizeConfig, voxelize_demos


def heldout_metrics(checkpoint: Path, shards_path: Path, batch: int = 8) -> dict:
    model, _ = load_model(checkpoint)
    ds = VoxelShards(shards_path)
    keyframe_pairs = np.flatnonzero(ds.columns["kind"] == 0)
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for start in range(0, len(keyframe_pairs), batch):
            b = ds.batch(keyframe_pairs[start:start + batch])
            out = model(b["voxels"], b["proprio"], b["lang_tokens"], b["lang_mask"])
            m = peract_loss(out, loss_targets(b))
            k = len(b["index"])
            for key, v in m.items():
                sums[key] = sums.get(key, 0.0) + float(v) * k
            n += k
    return {k: v / n for k, v in sums.items()} | {"samples": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="open_drawer")
    ap.add_argument("--train-demos", type=int, default=10)
    ap.add_argument("--val-demos", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--checkpoint-every", type=int, default=200)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--out", default="runs/learning_check")
    args = ap.parse_args()
    out = Path(args.out)
    model = PRESETS[args.preset]
    vcfg = VoxelizeConfig(voxel_size=model.voxel_size, patch_size=model.patch_size)
    for split, n in (("train", args.train_demos), ("val", args.val_demos)):
        demos = out / f"demos_{split}"
        generate_demos(GenerateConfig(tasks=(args.task,), episodes=n, split=split, workers=2), demos,
                       resume=True, progress=False)
        if not (out / f"voxels_{split}").exists():
            extract_keyframes(demos, out / f"kf_{split}")
            voxelize_demos(demos, out / f"kf_{split}", out / f"voxels_{split}", vcfg)
    run = out / f"run-lr{args.lr:g}"
    start = time.perf_counter()
    train(out / "voxels_train", run, TrainConfig(model=args.preset, iterations=args.iterations,
                                                 checkpoint_every=args.checkpoint_every, bf16=args.bf16),
          method_overrides={"optimizer": {"lr": args.lr}}, overwrite=True, progress=False)
    train_s = time.perf_counter() - start
    rows = [json.loads(l) for l in open(run / "metrics.jsonl")]
    step_time = float(np.median([r["step_time"] + r["data_time"] for r in rows]))
    V = model.voxel_size
    print(f"{args.task}: {args.train_demos} train demos, held-out keyframes from {args.val_demos} val demos; "
          f"{args.preset} preset, {train_s:.0f} s of training ({step_time:.2f} s/step)")
    print(f"chance: translation within 1 voxel ~{27 / V ** 3:.4f}, rotation bin {1 / 72:.4f}")
    print(f"{'step':>6} {'minutes':>7} {'trans<=1vox':>11} {'rot x/y/z exact':>16} {'rot<=1bin(worst)':>16} {'grip':>5} {'collide':>7}")
    for ckpt in sorted((run / "checkpoints").glob("step-*")):
        step = int(ckpt.name.split("-")[1])
        m = heldout_metrics(ckpt, out / "voxels_val")
        rot1 = min(m["acc_rot_x_1bin"], m["acc_rot_y_1bin"], m["acc_rot_z_1bin"])
        print(f"{step:6d} {step * step_time / 60:7.1f} {m['acc_trans_1vox']:11.3f} "
              f"{m['acc_rot_x']:.2f}/{m['acc_rot_y']:.2f}/{m['acc_rot_z']:.2f}      {rot1:16.3f} "
              f"{m['acc_grip']:5.2f} {m['acc_collide']:7.2f}")


if __name__ == "__main__":
    main()
