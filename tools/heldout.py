"""Held-out keyframe accuracy of trained runs, per task: a lower-variance look at a policy than 10
closed-loop episodes a task (a script, not a timed test).

    python tools/heldout.py runs/r8/run runs/r7/run --demos 8

For every run it evaluates each checkpoint on the keyframes (the paper's heuristic, no demo
augmentation) of ``--demos`` new demos per task from the *val* seed range, rendered the way the
run's training demos were (data contract ``robot_visual_meshes``) and made into its method's
samples (PerAct: voxelized like its training voxels; RVT: a frames artifact): translation within
one voxel of a ``--grid``^3 lattice over the scene (40: the suite PerAct's voxels, so methods of
other resolutions are measured at the same metric distance), the median distance from the
acted position to the target and the share within 2 cm, all three rotation bins exact, the median
yaw error and the share with every rotation bin within one of the target's (and both to the nearer
of the target and its half turn about the hand's axis, the same grasp), gripper state; and the
translation again with the goal's features zeroed (as ``--no-language``) and with the goal of
another variation of the same task, to see whether the model reads the goal at all and whether it
reads more of it than the task; and where in a demo its actions go wrong (the share right at each
keyframe's place, and of demos right throughout). The held-out artifacts are made once per
rendering under ``--out`` and reused.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from peract_data.actions import ActionSpace, half_turn_rotation_bins
from peract_data.dataset import VoxelShards
from peract_data.episodes import record_demo
from peract_data.frames import FrameSamples
from peract_data.scene import SCENE_BOUNDS
from peract_data.sim.world import SimConfig, sim_config_of
from peract_data.voxels import point_to_voxel_index, voxel_center
from peract_model.checkpoint import read_checkpoint_meta
from peract_model.registry import get_method, load_model, load_policy
from peract_model.rvt.modeling import fused_clouds, render_views
from stages.frames import FramesConfig, extract_frames
from stages.generate import GenerateConfig, generate_demos
from stages.keyframe import KeyframeStageConfig, extract_keyframes
from stages.voxelize import VoxelizeConfig, voxelize_demos

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _record(task: str, seed: int, image_size: int, meshes: str):
    return record_demo(task, seed, image_size, sim_config=SimConfig(image_size=image_size, robot_visual_meshes=meshes))


def record_collision(task: str, seed: int, image_size: int):
    return _record(task, seed, image_size, "collision")


def record_visual(task: str, seed: int, image_size: int):
    return _record(task, seed, image_size, "visual")


def heldout_samples(out: Path, contract: dict, demos: int, workers: int, kind: str) -> Path:
    """The held-out samples of a checkpoint's contract, ``kind`` voxels or frames: made once, then reused."""
    meshes = sim_config_of(contract).robot_visual_meshes
    grid = contract["voxel_size"] if kind == "voxels" else f"frames{contract['image_size']}"
    folder = out / f"{meshes}-{grid}-{contract['language_encoder']}-{demos}"
    bounds = tuple(float(b) for b in contract.get("scene_bounds", SCENE_BOUNDS))
    name = kind if kind == "frames" or bounds == SCENE_BOUNDS else f"voxels-bounds{'_'.join(f'{b:g}' for b in bounds)}"
    if not (folder / name).exists():
        if not (folder / "keyframes").exists():
            generate_demos(GenerateConfig(tasks=tuple(contract["tasks"]), episodes=demos, split="val", workers=workers,
                                          image_size=int(contract["image_size"])),
                           folder / "demos", recorder=f"heldout:record_{meshes}", resume=True, progress=False)
            extract_keyframes(folder / "demos", folder / "keyframes", KeyframeStageConfig(every_n=0), overwrite=True)
        if kind == "voxels":
            voxelize_demos(folder / "demos", folder / "keyframes", folder / name,
                           VoxelizeConfig(voxel_size=int(contract["voxel_size"]),
                                          language_encoder=contract["language_encoder"],
                                          episode_length=int(contract["episode_length"]), workers=workers,
                                          scene_bounds=bounds),
                           overwrite=True)
        else:
            extract_frames(folder / "demos", folder / "keyframes", folder / "frames",
                           FramesConfig(cameras=tuple(contract["cameras"]), language_encoder=contract["language_encoder"],
                                        episode_length=int(contract["episode_length"])), overwrite=True)
    return folder / name


class VoxelActor:
    """PerAct's acts on a batch of held-out voxel samples: ``act(observe(batch), tokens, mask)``."""

    def __init__(self, checkpoint: Path, data: Path):
        self.agent = load_policy(checkpoint, method="peract")
        self.data = VoxelShards(data)
        self.grid, self.bins = int(self.data.attrs["voxel_size"]), int(self.agent.cfg.rotation_bins)

    def observe(self, b: dict) -> dict:
        return b

    def act(self, b: dict, tokens, mask) -> dict:
        res = self.agent.act(b["voxels"], b["proprio"], tokens, mask)
        return {"position": voxel_center(res["trans_coord"].double().numpy(), self.data.bounds, self.grid),
                "index": res["trans_index"].numpy(), "rot_bins": res["rot_bins"].numpy(), "grip": res["grip"].numpy()}


