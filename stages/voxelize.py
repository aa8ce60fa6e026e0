"""The ``voxelize`` stage: turn (input frame -> target keyframe) samples into training shards.

    voxelize_demos("runs/demos", "runs/keyframes", "runs/voxels", VoxelizeConfig())  # the default model's grid

For every sample of a keyframes artifact (``stages.keyframe``) this stage

* reads the input frame's cameras (every camera of the demos store: rgb, depth, K, T), back-projects
  them into one world-frame point cloud and voxelizes it over ``VoxelizeConfig.scene_bounds``
  (``peract_data.scene.SCENE_BOUNDS`` by default) straight into sparse voxels (``peract_data.voxels.sparse_from_points``:
  flat index + quantised point-mean offset + RGB, 10 bytes per occupied voxel);
* computes the proprioception of the input frame;
* takes the target action from the **target** keyframe of the same episode: its ``gripper_pose``
  (tool point, xyz + quaternion xyzw), ``gripper_open`` and ``ignore_collisions`` (the flag of the
  motion that reached the keyframe; the reference PerAct takes it from the input frame, a known bug)
  and discretises it (``peract_data.actions.discretize``: voxel index, 3 Euler bins, two flags);
* with ``augment_copies = K`` also stores K SE(3)-augmented copies of the sample
  (``peract_data.augmentation.augment_sample`` applied to the raw point cloud *and* the target
  pose; deterministic from ``config.seed`` and the sample id).

Proprioception and the point cloud: ``peract_data.observation`` (shared with evaluation).

Output: ``<out>/shards.zarr`` (layout in docs/data-format.md, "The voxels artifact") and
``<out>/manifest.json`` (kind ``voxels``; inputs ``{"demos": id, "keyframes": id}``). Samples are
stored in canonical order - the keyframe artifact's sample order (episodes in demos order), each
original sample followed by its augmented copies - whatever ``workers`` is.
"""
from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from peract_data.actions import ROTATION_BINS, ROTATION_CONVENTION, ActionSpace, discretize
from peract_data.augmentation import AugmentConfig, augment_sample
from peract_data.dataset import (FORMAT, KIND, SAMPLE_COLUMNS, SCHEMA_VERSION, STORE, VOXEL_CHUNK, VOXEL_SHARD_CHUNKS,
                                  RaggedArrayWriter)
from peract_data.demo_store import DemoReader, robot_visual_meshes_of, task_modules_of
from peract_data.errors import ArtifactError, option_int
from peract_data.keyframes import open_samples
from peract_data.language import encode_with_paraphrases
from peract_data.language import stage_encoder as _encoder
from peract_data.observation import EPISODE_LENGTH, PROPRIO_FIELDS, fused_point_cloud, proprio_vector
from peract_data.parallel import imap_spawn
from peract_data.scene import SCENE_BOUNDS
from peract_data.storage import (
    atomic_artifact, check_output, code_version, create_array, disk_bytes, make_manifest, open_group, verify_store,
    write_manifest,
)
from peract_data.voxels import sparse_from_points
from peract_model.peract.config import DEFAULT_PRESET, PRESETS as MODEL_PRESETS

__all__ = ["VoxelizeConfig", "voxelize_demos", "format_voxelize_summary"]

MAX_AUGMENT_COPIES = 1000
"""Bound of ``augment_copies``: a worker holds all copies of an episode's samples in memory."""


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

DEFAULT_MODEL = MODEL_PRESETS[DEFAULT_PRESET]
"""The model that ``TrainConfig()`` trains: its grid is voxelize's default, so the two stages agree."""


