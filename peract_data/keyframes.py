"""Keyframe discovery (the paper's heuristic, §3.2) from recorded low-dimensional state only.

A frame is a keyframe when (a) the gripper's open state changes, (b) it is the last frame, or
(c) the arm has stopped: every joint velocity within ``velocity_threshold`` while the gripper state
is unchanged over frames i-2 .. i+1, and not within ``refractory_frames`` of the previous keyframe.
If the last two keyframes are adjacent the earlier is dropped (the final stop and the last frame
are one event).

One deviation from RLBench's ``keypoint_discovery``: there the refractory window starts only at a
stop; here every keyframe starts it, so the arm holding still while the gripper closes does not
yield a second, duplicate keyframe (RLBench's demos have such duplicates; their average keyframe
counts are non-integers partly because of it).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError, option_int
from peract_data.storage import (check_attributes, check_no_overlap, chunk_errors, open_group, read_manifest,
                                 verify_store)

KIND = "keyframes"
"""Manifest kind of a keyframes artifact (``stages.keyframe``)."""
SCHEMA_VERSION = 1
STORE = "keyframes.zarr"


@dataclass(frozen=True)
class KeyframeConfig:
    """The keyframe heuristic's thresholds, one declaration for ``peract keyframe`` and ``peract export``."""

    velocity_threshold: float = 0.1
    """Joint speed (rad/s) under which the arm counts as stopped (RLBench's ``stopping_delta``)."""
    refractory_frames: int = 4
    """Frames after a keyframe in which no stop is detected (RLBench's ``stopped_buffer``)."""

    def validated(self) -> "KeyframeConfig":
        """A normalised copy; ArtifactError (one line, naming the option) for a bad value."""
        v = self.velocity_threshold
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ArtifactError(f"--velocity-threshold must be a finite number > 0, got {v}")
        return KeyframeConfig(float(v), option_int(self.refractory_frames, "--refractory-frames", 0))


def discover_keyframes(joint_velocities: np.ndarray, gripper_open: np.ndarray,
                       config: KeyframeConfig = KeyframeConfig()) -> list[int]:
    """Indices of the keyframes of one episode, from (T, 7) joint velocities and (T,) open flags."""
    vel = np.asarray(joint_velocities)
    g = np.asarray(gripper_open).astype(bool)
    n = len(g)
    keyframes: list[int] = []
    buffer = 0
    for i in range(n):
        small = bool(np.all(np.abs(vel[i]) <= config.velocity_threshold))
        steady = 2 <= i < n - 2 and g[i] == g[i + 1] == g[i - 1] == g[i - 2]
        stopped = buffer <= 0 and small and steady and i != n - 2
        changed = i > 0 and g[i] != g[i - 1]
        last = i == n - 1
        is_key = i > 0 and (changed or last or stopped)
        if is_key:
            keyframes.append(i)
        buffer = config.refractory_frames if (stopped or (is_key and not last)) else buffer - 1
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes


# ---------------------------------------------------------------------------------------------
# The keyframes artifact (written by stages.keyframe)
# ---------------------------------------------------------------------------------------------

