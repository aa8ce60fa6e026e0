"""LeRobot itself on a peract export: ``LeRobotDataset(root=DATASET)`` loads it and ``lerobot-train``
trains a small ACT policy a few steps on it, all with LeRobot's own code.

Run it with the Python of LeRobot's own environment (``make lerobot-check`` builds ``.venv-lerobot``
with ``lerobot`` 0.4.4, its torch pin and torchvision, and exports the demos first)::

    .venv-lerobot/bin/python tools/lerobot_check.py runs/lerobot-check/export [--steps 4]

It imports nothing of peract: what it shows holds for any LeRobot user. Prints each step's loss and
exits non-zero when loading or training fails or a loss is not finite.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ACT_OPTIONS = [
    "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
    "--policy.pretrained_backbone_weights=null",   # no ImageNet download: nothing outside the registries is reachable
    "--policy.chunk_size=10", "--policy.n_action_steps=10",
    "--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
]
"""A small ACT (its ResNet-18 backbone randomly initialised): a few CPU steps in well under a minute each."""
LOSS_LINE = re.compile(r"step:(\d+) .*?loss:([-+0-9.einfa]+)")


def load(root: Path) -> str:
    """Load the dataset with LeRobot's LeRobotDataset; returns its repo id."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id = json.loads((root / "manifest.json").read_text())["config"]["repo_id"] \
        if (root / "manifest.json").is_file() else "peract/demos"
    ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    sample = ds[len(ds) // 2]
    cameras = [k for k in ds.meta.camera_keys]
    print(f"LeRobotDataset({repo_id!r}, root={str(root)!r}): {ds.num_episodes} episodes, {ds.num_frames} frames, "
          f"{len(ds.meta.tasks)} task(s), cameras {cameras} as {'video' if ds.meta.video_keys else 'images'}, "
          f"{cameras[0]} {tuple(sample[cameras[0]].shape)}, task {sample['task']!r}")
    return repo_id


def train(root: Path, repo_id: str, steps: int) -> list[float]:
    """``lerobot-train`` (LeRobot's training script) of a small ACT on the dataset; returns the losses."""
    script = Path(sys.executable).with_name("lerobot-train")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(script), f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--dataset.video_backend=pyav",
               *ACT_OPTIONS, f"--steps={steps}", "--batch_size=2", "--log_freq=1", "--save_checkpoint=false",
               "--eval_freq=0", "--num_workers=0", "--wandb.enable=false", f"--output_dir={tmp}/train"]
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
        p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    losses = [float(m.group(2)) for m in LOSS_LINE.finditer(p.stdout + p.stderr)]
    if p.returncode != 0 or len(losses) != steps:
        sys.exit(f"lerobot-train failed (exit {p.returncode}, {len(losses)} of {steps} steps logged):\n"
                 + (p.stdout + p.stderr)[-3000:])
    return losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a LeRobot dataset folder written by peract export")
    parser.add_argument("--steps", type=int, default=4, help="training steps")
    args = parser.parse_args()
    import lerobot
    import torch

    repo_id = load(args.dataset.resolve())
    losses = train(args.dataset.resolve(), repo_id, args.steps)
    for step, loss in enumerate(losses, 1):
        print(f"step {step}: loss {loss:.3f}")
    if not all(math.isfinite(x) for x in losses):
        sys.exit("a loss is not finite")
    print(f"lerobot {lerobot.__version__} (torch {torch.__version__}) trained ACT {len(losses)} steps on {args.dataset}")


if __name__ == "__main__":
    main()
