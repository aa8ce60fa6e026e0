"""``export``: a demos artifact as a dataset of another toolkit.

    export_demos("runs/demos", "runs/demos-lerobot", ExportConfig(format="lerobot"))

``lerobot``: a LeRobot dataset in the current on-disk format (v3.0: ``meta/info.json`` with the
features schema, ``meta/tasks.parquet``, ``meta/episodes/``, ``meta/stats.json``, parquet frames
under ``data/`` with the camera images embedded as PNG), written by LeRobot's own
``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize`` and loadable with
``LeRobotDataset(repo_id, root=DIR)``. One LeRobot episode per demo, in the demos' order; the
tasks are the demos' language goals. Columns (docs/data-format.md, "LeRobot export"):

* ``observation.state`` (9 float32): arm joints 0-6 (rad), finger joints 9 and 10 (m);
* ``action`` (8 float32): the next frame's arm joints (rad) and commanded gripper state (1 open),
  the absolute joint-position target of a policy stepping at the dataset's rate (the last frame
  repeats itself);
* ``observation.gripper_pose`` (7 float32): tool point xyz (m) + quaternion xyzw, world frame;
* ``keyframe_action`` (9 float32): PerAct's target for the frame, the next keyframe's tool pose,
  gripper state and ignore-collisions flag;
* ``is_keyframe`` (bool): the frame is a keyframe of ``peract_data.keyframes.discover_keyframes``;
* ``observation.images.<camera>`` per camera: PNG images in the parquet files (S x S x 3 uint8), or
  with ``video`` one video stream per camera (``videos/<key>/chunk-*/file-*.mp4``, LeRobot's own
  encoder through PyAV, AV1 ``libsvtav1`` as LeRobot records; lossy, as every LeRobot video dataset).

The folder also gets a dataset card (``README.md``: the features, the tasks and how the data was
made, in the Hugging Face Hub's card layout that LeRobot pushes) and a peract ``manifest.json``
(kind ``lerobot-dataset``, input: the demos' content id), written last; the dataset is assembled
beside ``--out`` (in a folder marked as this toolkit's, which the next export removes if this one is
killed) and renamed into place. An ``--out`` that is, holds or lies inside the demos is refused.
"""
from __future__ import annotations

import json
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError, option_int
from peract_data.keyframes import KeyframeConfig, discover_keyframes
from peract_data.lerobot import LEROBOT_FORMAT, VIDEO_CODEC, lerobot_dataset_class
from peract_data.storage import (check_no_overlap, check_output, commit_folder, flat_config, make_dirs,
                                 make_manifest, make_temporary, read_manifest, remove_stale_siblings, temporary_name,
                                 write_error, write_manifest)

__all__ = ["ExportConfig", "export_demos", "lerobot_features", "format_export_summary", "FORMATS"]

FORMATS = ("lerobot",)
EXPORT_KIND = "lerobot-dataset"
STATE_NAMES = [f"joint_{i}" for i in range(7)] + ["finger_0", "finger_1"]
ACTION_NAMES = [f"joint_{i}" for i in range(7)] + ["gripper_open"]
POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
KEYFRAME_ACTION_NAMES = POSE_NAMES + ["gripper_open", "ignore_collisions"]
_LOW_DIM = ("joint_positions", "joint_velocities", "gripper_open", "finger_positions", "gripper_pose",
            "ignore_collisions")


