"""``import rlbench``: RLBench's saved demonstrations as a peract demos artifact.

    import_rlbench("data/rlbench/train", "runs/rlbench-demos", RLBenchImportConfig())

Reads ``<task>/variation<k>/episodes/episode<i>/`` folders (layout and encodings in
``peract_data.rlbench``; nothing of RLBench is imported and its pickles are read with a restricted
unpickler) and writes them with ``DemoWriter`` into ``<out>/demos.zarr`` + ``manifest.json``, the
layout ``peract keyframe`` -> ``voxelize`` -> ``train`` read (docs/data-format.md, "Imported
RLBench demos"). Per frame:

* ``joint_positions`` / ``joint_velocities`` (7), ``finger_positions`` (``gripper_joint_positions``,
  2), ``gripper_open`` (1 open), ``ignore_collisions`` (0 when the pickle has none, as in
  stepjam's RLBench), ``gripper_pose`` (RLBench's tip pose: xyz + quaternion xyzw);
* per camera: RGB, metric depth (``near + d * (far - near)`` of the 24-bit depth PNG), mask
  (RLBench's object handles), K and camera-to-world T in the OpenCV camera frame (RLBench's
  negative focal lengths flipped together with the camera axes: the same rays).

Every world position (``gripper_pose``, camera positions) is moved by ``world_offset``, which by
default maps PerAct's RLBench scene bounds ``[-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]`` onto peract's
``SCENE_BOUNDS``, so the voxel grid covers the same workspace. Episodes are stored by task, then
variation, then episode number; the goal is the variation's first description, and every other
description is kept as a paraphrase (training draws one wording per sample); ``seed`` is -1
(RLBench keeps an RNG state, not a seed); there are no oracle waypoints. The content id hashes the
configuration and every byte read, so the same files give the same id.
"""
from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from peract_data.demo_store import DEMOS_KIND, SCHEMA_VERSION, ZARR_NAME, DemoReader, DemoWriter, demos_summary
from peract_data.errors import ArtifactError, option_int
from peract_data.rlbench import (
    DESCRIPTIONS_PICKLE, LOW_DIM_PICKLE, VARIATION_NUMBER_PICKLE, decode_depth, decode_mask, find_episodes, load_pickle,
    opencv_camera,
)
from peract_data.seeds import check_split
from peract_data.scene import SCENE_BOUNDS
from peract_data.storage import atomic_artifact, check_no_overlap, make_manifest, verify_store, write_manifest

__all__ = ["RLBenchImportConfig", "import_rlbench", "format_import_summary", "RLBENCH_SCENE_BOUNDS"]

RLBENCH_SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
"""PerAct's voxelized workspace in RLBench's world frame (x, y, z min, then max; metres)."""
DEFAULT_OFFSET = tuple(round(a - b, 6) for a, b in zip(SCENE_BOUNDS[:3], RLBENCH_SCENE_BOUNDS[:3]))
BLOCK = 64  # frames read and written at a time


@dataclass(frozen=True)
class RLBenchImportConfig:
    cameras: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")
    """RLBench cameras to import (default: PerAct's four); each needs its rgb/depth/mask folders."""
    tasks: tuple[str, ...] = ()
    """Task folders to import, in this order; empty = every task folder found (sorted)."""
    world_offset: tuple[float, float, float] = DEFAULT_OFFSET
    """Metres added to every RLBench world position (default: RLBench's PerAct scene bounds onto SCENE_BOUNDS)."""
    fps: int = 20
    """Frames per second of the demos (RLBench records every 0.05 s simulation step)."""
    split: str = "train"
    """Split recorded in the artifact (train, val or test)."""

    def validated(self) -> "RLBenchImportConfig":
        """A normalised copy; ArtifactError (one line) for a bad value."""
        cams = tuple(c.strip() for c in self.cameras if c.strip())
        if not cams or len(set(cams)) != len(cams):
            raise ArtifactError(f"--cameras needs one or more distinct camera names, got {list(self.cameras)}")
        try:
            offset = tuple(float(x) for x in self.world_offset)
        except (TypeError, ValueError):
            raise ArtifactError(f"--world-offset must be three numbers x,y,z, got {self.world_offset!r}") from None
        if len(offset) != 3 or not all(np.isfinite(offset)):
            raise ArtifactError(f"--world-offset must be three numbers x,y,z, got {self.world_offset!r}")
        check_split(self.split)
        return RLBenchImportConfig(cameras=cams, tasks=tuple(self.tasks), world_offset=offset,
                                   fps=option_int(self.fps, "--fps", 1), split=self.split)