class FramesActor:
    """RVT's acts on a batch of held-out frames samples: the model's ``act`` on their fused clouds,
    as :class:`~peract_model.rvt.modeling.RVTPolicy` acts (with the zoom, both stages)."""

    def __init__(self, checkpoint: Path, data: Path):
        self.model, meta = load_model(checkpoint)
        method = get_method(meta["train_config"]["method"])
        if method.name != "rvt":
            raise SystemExit(f"{checkpoint}: held-out keyframes measure PerAct and RVT, not {method.name}")
        self.data = FrameSamples(data)
        self.grid, self.bins = int(self.model.cfg.image_size), int(self.model.cfg.rotation_bins)

    def observe(self, b: dict) -> dict:
        """The batch's fused clouds and their views of the scene (rendered once for all the goals it
        is acted on with)."""
        points, rgb = (torch.stack(x) for x in zip(*fused_clouds(b, self.data.cameras)))
        points = points.float()
        return {"points": points, "rgb": rgb, "proprio": b["proprio"],
                "views": render_views(points, rgb, self.data.bounds, self.grid)}

    def act(self, observed: dict, tokens, mask) -> dict:
        res = self.model.act(observed["points"], observed["rgb"], self.data.bounds, observed["proprio"], tokens, mask,
                             views=observed["views"])
        return {"position": res["position"], "index": res["trans_index"].numpy(), "rot_bins": res["rot_bins"].numpy(),
                "grip": res["grip"].numpy()}


def _other_goal(lang_index: np.ndarray, task_goals: np.ndarray) -> np.ndarray:
    """For each sample's goal, the next goal of its task (another variation), cyclically."""
    return task_goals[(np.searchsorted(task_goals, lang_index) + 1) % len(task_goals)]


def _circular_bin_distance(a: np.ndarray, b: np.ndarray, bins: int) -> np.ndarray:
    """Per Euler axis, bins between ``a`` and ``b`` the short way round (bin 0 and ``bins - 1`` are neighbours)."""
    d = np.abs(a - b)
    return np.minimum(d, bins - d)


def _by_keyframe(checks: dict[str, np.ndarray], episode: np.ndarray, target_frame: np.ndarray) -> dict:
    """Per boolean check of each keyframe (``translation``: within 2 cm; ``rotation``: every bin
    within one; ``right``: both and the gripper's state), the share at each keyframe's place in its
    demo (``by_keyframe``: first, second, ...; as many places as the longest demo has), and the
    share of demos whose every keyframe is ``right`` (``demos_all_right``: an open-loop bound)."""
    places, demos = {name: {} for name in checks}, []
    for e in np.unique(episode):
        mine = np.flatnonzero(episode == e)
        order = mine[np.argsort(target_frame[mine], kind="stable")]
        for name, ok in checks.items():
            for k, v in enumerate(ok[order]):
                places[name].setdefault(k, []).append(bool(v))
        demos.append(bool(checks["right"][order].all()))
    return {"by_keyframe": {name: [float(np.mean(p[k])) for k in sorted(p)] for name, p in places.items()},
            "demos_all_right": float(np.mean(demos))}