@dataclass(frozen=True)
class ExportConfig:
    format: str = "lerobot"
    """Output format: ``lerobot`` (a LeRobot dataset, on-disk format v3.0)."""
    repo_id: str = "peract/demos"
    """Dataset name recorded in the LeRobot dataset (load it with ``LeRobotDataset(repo_id, root=DIR)``)."""
    fps: int | None = None
    """Frames per second; unset = the demos' recording rate (10 for generated demos)."""
    cameras: tuple[str, ...] = ()
    """Cameras exported as ``observation.images.<camera>``; empty = every camera of the demos."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """The heuristic marking ``is_keyframe``, as in ``peract keyframe`` (the manifest records its fields flat)."""
    image_writer_threads: int = 2
    """Threads writing the camera images while an episode is added (LeRobot's image writer)."""
    video: bool = False
    """Camera streams as video files (LeRobot's encoder through PyAV, as LeRobot records) instead of PNG images in the parquet files."""

    def validated(self, cameras: tuple[str, ...]) -> "ExportConfig":
        """A normalised copy for demos with ``cameras``; ArtifactError (one line) for a bad value."""
        if self.format not in FORMATS:
            raise ArtifactError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if not isinstance(self.repo_id, str) or not self.repo_id.strip() or " " in self.repo_id:
            raise ArtifactError(f"--repo-id must be a name like user/dataset, got {self.repo_id!r}")
        fps = None if self.fps is None else option_int(self.fps, "--fps", 1)
        chosen = tuple(self.cameras) or cameras
        unknown = [c for c in chosen if c not in cameras]
        if unknown:
            raise ArtifactError(f"unknown camera(s) {', '.join(unknown)}; the demos have {', '.join(cameras)}")
        if not isinstance(self.video, bool):
            raise ArtifactError(f"video must be true or false, got {self.video!r}")
        return ExportConfig(format=self.format, repo_id=self.repo_id.strip(), fps=fps, cameras=chosen,
                            keyframes=self.keyframes.validated(),
                            image_writer_threads=option_int(self.image_writer_threads, "--image-writer-threads", 0),
                            video=self.video)


def demos_fps(manifest: dict) -> int:
    """Recording rate of a demos artifact: its ``fps`` (imported demos), else the simulator's
    ``1 / (time_step * record_every)``, else 10 (the generator's default)."""
    cfg = manifest.get("config", {})
    if cfg.get("fps"):
        return int(round(float(cfg["fps"])))
    sim = cfg.get("sim") or {}
    if sim.get("time_step") and sim.get("record_every"):
        return int(round(1.0 / (float(sim["time_step"]) * int(sim["record_every"]))))
    return 10


FEATURE_DOCS = {
    "observation.state": "arm joints 0-6 (rad), then the two finger joints (m)",
    "observation.gripper_pose": "tool point xyz (m) and quaternion xyzw, world frame",
    "action": "the next frame's arm joints (rad) and commanded gripper state (1 open): an absolute joint target",
    "keyframe_action": "PerAct's target: the next keyframe's tool pose, gripper state and ignore-collisions flag",
    "is_keyframe": "the frame is a keyframe of PerAct's heuristic (peract_data.keyframes.discover_keyframes)",
    "observation.images": "RGB camera image",
}
"""One line per exported feature, for the dataset card."""


def lerobot_features(image_size: int, cameras: tuple[str, ...], video: bool = False) -> dict[str, dict]:
    """The LeRobot features schema of an export (``meta/info.json`` ``features``, without the
    default columns LeRobot adds: timestamp, frame_index, episode_index, index, task_index);
    ``video``: the cameras as video streams."""
    f: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        "observation.gripper_pose": {"dtype": "float32", "shape": (len(POSE_NAMES),), "names": POSE_NAMES},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES},
        "keyframe_action": {"dtype": "float32", "shape": (len(KEYFRAME_ACTION_NAMES),), "names": KEYFRAME_ACTION_NAMES},
        "is_keyframe": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for c in cameras:
        f[f"observation.images.{c}"] = {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
                                        "names": ["height", "width", "channels"]}
    return f


def episode_columns(low: dict[str, np.ndarray], keyframes: list[int]) -> dict[str, np.ndarray]:
    """Per-frame columns (T, ...) of one episode from its low-dimensional arrays."""
    q = np.asarray(low["joint_positions"], np.float64)
    T = len(q)
    nxt = np.minimum(np.arange(T) + 1, T - 1)
    g = np.asarray(low["gripper_open"], np.float64)
    pose = np.asarray(low["gripper_pose"], np.float64)
    kf = np.asarray(keyframes if len(keyframes) else [T - 1], np.int64)
    target = kf[np.minimum(np.searchsorted(kf, np.arange(T), side="right"), len(kf) - 1)]
    is_key = np.zeros(T, bool)
    is_key[np.asarray(keyframes, np.int64)] = True
    return {
        "observation.state": np.concatenate([q, low["finger_positions"]], axis=1).astype(np.float32),
        "observation.gripper_pose": pose.astype(np.float32),
        "action": np.concatenate([q[nxt], g[nxt, None]], axis=1).astype(np.float32),
        "keyframe_action": np.concatenate([pose[target], g[target, None],
                                           np.asarray(low["ignore_collisions"], np.float64)[target, None]],
                                          axis=1).astype(np.float32),
        "is_keyframe": is_key[:, None],
    }