class _Source:
    """Reads files of one RLBench dataset, hashing every byte read (for the content id)."""

    def __init__(self, root: Path):
        self.root = root
        self.digest = hashlib.sha256()

    def read(self, path: Path) -> bytes:
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ArtifactError(f"cannot read {path}: {e.strerror or e}; the RLBench episode is incomplete") from None
        self.digest.update(str(path.relative_to(self.root)).encode() + b"\0" + hashlib.sha256(data).digest())
        return data

    def image(self, path: Path) -> np.ndarray:
        from PIL import Image

        data = self.read(path)
        try:
            with Image.open(io.BytesIO(data)) as im:
                return np.asarray(im.convert("RGB"))
        except Exception as e:
            raise ArtifactError(f"{path} is not a readable PNG ({type(e).__name__}: {e})") from None


def _observations(demo: Any, path: Path) -> list:
    obs = getattr(demo, "_observations", demo)
    if not isinstance(obs, list) or not obs:
        raise ArtifactError(f"{path} holds no observations (expected a pickled rlbench Demo)")
    return obs


def _vector(obs: Any, name: str, size: int, path: Path, t: int) -> np.ndarray:
    v = getattr(obs, name, None)
    a = None if v is None else np.asarray(v, np.float64).reshape(-1)
    if a is None or a.size != size:
        raise ArtifactError(f"{path}: observation {t} has no {name} of {size} values; was it saved with "
                            f"every low-dimensional observation on?")
    return a


def _descriptions(src: _Source, ep: dict) -> list[str]:
    for folder in (ep["path"], ep["variation_dir"]):
        f = folder / DESCRIPTIONS_PICKLE
        if f.is_file():
            d = load_pickle(f, src.read(f))
            if isinstance(d, str):
                d = [d]
            if isinstance(d, (list, tuple)) and d and all(isinstance(x, str) for x in d):
                return list(d)
            raise ArtifactError(f"{f} holds {type(d).__name__}, expected a list of descriptions")
    raise ArtifactError(f"no {DESCRIPTIONS_PICKLE} in {ep['path']} or {ep['variation_dir']}: the language goal is missing")


def _variation(src: _Source, ep: dict) -> int:
    f = ep["path"] / VARIATION_NUMBER_PICKLE
    if f.is_file():
        v = load_pickle(f, src.read(f))
        try:
            return int(v)
        except (TypeError, ValueError):
            raise ArtifactError(f"{f} holds {v!r}, expected the variation number") from None
    if ep["variation"] is None:
        raise ArtifactError(f"{ep['path']} has no {VARIATION_NUMBER_PICKLE} and its folder names no variation")
    return int(ep["variation"])


def _low_dim(observations: list, path: Path, offset: np.ndarray) -> dict[str, np.ndarray]:
    T = len(observations)
    pose = np.stack([_vector(o, "gripper_pose", 7, path, t) for t, o in enumerate(observations)])
    pose[:, :3] += offset
    return {
        "joint_positions": np.stack([_vector(o, "joint_positions", 7, path, t) for t, o in enumerate(observations)]),
        "joint_velocities": np.stack([_vector(o, "joint_velocities", 7, path, t) for t, o in enumerate(observations)]),
        "gripper_open": np.array([float(getattr(o, "gripper_open", 0.0) or 0.0) > 0.5 for o in observations], np.uint8),
        "finger_positions": np.stack([_vector(o, "gripper_joint_positions", 2, path, t)
                                      for t, o in enumerate(observations)]),
        "gripper_pose": pose,
        "ignore_collisions": np.array([float(getattr(o, "ignore_collisions", 0.0) or 0.0) > 0.5 for o in observations],
                                      np.uint8),
        "timestep": np.arange(T, dtype=np.int32),
    }


