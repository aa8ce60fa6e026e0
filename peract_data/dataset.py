"""Training data from a voxels artifact (``stages.voxelize``): dense batches and task-uniform sampling.

    ds = VoxelShards("runs/voxels")
    sampler = TaskUniformSampler(ds.task_ids, batch_size=4, seed=0)
    for indices in sampler:                  # infinite
        b = ds.batch(indices)                # dict of torch tensors, voxels (4, 10, V, V, V)
        loss = peract_loss(model(b["voxels"], b["proprio"], b["lang_tokens"], b["lang_mask"]),
                           loss_targets(b))

:class:`VoxelShards` keeps the small per-sample columns and the language table in memory and
reads the sparse voxels of a batch with a few zarr calls: the chunks the batch touches are grouped
into runs of adjacent chunks, one read per run and array, issued from a small thread pool; then one
:func:`peract_data.voxels.densify_batch` builds the dense grids. Each chunk (65,536 voxels) is
decoded once per batch; an optional LRU cache of decoded chunks (``cache_chunks``) avoids decoding
them again in later batches (worth it when the whole dataset fits: ~0.64 MB per cached chunk).

On-the-fly augmentation (``batch(..., augment=AugmentConfig(), rng=np.random.Generator)``) applies
``augment_sample`` to the *stored voxel means* (one point per occupied voxel) and the target pose,
re-voxelizes the moved points and re-discretises the target. Because the stored points are already
one per voxel, yaws that are not multiples of 90 degrees leave some aliasing (two moved points in
one voxel, a neighbour left empty); the offline copies of ``voxelize --augment-copies`` augment the
raw camera points and have none. Proprioception is not changed by augmentation (it holds no pose).

Batches hold, as torch tensors with a leading batch dimension:

``voxels`` (B, 10, V, V, V) float32; ``proprio`` (B, 4) float32 (gripper_open, finger_0, finger_1,
time); ``lang_tokens`` (B, 77, D) float32; ``lang_mask`` (B, 77) bool; targets ``translation``
(B, 3) long, ``rotation`` (B, 3) long, ``gripper_open`` (B,) long, ``ignore_collisions`` (B,) long,
``target_pose`` (B, 7) float64, ``translation_coord`` (B, 3) float32 (the target position in
continuous voxel coordinates, ``peract_data.voxels.point_to_voxel_coordinate``); ids ``index``,
``task``, ``variation``, ``lang_index``, ``episode``, ``frame``, ``target_frame``, ``kind``, ``copy`` (B,) long. :func:`loss_targets` renames the targets
to the keys of ``peract_model.losses.peract_loss``.
"""
from __future__ import annotations

import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch

from .actions import LEGACY_ROTATION_CONVENTION, ROTATION_BINS, ActionSpace, discretize
from .augmentation import augment_sample
from .errors import ArtifactError
from .observation import EPISODE_LENGTH
from .scene import LEGACY_ROBOT_VISUAL_MESHES
from .storage import check_attributes, chunk_errors, create_array, open_group, read_manifest, verify_store
from .voxels import (SparseVoxels, _bounds_np, densify_batch, point_to_voxel_coordinate, unflatten_index,
                     voxelize_points)

__all__ = ["VoxelShards", "TaskUniformSampler", "loss_targets", "RaggedArrayWriter", "SAMPLE_COLUMNS", "CONTRACT_FIELDS",
           "task_modules_contract",
           "voxels_contract", "check_contract"]

KIND = "voxels"
SCHEMA_VERSION = 1
STORE = "shards.zarr"
FORMAT = "peract-voxels"
VOXEL_CHUNK = 65536
"""Entries (occupied voxels) per inner chunk of the ``voxels/*`` arrays."""
VOXEL_SHARD_CHUNKS = 16
"""Inner chunks per shard file of the ``voxels/*`` arrays (1,048,576 voxels, ~10 MB raw)."""