class KeyframeSet:
    """A keyframes artifact, read fully into memory (it is small). On open it checks the manifest
    (content id), the group attributes against its checksum, that every chunk exists (``verify``)
    and decodes, and that the arrays' lengths agree: a missing chunk would read as zeros."""

    def __init__(self, path: str | os.PathLike, *, verify: bool = True):
        self.path = Path(path)
        self.manifest = read_manifest(path, kind=KIND)
        self.content_id: str = self.manifest["content_id"]
        self.demos_content_id: str = self.manifest["inputs"].get("demos", "")
        store = self.path / STORE
        if verify:
            verify_store(store)
        g = open_group(store)
        check_attributes(self.manifest, g.attrs, store)
        with chunk_errors(str(store)):
            self.samples = {k: np.asarray(g[f"samples/{k}"][:]) for k in ("episode", "frame", "target", "kind")}
            self._frames = np.asarray(g["keyframes/frame"][:])
            self._ends = np.asarray(g["keyframes/episode_ends"][:])
            self.match = np.asarray(g["episodes/match"][:]).astype(bool)
            errors = g["episodes/max_error"].shape
        lengths = {f"samples/{k}": len(v) for k, v in self.samples.items()}
        expected = {**{k: len(self.samples["episode"]) for k in lengths},
                    "keyframes/frame": int(self._ends[-1]) if len(self._ends) else 0,
                    "episodes/match": len(self._ends), "episodes/max_error": len(self._ends)}
        got = {**lengths, "keyframes/frame": len(self._frames), "episodes/match": len(self.match),
               "episodes/max_error": errors[0]}
        bad = [k for k in expected if got[k] != expected[k]]
        if bad:
            raise ArtifactError(f"{store}/{bad[0]} has {got[bad[0]]} rows, expected {expected[bad[0]]}; "
                                "the artifact is damaged, regenerate it")

    @property
    def num_episodes(self) -> int:
        return len(self._ends)

    def keyframes(self, episode: int) -> np.ndarray:
        start = 0 if episode == 0 else int(self._ends[episode - 1])
        return self._frames[start:int(self._ends[episode])]


def open_keyframes(path: str | os.PathLike) -> KeyframeSet:
    return KeyframeSet(path)


def format_keyframe_summary(manifest: dict, out: str | os.PathLike | None = None) -> str:
    """The keyframes table (match: share of episodes whose keyframes hit the oracle's waypoints;
    "-" where the demos have no waypoints to compare with, e.g. imported from RLBench), then the line
    naming what was written when ``out`` is given."""
    lines = [f"{'task':32s} {'episodes':>8s} {'match':>7s} {'kf/ep':>6s} {'paper':>6s} {'samples':>8s}"]
    unchecked = 0
    for task, t in manifest["summary"]["tasks"].items():
        paper = t.get("paper_avg_keyframes")
        without = t.get("without_waypoints", 0)
        unchecked += without
        match = f"{t['match_rate']:7.1%}" if without < t["episodes"] else f"{'-':>7s}"
        lines.append(f"{task:32s} {t['episodes']:8d} {match} {t['avg_keyframes']:6.1f} "
                     f"{paper if paper is not None else '-':>6} {t['samples']:8d}")
    if unchecked:
        lines.append(f"match -: {unchecked} episode(s) have no oracle waypoints (demos imported from another "
                     "toolkit), so their keyframes come from the heuristic alone, unchecked")
    s = manifest["summary"]
    if out is not None:
        lines.append(f"wrote {out} ({s['keyframes']} keyframes, {s['samples']} samples of {s['episodes']} episodes, "
                     f"content id {manifest['content_id']})")
    return "\n".join(lines)


def open_samples(demos: str | os.PathLike, keyframes: str | os.PathLike, out: str | os.PathLike):
    """The inputs of a stage that turns keyframe samples into training samples (voxelize, frames):
    ``(demos manifest, keyframes manifest, DemoReader, KeyframeSet)``, after checking that ``out``
    overlaps neither, that the demos hold episodes and the keyframes come from them and list samples."""
    demos_manifest = read_manifest(demos, kind="demos")
    kf_manifest = read_manifest(keyframes, kind=KIND)
    check_no_overlap(out, {"demos": demos, "keyframes": keyframes})
    reader = DemoReader(demos)
    if reader.num_episodes == 0:
        raise ArtifactError(f"{demos} holds no episodes; generate some demos first")
    if kf_manifest["inputs"].get("demos") != demos_manifest["content_id"]:
        raise ArtifactError(f"keyframes {keyframes} were extracted from other demos: rerun peract keyframe on "
                            f"{demos} (the keyframes come from demos {kf_manifest['inputs'].get('demos')}, "
                            f"{demos} is {demos_manifest['content_id']})")
    kf = open_keyframes(keyframes)
    if len(kf.samples["episode"]) == 0:
        raise ArtifactError(f"keyframes {keyframes} list no samples; rerun peract keyframe on {demos}")
    return demos_manifest, kf_manifest, reader, kf