@dataclass(frozen=True)
class VoxelizeConfig:
    voxel_size: int = DEFAULT_MODEL.voxel_size
    """V: voxels per axis over ``scene_bounds`` (100 -> 1 cm, the paper's grid); a recipe's is its model
    preset's, the default the default preset's. Must be a multiple of ``patch_size``."""
    augment_copies: int = 0
    """K: SE(3)-augmented copies stored per sample besides the original (0 = none; on-the-fly
    augmentation at training time is the alternative, see peract_data.dataset)."""
    shard_size: int = 512
    """Samples per chunk of the per-sample columns ``samples/*`` (random access reads whole chunks)."""
    workers: int = 1
    """Worker processes (spawn start method), parallel over episodes. Does not change the data."""
    language_encoder: str = "minilm"
    """Language encoder for the goals (``peract_data.language.get_encoder``): minilm, hash, hash:DIM,
    clip:PATH."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Translation / yaw ranges of the stored augmented copies (Appendix E defaults)."""
    seed: int = 0
    """Seed of the augmented copies: copy c of sample s draws from SeedSequence([seed, s, c])."""
    patch_size: int = DEFAULT_MODEL.patch_size
    """The model's patch size; only checked (``voxel_size % patch_size == 0``)."""
    episode_length: int = EPISODE_LENGTH
    """Action budget used to normalise the proprio time: ``(1 - t / (episode_length - 1)) * 2 - 1``."""
    scene_bounds: tuple[float, ...] = SCENE_BOUNDS
    """The box the grid covers, world frame: x, y, z min then max, metres (``peract_data.scene.SCENE_BOUNDS``)."""

    def validated(self) -> "VoxelizeConfig":
        """A normalised copy; ArtifactError (one line, naming the fix) for a bad value."""
        v = option_int(self.voxel_size, "--voxel-size", 1)
        p = option_int(self.patch_size, "--patch-size", 1)
        if v % p:
            lo, hi = (v // p) * p, (v // p + 1) * p
            sugg = f"{lo} or {hi}" if lo else f"{hi}"
            raise ArtifactError(f"--voxel-size {v} is not a multiple of the model's patch size {p}; use {sugg}")
        if v > 1290:  # flat int32 index
            raise ArtifactError(f"--voxel-size {v} is too large (at most 1290 for int32 voxel indices)")
        k = option_int(self.augment_copies, "--augment-copies", 0)
        if k > MAX_AUGMENT_COPIES:
            raise ArtifactError(f"--augment-copies must be <= {MAX_AUGMENT_COPIES}, got {k} (every copy is held in "
                                "memory and stored as a whole sample); train with on-the-fly augmentation instead")
        s = option_int(self.shard_size, "--shard-size", 1)
        w = option_int(self.workers, "--workers", 1)
        seed = option_int(self.seed, "--seed", 0)
        el = option_int(self.episode_length, "episode length", 2)
        if not isinstance(self.language_encoder, str) or not self.language_encoder.strip():
            raise ArtifactError("--language-encoder must be a name (minilm, hash, hash:DIM or clip:PATH)")
        aug = self.augment
        if isinstance(aug, Mapping):
            try:
                aug = AugmentConfig(**aug)
            except (TypeError, ValueError) as e:
                raise ArtifactError(f"invalid augmentation settings: {e}") from None
        return VoxelizeConfig(voxel_size=v, augment_copies=k, shard_size=s, workers=w,
                              language_encoder=self.language_encoder.strip(), augment=aug, seed=seed,
                              patch_size=p, episode_length=el, scene_bounds=_scene_bounds(self.scene_bounds))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "VoxelizeConfig":
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        if isinstance(kw.get("augment"), Mapping):
            kw["augment"] = AugmentConfig(**kw["augment"])
        return cls(**kw)


def _scene_bounds(value) -> tuple[float, ...]:
    """Six floats, each min below its max; ArtifactError naming the fix otherwise."""
    fix = "give --scene-bounds as six numbers XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX in metres"
    try:
        b = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ArtifactError(f"--scene-bounds {value!r} is not a list of numbers; {fix}") from None
    if len(b) != 6 or not all(np.isfinite(b)):
        raise ArtifactError(f"--scene-bounds needs 6 finite numbers, got {','.join(map(str, b))}; {fix}")
    if not all(lo < hi for lo, hi in zip(b[:3], b[3:])):
        raise ArtifactError(f"--scene-bounds {','.join(map(str, b))}: each minimum must be below its maximum; {fix}")
    return b


# ---------------------------------------------------------------------------------------------
# One episode (in-process or in a spawn worker)
# ---------------------------------------------------------------------------------------------

_READERS: dict[str, Any] = {}


def _reader(path: str, cid: str):
    key = f"{path}\0{cid}"
    r = _READERS.get(key)
    if r is None:
        _READERS.clear()
        r = _READERS[key] = DemoReader(path, verify=False)
    return r


def _frame_cloud(cams: Mapping[str, np.ndarray], j: int, cameras: Sequence[str]):
    """World points (P, 3) float32 and RGB (P, 3) uint8 of row j of a read_frames result."""
    return fused_point_cloud(*([cams[f"{c}_{n}"][j] for c in cameras] for n in ("depth", "intrinsics", "extrinsics", "rgb")))


def _episode_inputs(reader, e: int, frames: np.ndarray, targets: np.ndarray, cameras: Sequence[str]):
    """Episode ``e``'s low-dimensional state, its input frames' camera arrays and the row of each
    input frame in them; ArtifactError when the keyframes name frames the episode does not have."""
    low = reader.episode_frames(e, names=["gripper_open", "finger_positions", "gripper_pose", "ignore_collisions"])
    n_frames = len(low["gripper_open"])
    if len(frames) and (frames.min() < 0 or max(frames.max(), targets.max()) >= n_frames):
        raise ArtifactError(f"keyframes refer to frame {int(max(frames.max(), targets.max()))} of episode {e}, "
                            f"which has {n_frames} frames: rerun peract keyframe on these demos")
    unique = np.unique(frames)
    names = [f"{c}_{n}" for c in cameras for n in ("rgb", "depth", "intrinsics", "extrinsics")]
    cams = reader.read_frames(int(reader.episode_starts[e]) + unique, names=names)
    return low, cams, {int(f): j for j, f in enumerate(unique)}


def _voxelize_episode(job: Mapping[str, Any]) -> dict:
    """Voxelize every sample (and its augmented copies) of one episode; returns numpy arrays."""
    cfg = VoxelizeConfig.from_dict(job["config"])
    reader = _reader(job["demos"], job["demos_id"])
    e = int(job["episode"])
    bounds = tuple(job["bounds"])
    V = cfg.voxel_size
    space = ActionSpace(bounds=bounds, voxel_size=V, rotation_bins=ROTATION_BINS)
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    source = np.asarray(job["source"], np.int64)
    frames = np.asarray(job["frame"], np.int64)
    targets = np.asarray(job["target"], np.int64)
    kinds = np.asarray(job["kind"], np.uint8)
    keyframes = np.asarray(job["keyframes"], np.int64)
    cameras = list(reader.cameras)

    low, cams, row_of = _episode_inputs(reader, e, frames, targets, cameras)
    clouds: dict[int, tuple] = {}
    original: dict[int, Any] = {}
    n_out = len(frames) * (1 + cfg.augment_copies)
    cols = {name: np.zeros((n_out,) + shape, dtype) for name, (dtype, shape) in SAMPLE_COLUMNS.items()
            if name not in ("voxel_ends", "task", "variation", "lang_index", "episode")}
    parts_index, parts_xyz, parts_rgb, counts = [], [], [], []
    tries = gave_up = clipped = 0
    r = 0
    for s in range(len(frames)):
        f, tgt = int(frames[s]), int(targets[s])
        if f not in clouds:
            clouds[f] = _frame_cloud(cams, row_of[f], cameras)
            original[f] = sparse_from_points(clouds[f][0], clouds[f][1], bounds, V)
        step = int(np.searchsorted(keyframes, tgt))  # keyframes before the target = actions already taken
        proprio = proprio_vector(low["gripper_open"][f], low["finger_positions"][f], step, cfg.episode_length)
        pose = np.asarray(low["gripper_pose"][tgt], np.float64)
        g_open = int(low["gripper_open"][tgt])
        collide = int(low["ignore_collisions"][tgt])
        if not (np.all(pose[:3] >= lo) and np.all(pose[:3] <= hi)):
            clipped += 1
        for c in range(1 + cfg.augment_copies):
            if c == 0:
                sv, p, q, M = original[f], pose[:3], pose[3:], np.eye(4)
            else:
                rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, int(source[s]), c]))
                pts, p, q, info = augment_sample(clouds[f][0], pose[:3], pose[3:], rng, cfg.augment, bounds)
                tries += info.tries
                gave_up += int(info.gave_up)
                M = info.matrix
                sv = sparse_from_points(pts, clouds[f][1], bounds, V)
            a = discretize(p, q, g_open, collide, space)
            cols["frame"][r], cols["target_frame"][r], cols["kind"][r] = f, tgt, kinds[s]
            cols["copy"][r], cols["source"][r], cols["keyframe_step"][r] = c, source[s], step
            cols["proprio"][r] = proprio
            cols["translation"][r] = a.translation
            cols["rotation"][r] = a.rotation
            cols["gripper_open"][r] = a.gripper_open
            cols["ignore_collisions"][r] = a.ignore_collisions
            cols["target_pose"][r] = np.concatenate([p, q])
            cols["augment_matrix"][r] = M
            parts_index.append(sv.indices)
            parts_xyz.append(sv.xyz)
            parts_rgb.append(sv.rgb)
            counts.append(len(sv))
            r += 1
    cat = (lambda parts, shape, dt: np.concatenate(parts) if parts else np.zeros(shape, dt))
    return {
        "episode": e,
        "columns": cols,
        "counts": np.asarray(counts, np.int64),
        "index": cat(parts_index, (0,), np.int32),
        "xyz": cat(parts_xyz, (0, 3), np.uint8),
        "rgb": cat(parts_rgb, (0, 3), np.uint8),
        "tries": tries, "gave_up": gave_up, "clipped": clipped,
    }


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------