def per_task_accuracy(checkpoint: Path, samples: Path, grid: int = 40, batch: int = 8) -> dict[str, dict]:
    kind = get_method(read_checkpoint_meta(checkpoint)["train_config"]["method"]).data_kind
    actor = (VoxelActor if kind == "voxels" else FramesActor)(checkpoint, samples)
    ds, bins = actor.data, actor.bins
    same_grid = actor.grid == grid                     # the model's own indices (PerAct at 40^3: as before)
    out = {}
    for t, task in enumerate(ds.attrs["tasks"]):
        idx = np.flatnonzero(ds.columns["task"] == t)
        task_goals = np.unique(ds.columns["lang_index"][idx])
        hits = {"trans_1vox": 0, "rot_exact": 0, "grip": 0, "trans_1vox_no_goal": 0, "trans_1vox_other_goal": 0}
        errors = []                                    # metres from the acted position to the target
        rot_errors = []                                # bins per Euler axis, circular
        half_turn_errors = []                          # the same to the nearer of the label and its half turn
        grip_right = []                                # per keyframe, in idx's order
        for start in range(0, len(idx), batch):
            b = ds.batch(idx[start:start + batch])
            target = b["target_pose"][:, :3].numpy()
            target_index = (b["translation"].numpy() if same_grid and "translation" in b
                            else point_to_voxel_index(target, ds.bounds, grid))
            other = torch.from_numpy(_other_goal(b["lang_index"].numpy(), task_goals))
            none_tokens, none_mask = torch.zeros_like(b["lang_tokens"]), torch.zeros_like(b["lang_mask"])
            none_mask[:, 0] = True                            # as training and evaluation with --no-language
            observed = actor.observe(b)
            for key, tokens, mask in (("", b["lang_tokens"], b["lang_mask"]), ("_no_goal", none_tokens, none_mask),
                                      ("_other_goal", ds.lang_tokens[other], ds.lang_mask[other])):
                res = actor.act(observed, tokens, mask)
                index = res["index"] if same_grid else point_to_voxel_index(res["position"], ds.bounds, grid)
                hits["trans_1vox" + key] += int((np.abs(index - target_index).max(1) <= 1).sum())
                if not key:
                    errors += np.linalg.norm(res["position"] - target, axis=1).tolist()
                    acted, label = res["rot_bins"], b["rotation"].numpy()
                    hits["rot_exact"] += int((acted == label).all(1).sum())
                    rot_errors.append(_circular_bin_distance(acted, label, bins))
                    d = _circular_bin_distance(acted, half_turn_rotation_bins(label, ActionSpace(rotation_bins=bins)), bins)
                    nearer = d.max(1) < rot_errors[-1].max(1)
                    half_turn_errors.append(np.where(nearer[:, None], d, rot_errors[-1]))
                    grip_right.append(res["grip"] == b["gripper_open"].numpy())
                    hits["grip"] += int(grip_right[-1].sum())
        checks = {"translation": np.asarray(errors) <= 0.02, "rotation": np.concatenate(rot_errors).max(1) <= 1}
        checks["right"] = checks["translation"] & checks["rotation"] & np.concatenate(grip_right)
        placed = _by_keyframe(checks, ds.columns["episode"][idx], ds.columns["target_frame"][idx])
        out[task] = {k: v / len(idx) for k, v in hits.items()} | placed | {
            "keyframes": int(len(idx)), "goals": int(len(task_goals)),
            "position_error_cm_median": float(np.median(errors) * 100),
            "rot_within_1bin": float(np.mean(checks["rotation"])),
            "yaw_error_deg_median": float(np.median(np.concatenate(rot_errors)[:, 2]) * 360 / bins),
            "rot_within_1bin_half_turn": float(np.mean(np.concatenate(half_turn_errors).max(1) <= 1)),
            "yaw_error_deg_median_half_turn": float(np.median(np.concatenate(half_turn_errors)[:, 2]) * 360 / bins),
            "within_1cm": float(np.mean(np.asarray(errors) <= 0.01)), "within_2cm": float(np.mean(checks["translation"]))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="RUN folders (each with checkpoints/)")
    ap.add_argument("--demos", type=int, default=8, help="held-out demos per task")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/heldout")
    ap.add_argument("--grid", type=int, default=40, help="lattice of the translation-within-one-voxel measure")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(f"{'run':24s} {'step':>5}  task: translation within 1 voxel / rotation exact / gripper (keyframes); "
          f"translation with no goal / another variation's goal; median distance of the acted position "
          f"(sub-voxel where the model has it) to the target, share within 2 cm; median yaw error, share of "
          f"keyframes with every Euler bin within one of the target's; at each keyframe's place in its demo the "
          f"share within 2 cm, with every bin within one, and right (both and the gripper's state); demos all right")
    for run in map(Path, args.runs):
        for ckpt in sorted((run / "checkpoints").glob("step-*")):
            meta = read_checkpoint_meta(ckpt)
            kind = get_method(meta["train_config"]["method"]).data_kind
            samples = heldout_samples(Path(args.out), meta["data_contract"], args.demos, args.workers, kind)
            acc = per_task_accuracy(ckpt, samples, args.grid)
            cells = "  ".join(f"{t[:12]} {a['trans_1vox']:.2f}/{a['rot_exact']:.2f}/{a['grip']:.2f} ({a['keyframes']}); "
                              f"{a['trans_1vox_no_goal']:.2f}/{a['trans_1vox_other_goal']:.2f}; "
                              f"{a['position_error_cm_median']:.1f} cm, {a['within_2cm']:.2f} <= 2 cm; "
                              f"yaw {a['yaw_error_deg_median']:.0f} deg, {a['rot_within_1bin']:.2f} within a bin "
                              f"(of either half turn: {a['yaw_error_deg_median_half_turn']:.0f} deg, "
                              f"{a['rot_within_1bin_half_turn']:.2f}); by keyframe "
                              + ", ".join(f"{name} " + "/".join(f"{x:.1f}" for x in shares)
                                          for name, shares in a["by_keyframe"].items())
                              + f", every keyframe right in {a['demos_all_right']:.2f} of demos"
                              for t, a in acc.items())
            mean = np.mean([a["trans_1vox"] for a in acc.values()])
            rot = np.mean([a["rot_within_1bin"] for a in acc.values()])
            demos = np.mean([a["demos_all_right"] for a in acc.values()])
            print(f"{str(run):24s} {int(ckpt.name.split('-')[1]):5d}  {cells}  mean translation {mean:.2f}, "
                  f"rotation within a bin {rot:.2f}, demos all right {demos:.2f}", flush=True)
            print(json.dumps({"run": str(run), "checkpoint": ckpt.name, "per_task": acc}), file=sys.stderr)


if __name__ == "__main__":
    main()