# name -> (dtype, per-sample shape): every column a training-sample table (voxels or frames) can hold
SAMPLE_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "voxel_ends": ("int64", ()),          # voxels: exclusive end of the sample's rows in voxels/*
    "frame_row": ("int64", ()),           # frames: row of images/* holding the input frame
    "task": ("int32", ()),                # index into attrs["tasks"]
    "variation": ("int32", ()),
    "lang_index": ("int32", ()),          # row of language/* (the episode's goal)
    "episode": ("int64", ()),             # episode index in the demos store
    "frame": ("int64", ()),               # input frame, episode-local
    "target_frame": ("int64", ()),        # target keyframe, episode-local
    "kind": ("uint8", ()),                # 0 keyframe pair, 1 demo augmentation
    "copy": ("int32", ()),                # voxels: 0 original, 1..K augmented copies
    "source": ("int64", ()),              # row of the keyframe artifact's samples/* it came from
    "keyframe_step": ("int32", ()),       # t: position of the target in the episode's keyframe list
    "proprio": ("float32", (4,)),         # gripper_open, finger_0, finger_1, time
    "translation": ("int32", (3,)),       # voxels: target voxel (i, j, k)
    "rotation": ("int32", (3,)),          # target Euler bins (roll, pitch, yaw)
    "gripper_open": ("uint8", ()),        # target gripper state, 1 = open
    "ignore_collisions": ("uint8", ()),   # target keyframe's flag, 1 = ignore collisions
    "target_pose": ("float64", (7,)),     # continuous target: xyz (m) + quaternion xyzw (augmented for copies)
    "augment_matrix": ("float64", (4, 4)),  # voxels: world-frame transform applied (identity for originals)
}


def sample_columns(*names: str) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The :data:`SAMPLE_FIELDS` of an artifact's ``samples/*`` table, in its order."""
    return {name: SAMPLE_FIELDS[name] for name in names}


SAMPLE_COLUMNS = sample_columns("voxel_ends", "task", "variation", "lang_index", "episode", "frame", "target_frame",
                                "kind", "copy", "source", "keyframe_step", "proprio", "translation", "rotation",
                                "gripper_open", "ignore_collisions", "target_pose", "augment_matrix")
"""The voxels artifact's ``samples/*`` columns."""
VOXEL_ARRAYS = ("index", "xyz", "rgb")
ID_COLUMNS = ("task", "variation", "lang_index", "episode", "frame", "target_frame", "kind", "copy")
_THREADS = 3


def _inner_chunk(array) -> int:
    from zarr.codecs import ShardingCodec

    codecs = array.metadata.codecs
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        return int(codecs[0].chunk_shape[0])
    return int(array.metadata.chunk_grid.chunk_shape[0])