def export_demos(demos: str | os.PathLike, out: str | os.PathLike, config: ExportConfig = ExportConfig(), *,
                 overwrite: bool = False, progress: bool = False) -> dict:
    """Export the demos artifact ``demos`` to ``out`` (see the module docstring); returns the
    manifest written beside the dataset. Every check happens before anything is written."""
    from tqdm import tqdm

    demos_manifest = read_manifest(demos, kind="demos")
    reader = DemoReader(demos)
    if reader.num_episodes == 0:
        raise ArtifactError(f"{demos} holds no episodes; generate or import some demos first")
    config = config.validated(tuple(reader.cameras))
    LeRobotDataset = lerobot_dataset_class()
    out_path = check_output(out, overwrite=overwrite)
    check_no_overlap(out_path, {"demos": demos})
    make_dirs(out_path.parent, for_out=out_path)
    remove_stale_siblings(out_path)
    work = make_temporary(*temporary_name(out_path))  # marked: a killed export's is removed by the next
    tmp = work / "dataset"  # LeRobot creates its root itself
    fps = config.fps or demos_fps(demos_manifest)
    if not progress:
        _quiet_datasets()
    episodes = []
    ds = None
    _quiet_libav()
    try:
        ds = LeRobotDataset.create(repo_id=config.repo_id, fps=fps, root=tmp, robot_type="panda",
                                   features=lerobot_features(reader.image_size, config.cameras, config.video),
                                   use_videos=config.video, image_writer_threads=config.image_writer_threads,
                                   video_backend="pyav", vcodec=VIDEO_CODEC)  # pyav: skips LeRobot's codec probe
        for e in tqdm(range(reader.num_episodes), desc="export", unit="episode", disable=not progress):
            m = reader.episode_meta(e)
            low = reader.episode_frames(e, names=list(_LOW_DIM))
            kf = discover_keyframes(low["joint_velocities"], low["gripper_open"], config.keyframes)
            cols = episode_columns(low, kf)
            images = reader.episode_frames(e, names=[f"{c}_rgb" for c in config.cameras])
            for t in range(m["num_frames"]):
                frame = {name: col[t] for name, col in cols.items()}
                for c in config.cameras:
                    frame[f"observation.images.{c}"] = images[f"{c}_rgb"][t]
                frame["task"] = m["goal"]
                ds.add_frame(frame)
            with warnings.catch_warnings():  # LeRobot's statistics of the bool column cast it, with a warning
                warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
                ds.save_episode()
            episodes.append({"lerobot_episode_index": e, "task": m["task"], "variation": m["variation"],
                             "goal": m["goal"], "seed": m["seed"],
                             "episode_index": m["episode_index"], "frames": m["num_frames"], "keyframes": len(kf)})
        ds.finalize()
        _stop_image_writer(ds)
        shutil.rmtree(tmp / "images", ignore_errors=True)  # LeRobot's scratch PNGs, now in the parquet files or videos
        resolved = {**flat_config(config), "cameras": list(config.cameras), "fps": fps,
                    "lerobot_format": LEROBOT_FORMAT, "image_size": reader.image_size}
        if not config.video:   # only then: image exports keep their configuration (and content id)
            del resolved["video"]
        else:
            resolved["video_codec"] = VIDEO_CODEC
        summary = {"episodes": len(episodes), "frames": int(sum(d["frames"] for d in episodes)),
                   "keyframes": int(sum(d["keyframes"] for d in episodes)), "tasks": len(set(reader.goals)),
                   "fps": fps, "per_episode": episodes}
        manifest = make_manifest(EXPORT_KIND, resolved, schema_version=1, inputs={"demos": demos_manifest["content_id"]},
                                 summary=summary)
        (tmp / "README.md").write_text(dataset_card(json.loads((tmp / "meta" / "info.json").read_text()),
                                                    demos_manifest, manifest))
        write_manifest(tmp, manifest)
        commit_folder(tmp, out_path, overwrite=overwrite)
    except BaseException as e:
        _stop_image_writer(ds)
        if isinstance(e, OSError):  # disk full, read-only: one line, nothing left
            raise write_error(e, out_path) from None
        raise
    finally:
        _restore_libav()
        shutil.rmtree(work, ignore_errors=True)
    return manifest


