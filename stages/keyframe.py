"""``keyframe``: find each demo's keyframes from its recorded low-dimensional state and list the
training samples (input frame -> target keyframe).

Samples follow the paper: each keyframe is the target of the frame of the previous keyframe (the
first of frame 0), and with demo augmentation (Appendix F) every ``every_n``-th frame is also
paired with the next keyframe after it. The oracle's waypoints stored with the demos are used only
to *verify* the heuristic (one keyframe per waypoint, tool position within ``match_tolerance``),
never to make samples.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Mapping

import numpy as np

from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError
from peract_data.keyframes import KeyframeConfig, discover_keyframes
from peract_data.storage import (atomic_artifact, check_no_overlap, create_array, flat_config, make_manifest,
                                 open_group, read_manifest, write_manifest)

from peract_data.keyframes import KIND, SCHEMA_VERSION, STORE
KIND_KEYFRAME, KIND_AUGMENTED = 0, 1


@dataclass(frozen=True)
class KeyframeStageConfig:
    heuristic: KeyframeConfig = field(default_factory=KeyframeConfig)
    """The keyframe heuristic's thresholds (``peract_data.keyframes.KeyframeConfig``); a recipe nests
    them, ``"keyframe": {"heuristic": {"velocity_threshold": 0.2}}``, options and manifests flatten them."""
    every_n: int = 10
    """Demo augmentation: every n-th frame is also paired with the next keyframe; 0 turns it off."""
    augment_min_gap: int = 0
    """Demo augmentation skips frames fewer than this many frames before their target keyframe
    (0 = the paper). Such a frame looks like the keyframe's own input (the arm has almost
    arrived) but is labelled with that keyframe instead of the next one: only the time
    proprioception tells the two apart."""
    match_tolerance: float = 0.01
    """Metres: a keyframe matches its oracle waypoint when the tool positions are this close (1 voxel)."""

    def __post_init__(self):
        if isinstance(self.heuristic, Mapping):  # a recipe's nested section
            known = sorted(f.name for f in fields(KeyframeConfig))
            unknown = sorted(set(self.heuristic) - set(known))
            if unknown:
                raise ArtifactError(f"the keyframe heuristic has unknown fields {unknown}; known: {known}")
            object.__setattr__(self, "heuristic", KeyframeConfig(**self.heuristic))

    def validated(self) -> "KeyframeStageConfig":
        if not math.isfinite(self.match_tolerance) or self.match_tolerance < 0:
            raise ArtifactError(f"--match-tolerance must be a finite number >= 0, got {self.match_tolerance}")
        if self.every_n < 0 or self.augment_min_gap < 0:
            raise ArtifactError("every-n and augment-min-gap must be >= 0")
        return replace(self, heuristic=self.heuristic.validated())


def episode_samples(keyframes: np.ndarray, num_frames: int, every_n: int,
                    min_gap: int = 0) -> list[tuple[int, int, int]]:
    """(input frame, target keyframe, kind) pairs of one episode."""
    pairs = []
    previous = 0
    for k in keyframes:
        pairs.append((previous, int(k), KIND_KEYFRAME))
        previous = int(k)
    if every_n > 0:
        starts = {p[0] for p in pairs}
        for i in range(0, num_frames, every_n):
            nxt = keyframes[keyframes > i]
            if len(nxt) and i not in starts and int(nxt[0]) - i >= min_gap:
                pairs.append((i, int(nxt[0]), KIND_AUGMENTED))
    return sorted(pairs)


def waypoints_match(keyframes: np.ndarray, tool_positions: np.ndarray, waypoints: np.ndarray,
                    tolerance: float) -> tuple[bool, float]:
    """One keyframe per waypoint with the tool within ``tolerance``; returns (match, max error)."""
    if len(keyframes) != len(waypoints):
        return False, float("inf")
    if not len(keyframes):
        return True, 0.0
    err = np.linalg.norm(tool_positions[keyframes] - waypoints[:, :3], axis=1)
    return bool(np.all(err <= tolerance)), float(err.max())


def extract_keyframes(demos: str | os.PathLike, out: str | os.PathLike,
                      config: KeyframeStageConfig = KeyframeStageConfig(), *, overwrite: bool = False) -> dict:
    """Run the keyframe heuristic on every episode of ``demos``; write a keyframes artifact."""
    config = config.validated()
    demos_manifest = read_manifest(demos, kind="demos")
    check_no_overlap(out, {"demos": demos})
    reader = DemoReader(demos)
    if reader.num_episodes == 0:
        raise ArtifactError(f"{demos} holds no episodes; generate some demos first")
    low = reader.low_dim(["joint_velocities", "gripper_open", "gripper_pose"])
    ends = np.asarray(reader.meta["episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    kf_frames, kf_ends, samples, matches, errors = [], [], [], [], []
    per_task: dict[str, dict] = {}
    for e in range(reader.num_episodes):
        sl = slice(int(starts[e]), int(ends[e]))
        kf = np.asarray(discover_keyframes(low["joint_velocities"][sl], low["gripper_open"][sl], config.heuristic),
                        np.int64)
        ok, err = waypoints_match(kf, low["gripper_pose"][sl, :3], reader.waypoint_array(e), config.match_tolerance)
        kf_frames.extend(kf.tolist())
        kf_ends.append(len(kf_frames))
        matches.append(ok)
        errors.append(err)
        for frame, target, kind in episode_samples(kf, sl.stop - sl.start, config.every_n,
                                                         config.augment_min_gap):
            samples.append((e, frame, target, kind))
        task = reader.tasks[int(reader.meta["task_index"][e])]
        t = per_task.setdefault(task, {"episodes": 0, "keyframes": 0, "matched": 0, "samples": 0,
                                       "without_waypoints": 0})
        t["episodes"] += 1
        t["keyframes"] += len(kf)
        t["matched"] += int(ok)
        t["without_waypoints"] += int(len(reader.waypoint_array(e)) == 0)   # imported demos have none
    sample_arr = np.asarray(samples, np.int64).reshape(-1, 4)
    from peract_data.tasks import paper_keyframes_row  # noqa: PLC0415 - the task registry imports the simulator

    paper_keyframes = paper_keyframes_row()      # the paper's average keyframes per task, for comparison
    for task, t in per_task.items():
        idx = [i for i in range(reader.num_episodes) if reader.tasks[int(reader.meta["task_index"][i])] == task]
        t["samples"] = int(np.isin(sample_arr[:, 0], idx).sum())
        t["avg_keyframes"] = round(t["keyframes"] / t["episodes"], 2)
        t["match_rate"] = round(t["matched"] / t["episodes"], 4)
        t["paper_avg_keyframes"] = paper_keyframes.get(task)
    summary = {"episodes": reader.num_episodes, "keyframes": len(kf_frames), "samples": len(sample_arr),
               "augmented_samples": int((sample_arr[:, 3] == KIND_AUGMENTED).sum()), "tasks": per_task}
    with atomic_artifact(out, overwrite=overwrite) as tmp:
        g = open_group(Path(tmp) / STORE, mode="w-")
        columns = {
            "keyframes/frame": np.asarray(kf_frames, np.int64), "keyframes/episode_ends": np.asarray(kf_ends, np.int64),
            "episodes/match": np.asarray(matches, np.uint8), "episodes/max_error": np.asarray(errors, np.float64),
            "samples/episode": sample_arr[:, 0], "samples/frame": sample_arr[:, 1],
            "samples/target": sample_arr[:, 2], "samples/kind": sample_arr[:, 3].astype(np.uint8),
        }
        for name, arr in columns.items():
            a = create_array(g, name, shape=arr.shape, dtype=arr.dtype, chunks=(max(1, min(len(arr), 65536)),))
            if len(arr):
                a[:] = arr
        manifest = make_manifest(KIND, flat_config(config), schema_version=SCHEMA_VERSION,
                                 inputs={"demos": demos_manifest["content_id"]}, summary=summary,
                                 store=Path(tmp) / STORE)
        write_manifest(tmp, manifest)
    return manifest
