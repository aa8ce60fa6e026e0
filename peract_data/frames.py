"""Training data of the image- and point-cloud baselines: the ``frames`` artifact (``stages.frames``).

One row per training sample of a keyframes artifact (input frame -> target keyframe), as in the
voxels artifact, but the input is the input frame's camera images (RGB, metric depth, K, T) instead
of a voxel grid, and the target is the continuous pose (each method discretises it on its own grid):

    fs = FrameSamples("runs/frames")
    sampler = TaskUniformSampler(fs.task_ids, batch_size=4, seed=0)
    b = fs.batch(next(sampler), cameras=["front"])   # front_rgb (4, H, W, 3) uint8, front_depth, ...

Images are stored once per distinct input frame (``images/*``; ``samples/frame_row`` points at the
row); a batch reads its rows with one zarr call per array and keeps the decoded rows in an
in-memory cache (``cache_bytes``), so a small dataset is read from disk once.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .dataset import check_sample_indices, sample_columns, task_modules_contract
from .errors import ArtifactError
from .storage import check_attributes, open_group, read_manifest, verify_store

KIND = "frames"
SCHEMA_VERSION = 1
STORE = "frames.zarr"
FORMAT = "peract-frames"
IMAGE_ARRAYS = ("rgb", "depth", "intrinsics", "extrinsics")
MASK_ARRAY = "mask"
"""The optional per-camera segmentation (``images/<camera>_mask``, PyBullet body ids; ``peract frames --masks``)."""


def image_arrays(masks: bool) -> tuple[str, ...]:
    """The ``images/<camera>_<array>`` arrays of a frames store, with or without the masks."""
    return IMAGE_ARRAYS + ((MASK_ARRAY,) if masks else ())

IMAGE_SHARD = 64
"""Frames per shard file of the ``images/<camera>_<array>`` arrays (one frame per inner chunk)."""

SAMPLE_COLUMNS = sample_columns("frame_row", "task", "variation", "lang_index", "episode", "frame", "target_frame",
                                "kind", "source", "keyframe_step", "proprio", "rotation", "gripper_open",
                                "ignore_collisions", "target_pose")
"""The frames artifact's ``samples/*`` columns (``peract_data.dataset.SAMPLE_FIELDS``)."""
ID_COLUMNS = ("task", "variation", "lang_index", "episode", "frame", "target_frame", "kind")

__all__ = ["FrameSamples", "KIND", "SAMPLE_COLUMNS", "IMAGE_ARRAYS", "MASK_ARRAY", "image_arrays",
           "frames_contract"]