def _jobs(demos_path: str, demos_id: str, kf, reader, config: VoxelizeConfig) -> list[dict]:
    samples = kf.samples
    ep = np.asarray(samples["episode"], np.int64)
    if len(ep) and (ep.min() < 0 or ep.max() >= reader.num_episodes):
        raise ArtifactError(f"the keyframes refer to episode {int(ep.max())} but the demos hold "
                            f"{reader.num_episodes}: rerun peract keyframe on {demos_path}")
    order = np.argsort(ep, kind="stable")  # keyframe artifacts list samples by episode already
    jobs = []
    cfg = config.to_dict()
    bounds = list(config.scene_bounds)
    for e in np.unique(ep):
        rows = order[ep[order] == e]
        jobs.append({
            "demos": demos_path, "demos_id": demos_id, "episode": int(e), "config": cfg, "bounds": bounds,
            "source": rows.tolist(), "frame": samples["frame"][rows].tolist(),
            "target": samples["target"][rows].tolist(), "kind": samples["kind"][rows].tolist(),
            "keyframes": np.asarray(kf.keyframes(int(e)), np.int64).tolist(),
        })
    return jobs


def _results(jobs: list[dict], config: VoxelizeConfig, progress: bool) -> Iterable[dict]:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="voxelize", unit="episode", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    try:
        # Ordered, so the output does not depend on the worker count.
        for res in imap_spawn(_voxelize_episode, jobs, config.workers, initializer=_worker_init):
            yield res
            bar.update()
    finally:
        bar.close()