def _quiet_libav() -> None:
    """FFmpeg's and the AV1 encoder's errors only while LeRobot encodes and joins videos (their
    configuration notes are no news)."""
    import av  # noqa: PLC0415 - LeRobot's video dependency, imported with it

    av.logging.set_libav_level(av.logging.ERROR)
    os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1's own log: errors


def _restore_libav() -> None:
    import av  # noqa: PLC0415 - LeRobot's video dependency, imported with it

    av.logging.set_libav_level(av.logging.INFO)   # FFmpeg's default


def dataset_card(info: dict, demos_manifest: dict, manifest: dict) -> str:
    """The dataset card (``README.md``) of an export: the Hub's card front matter as LeRobot writes it,
    then how the data was made, its tasks and its features."""
    cfg, demos_cfg, summary = manifest["config"], demos_manifest.get("config", {}), manifest["summary"]
    if demos_cfg.get("source") == "rlbench":
        made = (f"Imported from RLBench's saved demos (`peract import rlbench`, {demos_cfg.get('fps')} fps, files' "
                f"sha256 {demos_cfg.get('source_sha256', '?')[:16]}), with RLBench's world moved by "
                f"{demos_cfg.get('world_offset')} m onto peract's workspace.")
    else:
        made = ("Oracle demonstrations recorded by `peract generate` in PyBullet (a Franka Panda, planned motions "
                f"through scripted waypoints), split `{demos_cfg.get('split', '?')}`, seed {demos_cfg.get('seed', '?')}, "
                f"{demos_cfg.get('image_size', '?')} px cameras.")
    goals: dict[tuple[str, str], int] = {}
    for ep in summary["per_episode"]:
        goals[(ep["task"], ep["goal"])] = goals.get((ep["task"], ep["goal"]), 0) + 1
    streams = f"video ({cfg['video_codec']}, LeRobot's encoder through PyAV)" if cfg.get("video") else "PNG in the parquet files"
    lines = [
        "---", "license: apache-2.0", "tags:", "- LeRobot", "- peract", "task_categories:", "- robotics",
        "configs:", "- config_name: default", "  data_files: data/*/*.parquet", "---", "",
        f"# {cfg['repo_id']}", "",
        "This dataset was created using [LeRobot](https://github.com/huggingface/lerobot)'s dataset writer by "
        f"`peract export` (LeRobot format {LEROBOT_FORMAT}).", "",
        "## How the data was made", "",
        made,
        f"Demos content id `{demos_manifest.get('content_id')}` (made by {demos_manifest.get('created_by', 'peract')}); "
        f"{summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps, {summary['keyframes']} "
        f"keyframes; camera streams as {streams}.", "",
        "## Tasks", "", "| task | language goal | episodes |", "|---|---|---|",
        *(f"| {task} | {goal} | {n} |" for (task, goal), n in goals.items()), "",
        "## Features", "", "| feature | dtype | shape | what it is |", "|---|---|---|---|",
    ]
    for name, f in info["features"].items():
        doc = FEATURE_DOCS.get(name, FEATURE_DOCS["observation.images"] if name.startswith("observation.images.")
                               else "LeRobot's default column")
        lines.append(f"| `{name}` | {f['dtype']} | {list(f['shape'])} | {doc} |")
    lines += ["", "## Dataset structure", "", "[meta/info.json](meta/info.json):", "```json",
              json.dumps(info, indent=4), "```", ""]
    return "\n".join(lines)


def _stop_image_writer(ds) -> None:
    if ds is not None and getattr(ds, "image_writer", None) is not None:
        ds.stop_image_writer()


def _quiet_datasets() -> None:
    try:
        import datasets

        datasets.disable_progress_bars()
    except Exception:  # pragma: no cover - cosmetic
        pass


def format_export_summary(manifest: dict, out: str | os.PathLike | None = None) -> str:
    s = manifest["summary"]
    where = f" -> {out}" if out is not None else ""
    images = "video" if manifest["config"].get("video") else "images"
    return (f"exported {s['episodes']} episodes ({s['frames']} frames, {s['keyframes']} keyframes, {s['tasks']} tasks, "
            f"{s['fps']} fps, cameras as {images}) as a LeRobot {manifest['config']['lerobot_format']} dataset "
            f"{manifest['config']['repo_id']}{where}")