class FrameSamples:
    """A frames artifact as a dataset. ``cache_bytes``: decoded image rows kept in memory (LRU)."""

    def __init__(self, path: str | os.PathLike, *, verify: bool = True, cache_bytes: int = 1 << 30):
        self.path = Path(path)
        self.manifest = read_manifest(self.path, kind=KIND)
        self.content_id: str = self.manifest["content_id"]
        self.store = self.path / STORE
        if verify:
            verify_store(self.store)
        g = open_group(self.store, "r")
        attrs = dict(g.attrs)
        check_attributes(self.manifest, attrs, self.store)
        if attrs.get("format") != FORMAT:
            raise ArtifactError(f"{self.store} is not a peract frames store (format {attrs.get('format')!r})")
        if int(attrs.get("schema_version", -1)) > SCHEMA_VERSION:
            raise ArtifactError(f"{self.store} has frames schema {attrs['schema_version']}, this peract reads "
                                f"up to {SCHEMA_VERSION}; upgrade peract")
        self.attrs = attrs
        self.bounds: tuple[float, ...] = tuple(float(b) for b in attrs["scene_bounds"])
        self.tasks: tuple[str, ...] = tuple(attrs["tasks"])
        self.cameras: tuple[str, ...] = tuple(attrs["cameras"])
        self.image_size = int(attrs["image_size"])
        self.has_masks = bool(attrs.get("masks", False))
        self.columns = {name: np.asarray(a[...]) for name, a in g["samples"].arrays()}
        lg = g["language"]
        self.lang_tokens = torch.from_numpy(np.ascontiguousarray(lg["tokens"][...], np.float32))
        self.lang_mask = torch.from_numpy(np.ascontiguousarray(lg["mask"][...]).astype(bool))
        self._images = {n: a for n, a in g["images"].arrays()}
        # the camera matrices are small: all in memory
        self._small = {n: np.asarray(a[...]) for n, a in self._images.items()
                       if n.endswith(("_intrinsics", "_extrinsics"))}
        self.cache_bytes = int(cache_bytes)
        self._cache: OrderedDict = OrderedDict()
        self._cached = 0

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_images"], d["_cache"], d["_cached"] = None, OrderedDict(), 0
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._images = {n: a for n, a in open_group(self.store, "r")["images"].arrays()}

    def __len__(self) -> int:
        return int(len(self.columns["frame_row"]))

    @property
    def task_ids(self) -> np.ndarray:
        return self.columns["task"]

    def _check(self, indices) -> np.ndarray:
        return check_sample_indices(indices, len(self))

    def _rows(self, name: str, rows: np.ndarray) -> np.ndarray:
        """Decoded rows of ``images/<name>``, from the cache where possible."""
        if name in self._small:
            return self._small[name][rows]
        missing = sorted({int(r) for r in rows.tolist() if (name, int(r)) not in self._cache})
        if missing:
            got = np.asarray(self._images[name].get_orthogonal_selection((np.asarray(missing),)))
            for r, a in zip(missing, got):
                self._cache[(name, r)] = a
                self._cached += a.nbytes
        out = np.stack([self._cache[(name, int(r))] for r in rows.tolist()])
        for r in rows.tolist():
            self._cache.move_to_end((name, int(r)))
        while self._cached > self.cache_bytes and self._cache:
            _, a = self._cache.popitem(last=False)
            self._cached -= a.nbytes
        return out

    def batch(self, indices: Sequence[int] | np.ndarray, cameras: Sequence[str] | None = None) -> dict:
        """The samples ``indices``: per camera ``<cam>_rgb`` (B, H, W, 3) uint8, ``<cam>_depth``
        (B, H, W) float32 metres, ``<cam>_intrinsics`` (B, 3, 3), ``<cam>_extrinsics`` (B, 4, 4)
        (numpy), and as torch tensors ``proprio`` (B, 4), ``lang_tokens`` (B, 77, D), ``lang_mask``
        (B, 77), ``target_pose`` (B, 7) float64, ``rotation`` (B, 3), ``gripper_open``,
        ``ignore_collisions`` (B,) long, ``index`` and the id columns; with ``has_masks`` also
        ``<cam>_mask`` (B, H, W) int16 body ids (numpy)."""
        idx = self._check(indices)
        cams = self.cameras if cameras is None else tuple(cameras)
        unknown = [c for c in cams if c not in self.cameras]
        if unknown:
            raise ArtifactError(f"{self.path} holds the cameras {list(self.cameras)}, not {unknown}: rerun "
                                f"peract frames with --cameras {','.join(cams)} (or all cameras)")
        rows = self.columns["frame_row"][idx]
        out: dict = {f"{c}_{n}": self._rows(f"{c}_{n}", rows) for c in cams for n in image_arrays(self.has_masks)}
        cols = self.columns
        li = torch.from_numpy(cols["lang_index"][idx].astype(np.int64))
        out.update({
            "proprio": torch.from_numpy(np.ascontiguousarray(cols["proprio"][idx], np.float32)),
            "lang_tokens": self.lang_tokens.index_select(0, li),
            "lang_mask": self.lang_mask.index_select(0, li),
            "target_pose": torch.from_numpy(cols["target_pose"][idx].astype(np.float64)),
            "rotation": torch.from_numpy(cols["rotation"][idx].astype(np.int64)),
            "gripper_open": torch.from_numpy(cols["gripper_open"][idx].astype(np.int64)),
            "ignore_collisions": torch.from_numpy(cols["ignore_collisions"][idx].astype(np.int64)),
            "index": torch.from_numpy(idx.copy()),
        })
        for name in ID_COLUMNS:
            out[name] = torch.from_numpy(cols[name][idx].astype(np.int64))
        return out


def frames_contract(frames: FrameSamples) -> dict:
    """The data contract (``peract_data.dataset.CONTRACT_FIELDS``, less the voxel size, which
    is the model's) of a frames artifact."""
    a = frames.attrs
    return {"scene_bounds": [float(b) for b in a["scene_bounds"]], "rotation_bins": int(a["rotation_bins"]),
            "rotation_convention": a["rotation_convention"], "cameras": list(a["cameras"]),
            "image_size": int(a["image_size"]), "episode_length": int(a["episode_length"]),
            "robot_visual_meshes": a["robot_visual_meshes"], "language_encoder": a["language_encoder"],
            "language_dim": int(a["language_dim"]), "tasks": list(a["tasks"]), **task_modules_contract(a)}