def _gather(results: Iterable[dict], writers: dict, task_index: np.ndarray, variation: np.ndarray,
            goal_index: np.ndarray) -> tuple[dict[str, np.ndarray], int, tuple[int, int, int]]:
    """Append every episode's voxels (in order) to ``writers``; return the per-sample columns, the
    number of voxels and the augmentation counts (draws, gave up, targets outside the bounds)."""
    cols: dict[str, list[np.ndarray]] = {name: [] for name in SAMPLE_COLUMNS}
    tries = gave_up = clipped = 0
    total = 0
    for res in results:
        e = int(res["episode"])
        n = len(res["counts"])
        for name, arr in res["columns"].items():
            cols[name].append(arr)
        cols["voxel_ends"].append(total + np.cumsum(res["counts"]))
        total += int(res["counts"].sum())
        cols["task"].append(np.full(n, task_index[e], np.int32))
        cols["variation"].append(np.full(n, variation[e], np.int32))
        cols["lang_index"].append(np.full(n, goal_index[e], np.int32))
        cols["episode"].append(np.full(n, e, np.int64))
        for name in ("index", "xyz", "rgb"):
            writers[name].append(res[name])
        tries += res["tries"]
        gave_up += res["gave_up"]
        clipped += res["clipped"]
    n_vox = {name: w.close() for name, w in writers.items()}
    assert len(set(n_vox.values())) == 1 and n_vox["index"] == total
    columns = {name: (np.concatenate(parts).astype(SAMPLE_COLUMNS[name][0], copy=False) if parts else
                      np.zeros((0,) + SAMPLE_COLUMNS[name][1], SAMPLE_COLUMNS[name][0]))
               for name, parts in cols.items()}
    return columns, total, (tries, gave_up, clipped)