class VoxelShards:
    """A voxels artifact (folder with ``manifest.json`` and ``shards.zarr``) as a dataset.

    On open it checks the manifest (content id), the group attributes against its checksum and the
    arrays' shapes against them; ``verify=True`` also that every chunk (and every inner chunk of
    each shard) exists. A chunk that fails to decode is a one-line ArtifactError. ``device``: where
    :meth:`batch` builds the dense grids (default CPU). ``cache_chunks``: decoded voxel chunks kept
    in an LRU cache (0 = off). Safe to pass to DataLoader workers, spawned or forked (the zarr
    handles and thread pool are reopened in each process: a forked pool has no threads)."""

    def __init__(self, path: str | os.PathLike, *, verify: bool = True, device=None, cache_chunks: int = 0):
        self.path = Path(path)
        self.manifest = read_manifest(self.path, kind=KIND)
        self.content_id: str = self.manifest["content_id"]
        self.store = self.path / STORE
        if not self.store.exists():
            raise ArtifactError(f"{self.path} has no {STORE}; the artifact is damaged, rerun peract voxelize")
        if verify:
            verify_store(self.store)
        g = open_group(self.store, "r")
        attrs = dict(g.attrs)
        if attrs.get("format") != FORMAT:
            raise ArtifactError(f"{self.store} is not a peract voxels store (format {attrs.get('format')!r})")
        if int(attrs.get("schema_version", -1)) > SCHEMA_VERSION:
            raise ArtifactError(f"{self.store} has voxels schema {attrs['schema_version']}, this peract reads "
                                f"up to {SCHEMA_VERSION}; upgrade peract")
        check_attributes(self.manifest, attrs, self.store)
        self.attrs = attrs
        self.voxel_size: int = int(attrs["voxel_size"])
        self.bounds: tuple[float, ...] = tuple(float(b) for b in attrs["scene_bounds"])
        self.tasks: tuple[str, ...] = tuple(attrs["tasks"])
        self.goals: tuple[str, ...] = tuple(attrs["goals"])
        self.paraphrase_rows: list[list[int]] | None = attrs.get("paraphrase_rows")
        """Per language row, the rows of its episode's wordings (RLBench's paraphrases); None: one each."""
        self.language_encoder: str = attrs["language_encoder"]
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.cache_chunks = int(cache_chunks)
        sg = g["samples"]
        with chunk_errors(f"{self.store}/samples"):
            self.columns: dict[str, np.ndarray] = {name: np.asarray(sg[name][...]) for name, _ in sg.arrays()}
        ends = self.columns["voxel_ends"].astype(np.int64)
        self.voxel_ends = ends
        self.voxel_starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        lg = g["language"]
        with chunk_errors(f"{self.store}/language"):
            self.lang_tokens = torch.from_numpy(np.ascontiguousarray(lg["tokens"][...], np.float32))
            self.lang_mask = torch.from_numpy(np.ascontiguousarray(lg["mask"][...]).astype(bool))
            self.lang_pooled = torch.from_numpy(np.ascontiguousarray(lg["pooled"][...], np.float32))
        self.num_voxels = int(g["voxels/index"].shape[0])
        if len(ends) and int(ends[-1]) != self.num_voxels:
            raise ArtifactError(f"{self.store}: samples/voxel_ends ends at {int(ends[-1])} but voxels/index has "
                                f"{self.num_voxels} rows; the artifact is damaged, rerun peract voxelize")
        self._check_shapes(g)
        self._open()

    def _check_shapes(self, g) -> None:
        """Every array's shape as the attributes say (an edited zarr.json would otherwise read as
        fewer or other rows)."""
        a = self.attrs
        S, N, G = int(a.get("num_samples", len(self.voxel_ends))), int(a.get("num_voxels", self.num_voxels)), len(self.goals)
        want = {f"samples/{k}": (S, *shape) for k, (_, shape) in SAMPLE_COLUMNS.items()}
        want.update({"voxels/index": (N,), "voxels/xyz": (N, 3), "voxels/rgb": (N, 3),
                     "language/tokens": (G, int(a.get("max_tokens", 77)), int(a["language_dim"])),
                     "language/mask": (G, int(a.get("max_tokens", 77))), "language/pooled": (G, int(a["language_dim"]))})
        for name, shape in want.items():
            got = tuple(g[name].shape)
            if got != shape:
                raise ArtifactError(f"{self.store}/{name} has shape {got}, expected {shape}; "
                                    "the artifact is damaged, rerun peract voxelize")

    # -- process-local handles -------------------------------------------------------------------
    def _open(self) -> None:
        g = open_group(self.store, "r")
        self._arrays = {n: g[f"voxels/{n}"] for n in VOXEL_ARRAYS}
        self._chunk = _inner_chunk(self._arrays["index"])
        self._pool: ThreadPoolExecutor | None = None
        self._cache: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self._pid = os.getpid()

    def _handles(self) -> None:
        """Reopen the handles in a forked process: the parent's pool threads and lock state did
        not survive the fork (a read would wait forever on them)."""
        if self._pid != os.getpid():
            self._open()

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        for k in ("_arrays", "_pool", "_cache", "_lock", "_pid"):
            d.pop(k, None)
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._open()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    # -- sizes ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(len(self.voxel_ends))

    @property
    def task_ids(self) -> np.ndarray:
        """(S,) int task index of every sample (into :attr:`tasks`)."""
        return self.columns["task"]

    @property
    def lang_dim(self) -> int:
        return int(self.lang_tokens.shape[-1])

    def samples_per_task(self) -> dict[str, int]:
        counts = np.bincount(self.task_ids, minlength=len(self.tasks))
        return {t: int(c) for t, c in zip(self.tasks, counts)}

    # -- sparse reads ------------------------------------------------------------------------------
    def _read_runs(self, runs: list[tuple[int, int]]) -> dict[str, list[np.ndarray]]:
        """Decoded rows [a, b) of every voxel array for each run, in a few threads."""
        tasks = [(n, a, b) for a, b in runs for n in VOXEL_ARRAYS]

        def read(t):
            n, a, b = t
            with chunk_errors(f"{self.store}/voxels/{n}"):
                return np.asarray(self._arrays[n][a:b])
        if len(tasks) <= 1:
            got = [read(t) for t in tasks]
        else:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(_THREADS)
            got = list(self._pool.map(read, tasks))
        out = {n: [] for n in VOXEL_ARRAYS}
        for (n, _, _), arr in zip(tasks, got):
            out[n].append(arr)
        return out

    def _chunks(self, chunk_ids: np.ndarray) -> dict[int, dict[str, np.ndarray]]:
        """Decoded chunks by id: from the cache where possible, the rest in runs of adjacent chunks."""
        self._handles()
        c, n_vox = self._chunk, self.num_voxels
        have: dict[int, dict[str, np.ndarray]] = {}
        missing = []
        with self._lock:
            for cid in chunk_ids.tolist():
                hit = self._cache.get(cid) if self.cache_chunks else None
                if hit is not None:
                    self._cache.move_to_end(cid)
                    have[cid] = hit
                else:
                    missing.append(cid)
        if missing:
            m = np.asarray(missing, np.int64)
            breaks = np.flatnonzero(np.diff(m) != 1) + 1
            groups = np.split(m, breaks)
            runs = [(int(b[0]) * c, min((int(b[-1]) + 1) * c, n_vox)) for b in groups]
            data = self._read_runs(runs)
            for k, b in enumerate(groups):
                base = int(b[0])
                for cid in b.tolist():
                    lo = (cid - base) * c
                    have[cid] = {n: data[n][k][lo:lo + c] for n in VOXEL_ARRAYS}
            if self.cache_chunks:
                with self._lock:
                    for cid in missing:
                        self._cache[cid] = {n: a.copy() for n, a in have[cid].items()}
                        self._cache.move_to_end(cid)
                    while len(self._cache) > self.cache_chunks:
                        self._cache.popitem(last=False)
        return have

    def sparse(self, indices: Sequence[int] | np.ndarray) -> list:
        """:class:`~peract_data.voxels.SparseVoxels` of the given samples (any order, repeats ok)."""
        idx = self._check(indices)
        if not len(idx):
            return []
        starts, ends = self.voxel_starts[idx], self.voxel_ends[idx]
        c = self._chunk
        nonempty = ends > starts
        if not nonempty.any():
            return [SparseVoxels(np.zeros(0, np.int32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.uint8))
                    for _ in idx]
        first, last = starts[nonempty] // c, (ends[nonempty] - 1) // c
        ids = np.unique(np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last)]))
        chunks = self._chunks(ids)
        out = []
        for a, b in zip(starts.tolist(), ends.tolist()):
            parts = {n: [] for n in VOXEL_ARRAYS}
            if b > a:
                for cid in range(a // c, (b - 1) // c + 1):
                    lo, hi = max(a, cid * c) - cid * c, min(b, (cid + 1) * c) - cid * c
                    for n in VOXEL_ARRAYS:
                        parts[n].append(chunks[cid][n][lo:hi])
            cat = {n: (np.concatenate(p) if len(p) > 1 else (p[0] if p else None)) for n, p in parts.items()}
            out.append(SparseVoxels(
                indices=cat["index"] if cat["index"] is not None else np.zeros(0, np.int32),
                xyz=cat["xyz"] if cat["xyz"] is not None else np.zeros((0, 3), np.uint8),
                rgb=cat["rgb"] if cat["rgb"] is not None else np.zeros((0, 3), np.uint8)))
        return out

    def _check(self, indices) -> np.ndarray:
        return check_sample_indices(indices, len(self))

    # -- dense batches -----------------------------------------------------------------------------
    def batch(self, indices: Sequence[int] | np.ndarray, *, augment=None,
              rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Dense training batch of the given samples (see the module docstring for the keys).

        ``augment``: an :class:`~peract_data.augmentation.AugmentConfig` to apply a random SE(3)
        augmentation per sample (needs ``rng``, a ``np.random.Generator``; deterministic for a given
        generator state)."""

        idx = self._check(indices)
        sparse = self.sparse(idx)
        cols = self.columns
        translation = cols["translation"][idx].astype(np.int64)
        rotation = cols["rotation"][idx].astype(np.int64)
        pose = cols["target_pose"][idx].astype(np.float64)
        if augment is not None:
            if rng is None:
                raise ValueError("on-the-fly augmentation needs rng (a numpy Generator)")
            voxels, translation, rotation, pose = self._augment(sparse, pose, translation, rotation, augment, rng)
        else:
            voxels = densify_batch(sparse, self.voxel_size, self.bounds, device=self.device)
        li = cols["lang_index"][idx].astype(np.int64)
        if self.paraphrase_rows is not None and rng is not None:   # one wording of each goal, drawn per sample
            choices = [self.paraphrase_rows[i] for i in li]
            li = np.asarray([rows[rng.integers(len(rows))] for rows in choices], np.int64)
        li = torch.from_numpy(li)
        out = {
            "voxels": voxels,
            "proprio": torch.from_numpy(np.ascontiguousarray(cols["proprio"][idx], np.float32)),
            "lang_tokens": self.lang_tokens.index_select(0, li),
            "lang_mask": self.lang_mask.index_select(0, li),
            "translation": torch.from_numpy(translation),
            "rotation": torch.from_numpy(rotation),
            "gripper_open": torch.from_numpy(cols["gripper_open"][idx].astype(np.int64)),
            "ignore_collisions": torch.from_numpy(cols["ignore_collisions"][idx].astype(np.int64)),
            "target_pose": torch.from_numpy(pose),
            "translation_coord": torch.from_numpy(
                point_to_voxel_coordinate(pose[:, :3], self.bounds, self.voxel_size).astype(np.float32)),
            "index": torch.from_numpy(idx.copy()),
        }
        for name in ID_COLUMNS:
            out[name] = torch.from_numpy(cols[name][idx].astype(np.int64))
        return out

    def _augment(self, sparse, pose, translation, rotation, augment, rng):
        """Move each sample's stored points (voxel means) and target by one random SE(3) draw, then
        voxelize the whole batch at once (``voxelize_points``, NaN padding is dropped)."""
        V = self.voxel_size
        lo, hi = _bounds_np(self.bounds)
        size = (hi - lo) / V
        space = ActionSpace(bounds=self.bounds, voxel_size=V,
                            rotation_bins=int(self.attrs.get("rotation_bins", ROTATION_BINS)))
        pose, translation, rotation = pose.copy(), translation.copy(), rotation.copy()
        B = len(sparse)
        P = max([len(s) for s in sparse] + [1])
        pts = np.full((B, P, 3), np.nan, np.float32)
        rgb = np.zeros((B, P, 3), np.uint8)
        kept = []                                    # samples whose every draw failed: unchanged
        for b, s in enumerate(sparse):
            p = lo + (unflatten_index(s.indices, V) + s.xyz.astype(np.float64) / 255.0) * size
            p2, pos, quat, info = augment_sample(p, pose[b, :3], pose[b, 3:], rng, augment, self.bounds)
            if info.gave_up:
                kept.append(b)
                continue
            pts[b, :len(s)] = p2
            rgb[b, :len(s)] = s.rgb
            a = discretize(pos, quat, 1, 1, space)
            pose[b] = np.concatenate([pos, quat])
            translation[b] = a.translation
            rotation[b] = a.rotation
        voxels = voxelize_points(torch.from_numpy(pts).to(self.device), torch.from_numpy(rgb).to(self.device),
                                 self.bounds, V)
        if kept:
            voxels[kept] = densify_batch([sparse[b] for b in kept], V, self.bounds, device=self.device)
        return voxels, translation, rotation, pose

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        """One sample: :meth:`batch` of ``[i]`` without the batch dimension."""
        return {k: v[0] for k, v in self.batch([int(i)]).items()}

    def sample(self, i: int, **kw) -> dict[str, torch.Tensor]:
        if kw:
            return {k: v[0] for k, v in self.batch([int(i)], **kw).items()}
        return self[i]


def check_sample_indices(indices, n: int) -> np.ndarray:
    """``indices`` as a flat int64 array in [0, n) (negative ones counted from the end); IndexError
    for any outside [-n, n)."""
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < -n or idx.max() >= n):
        raise IndexError(f"sample indices must be in [0, {n})")
    return idx % n if n else idx


def loss_targets(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The targets of a batch under the keys of ``peract_model.losses.peract_loss``."""
    return {"trans_index": batch["translation"], "trans_coord": batch["translation_coord"], "rot_bins": batch["rotation"],
            "grip": batch["gripper_open"], "collide": batch["ignore_collisions"]}


class TaskUniformSampler:
    """The paper's sampling: each batch element draws a task uniformly (among tasks with samples),
    then a sample of that task uniformly. An infinite iterator of (batch_size,) int64 index arrays,
    deterministic from ``seed``; :meth:`state_dict` / :meth:`load_state_dict` (JSON-serialisable)
    resume the exact sequence."""

    def __init__(self, task_ids: Sequence[int] | np.ndarray, batch_size: int, seed: int = 0):
        t = np.asarray(task_ids, dtype=np.int64).reshape(-1)
        if not len(t):
            raise ValueError("TaskUniformSampler needs at least one sample")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.tasks, inverse = np.unique(t, return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        self._members = order.astype(np.int64)                       # sample ids grouped by task
        self._counts = np.bincount(inverse, minlength=len(self.tasks)).astype(np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._counts)[:-1]]).astype(np.int64)
        self._fingerprint = [int(x) for x in self.tasks] + [-1] + [int(x) for x in self._counts]
        self.rng = np.random.default_rng(self.seed)
        self.batches = 0

    def __iter__(self) -> Iterator[np.ndarray]:
        return self

    def __next__(self) -> np.ndarray:
        self.batches += 1
        return self.draw(self.rng)

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One task-uniform batch drawn from ``rng`` (the sampler's own state is not touched)."""
        task = rng.integers(0, len(self.tasks), size=self.batch_size)
        within = rng.integers(0, self._counts[task])
        return self._members[self._offsets[task] + within]

    def state_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "batch_size": self.batch_size, "batches": self.batches,
                "fingerprint": list(self._fingerprint), "rng": _jsonable_state(self.rng.bit_generator.state)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if list(state.get("fingerprint", [])) != self._fingerprint:
            raise ValueError("sampler state was saved for a different dataset (task ids / counts differ)")
        if int(state["batch_size"]) != self.batch_size:
            raise ValueError(f"sampler state has batch size {state['batch_size']}, this sampler {self.batch_size}")
        self.seed = int(state["seed"])
        self.batches = int(state["batches"])
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = _restore_state(state["rng"])


def _jsonable_state(s):
    if isinstance(s, dict):
        return {k: _jsonable_state(v) for k, v in s.items()}
    if isinstance(s, (np.integer,)):
        return int(s)
    if isinstance(s, np.ndarray):
        return s.tolist()
    return s


def _restore_state(s):
    if isinstance(s, dict):
        return {k: _restore_state(v) for k, v in s.items()}
    return s


# ---------------------------------------------------------------------------------------------
# Writing the ragged voxel arrays (whole shards at a time; stages.voxelize)
# ---------------------------------------------------------------------------------------------

class RaggedArrayWriter:
    """Append rows to a sharded 1-D-major zarr array; every write but the last covers whole shards
    (no read-modify-write of shard files)."""

    def __init__(self, group, name: str, dtype, row_shape: tuple[int, ...], chunk: int, shard_chunks: int):
        self.group, self.name, self.dtype, self.row_shape = group, name, np.dtype(dtype), tuple(row_shape)
        self.chunk = int(chunk)
        self.shard = int(chunk) * int(shard_chunks)
        self.array = None
        self.flushed = 0
        self.buf: list[np.ndarray] = []
        self.buf_len = 0

    def _create(self, length: int):
        return create_array(self.group, self.name, shape=(length,) + self.row_shape, dtype=self.dtype,
                            chunks=(self.chunk,) + self.row_shape, shards=(self.shard,) + self.row_shape)

    def append(self, rows: np.ndarray) -> None:
        if len(rows):
            self.buf.append(np.ascontiguousarray(rows, self.dtype))
            self.buf_len += len(rows)
        if self.buf_len >= self.shard:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        n = self.buf_len if final else (self.buf_len // self.shard) * self.shard
        if n <= 0 and not (final and self.array is None):
            return
        end = self.flushed + n
        if self.array is None:
            self.array = self._create(end)
        else:
            self.array.resize((end,) + self.row_shape)
        if n:
            block = np.concatenate(self.buf) if len(self.buf) > 1 else self.buf[0]
            self.array[self.flushed:end] = block[:n]
            rest = block[n:]
            self.buf = [rest] if len(rest) else []
            self.buf_len = len(rest)
        self.flushed = end

    def close(self) -> int:
        self._flush(final=True)
        return self.flushed


# ---------------------------------------------------------------------------------------------
# The data contract: what a model trained on an artifact expects of its inputs
# ---------------------------------------------------------------------------------------------

# Fields of the data contract: what a model was trained on and what its inputs must look like.
CONTRACT_FIELDS = ("voxel_size", "scene_bounds", "rotation_bins", "rotation_convention", "cameras", "image_size",
                   "robot_visual_meshes", "language_encoder", "language_dim", "episode_length", "tasks")


def voxels_contract(shards: "VoxelShards") -> dict:
    """The data contract of a voxels artifact (:class:`VoxelShards`): what a model
    trained on it expects of its inputs. Fields missing in older artifacts take their old values."""
    a = shards.attrs
    return {"voxel_size": int(a["voxel_size"]), "scene_bounds": [float(b) for b in a["scene_bounds"]],
            "rotation_bins": int(a.get("rotation_bins", ROTATION_BINS)),
            "rotation_convention": a.get("rotation_convention", LEGACY_ROTATION_CONVENTION),
            "cameras": list(a.get("cameras", [])),
            "image_size": int(a.get("image_size", 128)), "episode_length": int(a.get("episode_length", EPISODE_LENGTH)),
            "robot_visual_meshes": a.get("robot_visual_meshes", LEGACY_ROBOT_VISUAL_MESHES),
            "language_encoder": a["language_encoder"], "language_dim": int(a["language_dim"]),
            "tasks": list(a["tasks"]), **task_modules_contract(a)}


def task_modules_contract(attrs) -> dict:
    """``{"task_modules": [...]}`` where the data was made with the user's own task modules (path and
    sha256 of each file: evaluation and view load them from the checkpoint), else empty."""
    modules = attrs.get("task_modules")
    return {"task_modules": [dict(m) for m in modules]} if modules else {}


def check_contract(expected: dict, actual: dict, what: str) -> None:
    """Raise ArtifactError naming every mismatching field of two data contracts.

    ``tasks``: the checked side may use a subset of the trained tasks, never a task the model
    has not seen."""
    bad = []
    for k in CONTRACT_FIELDS:
        if k not in expected or k not in actual:
            continue
        a, b = expected[k], actual[k]
        if k == "tasks":
            unknown = sorted(set(b) - set(a))
            if unknown:
                bad.append(f"tasks {unknown} not trained")
            continue
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and all(
                isinstance(x, (int, float)) for x in [*a, *b]):
            if len(a) != len(b) or any(abs(float(x) - float(y)) > 1e-9 for x, y in zip(a, b)):
                bad.append(f"{k} {list(b)} vs {list(a)}")
        elif (list(a) if isinstance(a, tuple) else a) != (list(b) if isinstance(b, tuple) else b):
            bad.append(f"{k} {b!r} vs {a!r}")
    if bad:
        raise ArtifactError(f"{what} does not match the checkpoint's data contract: {'; '.join(bad)}")