def _camera_params(obs: Any, cam: str, path: Path, t: int, offset: np.ndarray):
    misc = getattr(obs, "misc", None) or {}
    keys = [f"{cam}_camera_{k}" for k in ("intrinsics", "extrinsics", "near", "far")]
    missing = [k for k in keys if k not in misc]
    if missing:
        raise ArtifactError(f"{path}: observation {t} lacks {', '.join(missing)} in misc; "
                            f"camera {cam!r} was not recorded (choose --cameras among the recorded ones)")
    K, T = opencv_camera(misc[keys[0]], misc[keys[1]])
    T[:3, 3] += offset
    return K, T, float(misc[keys[2]]), float(misc[keys[3]])


def _episode_frames(src: _Source, ep: dict, observations: list, cameras: tuple[str, ...], offset: np.ndarray,
                    start: int, stop: int, size: int | None) -> tuple[dict[str, np.ndarray], int]:
    """Camera arrays of frames [start, stop) of one episode; the image size (checked square and
    equal for all cameras)."""
    out: dict[str, list] = {f"{c}_{n}": [] for c in cameras for n in ("rgb", "depth", "mask", "intrinsics", "extrinsics")}
    for t in range(start, stop):
        for c in cameras:
            K, T, near, far = _camera_params(observations[t], c, ep["path"], t, offset)
            rgb = src.image(ep["path"] / f"{c}_rgb" / f"{t}.png")
            depth = src.image(ep["path"] / f"{c}_depth" / f"{t}.png")
            mask = src.image(ep["path"] / f"{c}_mask" / f"{t}.png")
            h, w = rgb.shape[:2]
            if size is None:
                size = h
            if h != w or h != size or depth.shape[:2] != (h, w) or mask.shape[:2] != (h, w):
                raise ArtifactError(f"{ep['path']}: camera {c} frame {t} is {w}x{h} (depth {depth.shape[1]}x"
                                    f"{depth.shape[0]}, mask {mask.shape[1]}x{mask.shape[0]}); peract needs square "
                                    f"images of one size ({size}x{size})")
            out[f"{c}_rgb"].append(rgb)
            out[f"{c}_depth"].append(decode_depth(depth, near, far))
            out[f"{c}_mask"].append(decode_mask(mask))
            out[f"{c}_intrinsics"].append(K)
            out[f"{c}_extrinsics"].append(T)
    return {k: np.stack(v) for k, v in out.items()}, int(size)


def _check_files(ep: dict, cameras: tuple[str, ...], T: int) -> None:
    for c in cameras:
        for kind in ("rgb", "depth", "mask"):
            folder = ep["path"] / f"{c}_{kind}"
            if not folder.is_dir():
                raise ArtifactError(f"{ep['path']} has no {folder.name}/ folder; camera {c!r} was not saved "
                                    "(choose --cameras among the saved ones)")
            n = sum(1 for p in folder.iterdir() if p.suffix == ".png")
            if n != T:
                raise ArtifactError(f"{folder} holds {n} images for {T} observations; the episode is incomplete")