def _write_table(group, columns: Mapping[str, np.ndarray], rows_per_chunk: int) -> None:
    """One array per column in ``group``, chunked by ``rows_per_chunk`` rows."""
    for name, arr in columns.items():
        a = create_array(group, name, shape=arr.shape, dtype=arr.dtype, chunks=(rows_per_chunk,) + arr.shape[1:])
        if len(arr):
            a[...] = arr


def voxelize_demos(demos: str | os.PathLike, keyframes: str | os.PathLike, out: str | os.PathLike,
                   config: VoxelizeConfig = VoxelizeConfig(), *, overwrite: bool = False,
                   progress: bool = False) -> dict:
    """Voxelize every sample of ``keyframes`` (extracted from ``demos``) into a voxels artifact at
    ``out``; returns its manifest. Every check happens before anything is written."""
    config = config.validated()
    demos_manifest, kf_manifest, reader, kf = open_samples(demos, keyframes, out)
    out_path = check_output(out, overwrite=overwrite)
    demos_path = str(Path(os.path.abspath(os.fspath(demos))))
    jobs = _jobs(demos_path, demos_manifest["content_id"], kf, reader, config)
    encoder = _encoder(config.language_encoder)
    goals, tokens, mask, pooled, goal_index, paraphrase_rows = encode_with_paraphrases(
        reader.goals, reader.goal_paraphrases, encoder)
    V = config.voxel_size
    resolved = config.to_dict()
    robot_meshes = robot_visual_meshes_of(demos_manifest)
    resolved.update({"cameras": list(reader.cameras),
                     "robot_visual_meshes": robot_meshes,
                     "rotation_bins": ROTATION_BINS, "rotation_convention": ROTATION_CONVENTION,
                     "language_dim": int(encoder.dim),
                     "proprio": list(PROPRIO_FIELDS)})
    task_modules = task_modules_of(demos_manifest)
    if task_modules:   # only then: the suite's own data keeps its config (and content id)
        resolved["task_modules"] = task_modules
    identity = {k: v for k, v in resolved.items() if k != "workers"}
    version = code_version()
    inputs = {"demos": demos_manifest["content_id"], "keyframes": kf_manifest["content_id"]}
    task_index = np.asarray(reader.meta["task_index"], np.int32)
    variation = np.asarray(reader.meta["variation"], np.int32)

    with atomic_artifact(out_path, overwrite=overwrite) as tmp:
        store = Path(tmp) / STORE
        g = open_group(store, "w-")
        vg = g.create_group("voxels")
        writers = {
            "index": RaggedArrayWriter(vg, "index", np.int32, (), VOXEL_CHUNK, VOXEL_SHARD_CHUNKS),
            "xyz": RaggedArrayWriter(vg, "xyz", np.uint8, (3,), VOXEL_CHUNK, VOXEL_SHARD_CHUNKS),
            "rgb": RaggedArrayWriter(vg, "rgb", np.uint8, (3,), VOXEL_CHUNK, VOXEL_SHARD_CHUNKS),
        }
        columns, total, (tries, gave_up, clipped) = _gather(_results(jobs, config, progress), writers, task_index,
                                                            variation, goal_index)
        S = len(columns["voxel_ends"])
        _write_table(g.create_group("samples"), columns, max(1, min(config.shard_size, S)))
        language = {"tokens": tokens.astype(np.float32), "mask": mask.astype(bool),
                    "pooled": pooled.astype(np.float32)}
        _write_table(g.create_group("language"), language, max(len(goals), 1))
        counts = np.diff(np.concatenate([[0], columns["voxel_ends"]]))
        g.update_attributes({
            "format": FORMAT, "schema_version": SCHEMA_VERSION, "voxel_size": V,
            "scene_bounds": list(config.scene_bounds), "tasks": list(reader.tasks), "cameras": list(reader.cameras),
            "image_size": int(reader.image_size), "robot_visual_meshes": robot_meshes, "goals": list(goals),
            "language_encoder": encoder.name, "language_dim": int(encoder.dim),
            "max_tokens": int(encoder.max_tokens), "rotation_bins": ROTATION_BINS,
            "rotation_convention": ROTATION_CONVENTION,
            "proprio": list(PROPRIO_FIELDS), "episode_length": config.episode_length,
            "num_samples": S, "num_voxels": total, "voxel_chunk": VOXEL_CHUNK,
            "voxel_shard": VOXEL_CHUNK * VOXEL_SHARD_CHUNKS, "shard_size": config.shard_size,
            "augment_copies": config.augment_copies, **({"task_modules": task_modules} if task_modules else {}),
            **({"paraphrase_rows": paraphrase_rows} if paraphrase_rows else {}),
        })
        verify_store(store)
        summary = _summary(columns, counts, reader, config, disk_bytes(store), tries, gave_up, clipped)
        manifest = make_manifest(KIND, resolved, schema_version=SCHEMA_VERSION, inputs=inputs,
                                 summary=summary, identity=identity, version=version, store=store)
        write_manifest(tmp, manifest)
    return manifest


def _summary(columns: dict, counts: np.ndarray, reader, config: VoxelizeConfig, store_bytes: int,
             tries: int, gave_up: int, clipped: int) -> dict:
    V = config.voxel_size
    S = len(counts)
    per_task: dict[str, dict] = {}
    for t_i, task in enumerate(reader.tasks):
        sel = columns["task"] == t_i
        orig = sel & (columns["copy"] == 0)
        per_task[task] = {
            "samples": int(sel.sum()),
            "keyframe_pairs": int((orig & (columns["kind"] == 0)).sum()),
            "demo_augmented": int((orig & (columns["kind"] == 1)).sum()),
            "augmented_copies": int((sel & (columns["copy"] > 0)).sum()),
            "episodes": int(len(np.unique(columns["episode"][sel]))),
        }
    occ = counts / float(V ** 3) if S else np.zeros(0)
    n_copies = int((columns["copy"] > 0).sum())
    return {
        "samples": S,
        "original_samples": S - n_copies,
        "voxels": int(counts.sum()),
        "voxel_size": V,
        "bytes_per_sample": round(store_bytes / S, 1) if S else 0,
        "sparse_bytes_per_sample": round(10.0 * counts.sum() / S, 1) if S else 0,
        "dense_bytes_per_sample": 4 * 10 * V ** 3,
        "store_bytes": store_bytes,
        "occupancy": {"mean": round(float(occ.mean()), 6) if S else 0.0,
                      "min": round(float(occ.min()), 6) if S else 0.0,
                      "max": round(float(occ.max()), 6) if S else 0.0,
                      "voxels_per_sample": round(float(counts.mean()), 1) if S else 0.0},
        "augmentation": {"copies": config.augment_copies, "augmented_samples": n_copies, "draws": int(tries),
                         "mean_draws": round(tries / n_copies, 3) if n_copies else 0.0, "gave_up": int(gave_up)},
        "targets_outside_bounds": int(clipped),
        "tasks": per_task,
    }


# ---------------------------------------------------------------------------------------------
# Reporting and `peract info`
# ---------------------------------------------------------------------------------------------

def format_voxelize_summary(manifest: dict, out: str | os.PathLike | None = None) -> str:
    s = manifest["summary"]
    head = f"wrote {s['samples']} samples" + (f" to {out}" if out is not None else "")
    lines = [f"{head} (voxels {s['voxel_size']}^3, content id {manifest['content_id']})",
             f"bytes/sample on disk: {s['bytes_per_sample']:.0f} (dense float32 grid: {s['dense_bytes_per_sample']})  "
             f"occupancy: {100 * s['occupancy']['mean']:.2f} %  ({s['occupancy']['voxels_per_sample']:.0f} voxels/sample)"]
    a = s["augmentation"]
    if a["copies"]:
        lines.append(f"augmented copies: {a['augmented_samples']}  draws: {a['draws']}  gave up: {a['gave_up']}")
    width = max([4] + [len(t) for t in s["tasks"]])
    lines.append(f"{'task':<{width}}  {'samples':>7}  {'pairs':>5}  {'demo-aug':>8}  {'copies':>6}")
    for t, d in s["tasks"].items():
        lines.append(f"{t:<{width}}  {d['samples']:>7}  {d['keyframe_pairs']:>5}  {d['demo_augmented']:>8}  "
                     f"{d['augmented_copies']:>6}")
    return "\n".join(lines)