def import_rlbench(path: str | os.PathLike, out: str | os.PathLike,
                   config: RLBenchImportConfig = RLBenchImportConfig(), *, overwrite: bool = False,
                   progress: bool = False) -> dict:
    """Import the RLBench episodes under ``path`` into a demos artifact at ``out``; returns its
    manifest. Layout problems are reported (one-line ArtifactError) before ``out`` exists."""
    from tqdm import tqdm

    config = config.validated()
    root = Path(os.path.abspath(os.fspath(path)))
    episodes = find_episodes(root, config.tasks)
    check_no_overlap(out, {"RLBench folder": root})  # often the one copy a user cannot regenerate
    tasks = tuple(dict.fromkeys(ep["task"] for ep in episodes))
    offset = np.asarray(config.world_offset, np.float64)
    src = _Source(episodes[0]["variation_dir"].parent.parent)  # paths hashed as <task>/...: PATH may be a task folder
    size = None
    unlabelled = 0
    paraphrased = False
    with atomic_artifact(out, overwrite=overwrite) as tmp:
        writer = None
        for ep in tqdm(episodes, desc="import", unit="episode", disable=not progress):
            f = ep["path"] / LOW_DIM_PICKLE
            observations = _observations(load_pickle(f, src.read(f)), f)
            goal, *paraphrases = _descriptions(src, ep)
            paraphrased = paraphrased or any(p != goal for p in paraphrases)
            unlabelled += all(getattr(o, "ignore_collisions", None) is None for o in observations)
            variation = _variation(src, ep)
            _check_files(ep, config.cameras, len(observations))
            low = _low_dim(observations, f, offset)
            first, size = _episode_frames(src, ep, observations, config.cameras, offset, 0,
                                          min(BLOCK, len(observations)), size)
            if writer is None:
                writer = DemoWriter(tmp / ZARR_NAME, size, config.cameras, tasks=tasks,
                                    attrs={"split": config.split, "source": "rlbench"})
            writer.begin_episode(task=ep["task"], variation=variation, goal=goal, seed=-1, waypoints=np.zeros((0, 9)),
                                 paraphrases=paraphrases)
            for start in range(0, len(observations), BLOCK):
                stop = min(start + BLOCK, len(observations))
                cams = first if start == 0 else _episode_frames(src, ep, observations, config.cameras, offset,
                                                                start, stop, size)[0]
                writer.add_frames({**{k: v[start:stop] for k, v in low.items()}, **cams})
            writer.end_episode()
        writer.close()
        verify_store(tmp / ZARR_NAME)
        summary = demos_summary(DemoReader(tmp / ZARR_NAME, verify=False))
        summary.update({"split": config.split, "source": "rlbench", "without_collision_labels": unlabelled})
        resolved = {**asdict(config), "tasks": list(tasks), "cameras": list(config.cameras),
                    "world_offset": list(config.world_offset), "image_size": size, "source": "rlbench",
                    "source_path": str(root), "source_sha256": src.digest.hexdigest()}
        if paraphrased:   # only then: demos of one description each keep their content id
            resolved["goal_paraphrases"] = True
        manifest = make_manifest(DEMOS_KIND, resolved, schema_version=SCHEMA_VERSION, inputs={},
                                 summary=summary, store=tmp / ZARR_NAME)
        write_manifest(tmp, manifest)
    return manifest


def format_import_summary(manifest: dict, out: str | os.PathLike | None = None) -> str:
    s = manifest["summary"]
    head = (f"imported {s['episodes']} RLBench episodes ({s['frames']} frames, {len(s['tasks'])} task(s), "
            f"{s['image_size']}px, cameras {', '.join(s['cameras'])}), content id {manifest['content_id']}")
    if out is not None:
        head += f" -> {out}"
    lines = [head]
    for t, d in s["tasks"].items():
        var = ", ".join(f"{v}:{vd['episodes']}" for v, vd in d["variations"].items())
        lines.append(f"  {t}: {d['episodes']} episodes, {d['frames']} frames, variations (episodes) {var}")
    unlabelled = s.get("without_collision_labels", 0)
    if unlabelled:
        lines.append(f"warning: {unlabelled} of {s['episodes']} episodes have no collision labels (mainline RLBench "
                     "records none): their ignore_collisions is 0 at every frame, so the agent learns to avoid "
                     "collisions everywhere; PerAct's RLBench fork records them")
    lines.append("note: peract evaluates a checkpoint trained on these demos in its own PyBullet re-creation of each "
                 "task (peract eval), not in RLBench")
    return "\n".join(lines)
