"""Demonstrations on disk: a time-concatenated zarr v3 store (diffusion_policy's ReplayBuffer style).

Layout of ``<artifact>/demos.zarr`` (full description in docs/data-format.md)::

    data/<name>              (N, ...)  every FRAME_ARRAYS entry and every <camera>_<array>;
                                       images (rgb/depth/mask): one frame per chunk, SHARD_FRAMES
                                       frames per shard file; low-dim arrays: SHARD_FRAMES frames
                                       per chunk
    meta/episode_ends        (E,)  int64   exclusive end frame of each episode
    meta/waypoints           (W, 9) float64 Waypoint.as_array() rows of all episodes
    meta/waypoint_ends       (E,)  int64   exclusive end row of each episode's waypoints
    meta/variation           (E,)  int32
    meta/seed                (E,)  int64   seed of the successful attempt
    meta/task_index          (E,)  int32   index into attrs["tasks"]
    meta/episode_index       (E,)  int64   index of the episode within its task in the full run
    meta/success             (E,)  uint8
    attrs: format, schema_version, image_size, cameras, tasks, goals (one per episode),
           frame_arrays ({name: [dtype, per-frame shape]}), shard_frames; goal_paraphrases (one list
           per episode, its goal first) only where an episode has more than one (RLBench's)

``DemoWriter`` appends episodes (buffering frames so every write covers whole shards);
``DemoReader`` reads episodes, selected arrays of an episode, per-episode metadata (without
touching images) and batches of frames by global index.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .demos import CAMERA_NAMES, FRAME_ARRAYS, EpisodeRecord, Waypoint, camera_arrays
from .errors import ArtifactError
from .scene import LEGACY_ROBOT_VISUAL_MESHES
from .storage import (
    SHARD_FRAMES, atomic_artifact, check_attributes, chunk_errors, create_array, make_manifest, open_group,
    read_manifest, verify_store, write_manifest,
)

__all__ = [
    "DEMOS_KIND", "SCHEMA_VERSION", "ZARR_NAME", "frame_specs", "DemoWriter", "DemoReader",
    "write_demos", "robot_visual_meshes_of",
]

DEMOS_KIND = "demos"
SCHEMA_VERSION = 1
ZARR_NAME = "demos.zarr"
FORMAT = "peract-demos"
META_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "episode_ends": ("int64", ()),
    "waypoint_ends": ("int64", ()),
    "variation": ("int32", ()),
    "seed": ("int64", ()),
    "task_index": ("int32", ()),
    "episode_index": ("int64", ()),
    "success": ("uint8", ()),
}
LOW_DIM_NAMES: tuple[str, ...] = tuple(FRAME_ARRAYS)
IMAGE_ARRAYS: tuple[str, ...] = ("rgb", "depth", "mask")
_READ_THREADS = 4


def frame_specs(image_size: int, cameras: Sequence[str] = CAMERA_NAMES) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Every per-frame array of a store: name -> (dtype, per-frame shape)."""
    specs = dict(FRAME_ARRAYS)
    cam = camera_arrays(int(image_size))
    for c in cameras:
        for name, spec in cam.items():
            specs[f"{c}_{name}"] = spec
    return specs


def image_array_names(cameras: Sequence[str] = CAMERA_NAMES) -> tuple[str, ...]:
    """The per-frame image arrays (<camera>_rgb, _depth, _mask): stored one frame per chunk."""
    return tuple(f"{c}_{n}" for c in cameras for n in IMAGE_ARRAYS)


def _zarr_path(path: str | os.PathLike) -> Path:
    """Accept either an artifact folder (holding demos.zarr) or the demos.zarr store itself."""
    path = Path(path)
    if (path / ZARR_NAME).exists():
        return path / ZARR_NAME
    return path


def _parallel(fn, items: list) -> None:
    """Run fn over items in a few threads (zarr's per-call latency dominates small writes)."""
    if len(items) <= 1:
        for it in items:
            fn(it)
        return
    with ThreadPoolExecutor(min(_READ_THREADS, len(items))) as pool:
        for _ in pool.map(fn, items):
            pass


class DemoWriter:
    """Append episodes to a new demos store at ``path`` (a ``*.zarr`` folder that must not exist).

    Usage::

        with DemoWriter(tmp / "demos.zarr", image_size=128) as w:
            for ep in episodes:
                w.append(ep)

    or stream one episode frame block by frame block with ``begin_episode`` / ``add_frames`` /
    ``end_episode``. ``compact=True`` is a scratch layout for small temporary stores (generate's
    per-episode stores): frames are buffered until ``close()`` and every array is one chunk. ``tasks`` fixes the task list (and so ``meta/task_index``); otherwise tasks are
    listed in order of first appearance. Frame arrays must have exactly the expected names; dtypes
    are cast only where lossless (e.g. bool -> uint8), anything else raises ArtifactError.
    """

    def __init__(self, path: str | os.PathLike, image_size: int, cameras: Sequence[str] = CAMERA_NAMES,
                 *, tasks: Sequence[str] | None = None, shard_frames: int = SHARD_FRAMES,
                 attrs: Mapping[str, Any] | None = None, compact: bool = False):
        self.path = Path(path)
        if self.path.exists():
            raise ArtifactError(f"{self.path} already exists; a DemoWriter only creates new stores")
        if int(image_size) < 1:
            raise ArtifactError(f"image_size must be >= 1, got {image_size}")
        if len(set(cameras)) != len(cameras):
            raise ArtifactError(f"duplicate camera names in {list(cameras)}")
        self.image_size = int(image_size)
        self.cameras = tuple(cameras)
        self.shard_frames = int(shard_frames)
        self.compact = bool(compact)
        self.specs = frame_specs(self.image_size, self.cameras)
        self.image_names = image_array_names(self.cameras)
        self.tasks: list[str] = list(tasks) if tasks is not None else []
        self._fixed_tasks = tasks is not None
        self._extra_attrs = dict(attrs or {})
        self._group = open_group(self.path, "w-")
        data = self._group.create_group("data")
        self._group.create_group("meta")
        self._data = data
        self._arrays: dict[str, Any] = {}  # created at the first flush, with that flush's length
        self._buf: dict[str, list[np.ndarray]] = {n: [] for n in self.specs}
        self._buf_len = 0
        self._flushed = 0
        self._meta: dict[str, list] = {k: [] for k in META_ARRAYS}
        self._waypoints: list[np.ndarray] = []
        self._goals: list[str] = []
        self._paraphrases: list[list[str]] = []
        self._per_task_count: dict[str, int] = {}
        self._open_episode: dict | None = None
        self._closed = False

    # -- context manager ------------------------------------------------------------------------
    def __enter__(self) -> "DemoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()

    @property
    def num_frames(self) -> int:
        return self._flushed + self._buf_len

    @property
    def num_episodes(self) -> int:
        return len(self._meta["episode_ends"])

    # -- episodes -------------------------------------------------------------------------------
    def append(self, episode: EpisodeRecord, *, episode_index: int | None = None) -> None:
        """Write one whole episode."""
        self.begin_episode(task=episode.task, variation=episode.variation, goal=episode.goal,
                           seed=episode.seed, waypoints=episode.waypoints, success=episode.success,
                           episode_index=episode_index)
        self.add_frames(episode.frames)
        self.end_episode()

    def begin_episode(self, *, task: str, variation: int, goal: str, seed: int,
                      waypoints: Sequence[Waypoint] | np.ndarray, success: bool = True,
                      episode_index: int | None = None, paraphrases: Sequence[str] = ()) -> None:
        """Start an episode; ``paraphrases``: other wordings of ``goal`` (training samples among them)."""
        self._check_open()
        if self._open_episode is not None:
            raise ArtifactError("internal error: begin_episode called twice without end_episode")
        if task not in self.tasks:
            if self._fixed_tasks:
                raise ArtifactError(f"episode task {task!r} is not in this store's task list {self.tasks}")
            self.tasks.append(task)
        if episode_index is None:
            episode_index = self._per_task_count.get(task, 0)
        if isinstance(waypoints, np.ndarray):
            wp = np.asarray(waypoints, np.float64).reshape(-1, 9)
        else:
            wp = np.stack([w.as_array() for w in waypoints]) if len(waypoints) else np.zeros((0, 9))
        if wp.ndim != 2 or wp.shape[1] != 9:
            raise ArtifactError(f"waypoints must be (W, 9) rows of Waypoint.as_array(), got {wp.shape}")
        self._open_episode = dict(task=task, variation=int(variation), goal=str(goal), seed=int(seed),
                                  paraphrases=[str(goal), *(str(p) for p in paraphrases if str(p) != str(goal))],
                                  success=bool(success), episode_index=int(episode_index),
                                  waypoints=wp.astype(np.float64), start=self.num_frames)

    def add_frames(self, frames: Mapping[str, np.ndarray]) -> None:
        """Add a block of frames (name -> (t, ...) arrays, the same t for all) to the open episode."""
        self._check_open()
        if self._open_episode is None:
            raise ArtifactError("internal error: add_frames called outside begin_episode/end_episode")
        names = set(frames)
        missing = [n for n in self.specs if n not in names]
        extra = sorted(names - set(self.specs))
        if missing or extra:
            parts = []
            if missing:
                parts.append(f"missing {', '.join(missing)}")
            if extra:
                parts.append(f"unexpected {', '.join(extra)}")
            raise ArtifactError(f"episode frames do not match the store's arrays ({'; '.join(parts)}); "
                                f"expected FRAME_ARRAYS plus <camera>_<name> for cameras {list(self.cameras)} "
                                f"at image size {self.image_size}")
        length = None
        checked = {}
        for name, (dtype, shape) in self.specs.items():
            a = np.asarray(frames[name])
            if a.ndim != len(shape) + 1 or tuple(a.shape[1:]) != shape:
                raise ArtifactError(f"frames[{name!r}] has shape {a.shape}, expected (T, {', '.join(map(str, shape))})".replace(", )", ")"))
            if length is None:
                length = a.shape[0]
            elif a.shape[0] != length:
                raise ArtifactError(f"frames[{name!r}] has {a.shape[0]} frames, other arrays have {length}")
            if a.dtype != np.dtype(dtype):
                if not np.can_cast(a.dtype, dtype, casting="safe"):
                    raise ArtifactError(f"frames[{name!r}] has dtype {a.dtype}, expected {dtype} (not a lossless cast)")
                a = a.astype(dtype)
            checked[name] = np.ascontiguousarray(a)
        if not length:
            return
        for name, a in checked.items():
            self._buf[name].append(a)
        self._buf_len += length
        if self._buf_len >= self.shard_frames and not self.compact:
            self._flush(final=False)

    def end_episode(self) -> None:
        self._check_open()
        ep = self._open_episode
        if ep is None:
            raise ArtifactError("internal error: end_episode called without begin_episode")
        if self.num_frames == ep["start"]:
            raise ArtifactError(f"episode of task {ep['task']!r} (seed {ep['seed']}) has no frames")
        self._waypoints.append(ep["waypoints"])
        n_wp = sum(len(w) for w in self._waypoints)
        self._meta["episode_ends"].append(self.num_frames)
        self._meta["waypoint_ends"].append(n_wp)
        self._meta["variation"].append(ep["variation"])
        self._meta["seed"].append(ep["seed"])
        self._meta["task_index"].append(self.tasks.index(ep["task"]))
        self._meta["episode_index"].append(ep["episode_index"])
        self._meta["success"].append(int(ep["success"]))
        self._goals.append(ep["goal"])
        self._paraphrases.append(ep["paraphrases"])
        self._per_task_count[ep["task"]] = max(self._per_task_count.get(ep["task"], 0), ep["episode_index"] + 1)
        self._open_episode = None

    # -- internals ------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ArtifactError("internal error: DemoWriter used after close()")

    def _flush(self, final: bool) -> None:
        total = self._flushed + self._buf_len
        end = total if final else (total // self.shard_frames) * self.shard_frames
        n = end - self._flushed
        if n <= 0:
            return
        start = self._flushed

        def write(name: str) -> None:
            dtype, shape = self.specs[name]
            parts = self._buf[name]
            block = np.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]
            arr = self._arrays.get(name)
            if arr is None:
                arr = self._arrays[name] = self._create(name, end)
            else:
                arr.resize((end,) + shape)
            arr[start:end] = block[:n]
            rest = block[n:]
            self._buf[name] = [rest] if len(rest) else []

        _parallel(write, list(self.specs))
        self._flushed = end
        self._buf_len = total - end

    def _create(self, name: str, length: int):
        dtype, shape = self.specs[name]
        if self.compact:  # scratch layout: the whole array in one chunk
            chunks, shards = (max(length, 1),) + shape, None
        elif name in self.image_names:  # one frame per chunk, shard_frames frames per shard file
            chunks, shards = (1,) + shape, (self.shard_frames,) + shape
        else:  # low-dim: shard_frames frames per chunk (per-chunk overhead would dominate reads)
            chunks, shards = (self.shard_frames,) + shape, None
        return create_array(self._data, name, shape=(length,) + shape, dtype=dtype, chunks=chunks, shards=shards)

    def close(self) -> dict:
        """Flush the last frames, write meta arrays and attributes. Returns a small summary."""
        if self._closed:
            return self._summary
        if self._open_episode is not None:
            raise ArtifactError("internal error: close() with an episode still open; call end_episode first")
        self._flush(final=True)
        missing = [n for n in self.specs if n not in self._arrays]
        _parallel(lambda name: self._arrays.__setitem__(name, self._create(name, 0)), missing)
        meta = self._group["meta"]
        e = self.num_episodes
        wp = np.concatenate(self._waypoints) if self._waypoints else np.zeros((0, 9))
        values = {name: np.asarray(self._meta[name], dtype=dtype) for name, (dtype, _) in META_ARRAYS.items()}
        values["waypoints"] = wp.astype(np.float64)

        def write_meta(name: str) -> None:
            v = values[name]
            a = create_array(meta, name, shape=v.shape, dtype=v.dtype, chunks=(max(len(v), 1),) + v.shape[1:])
            if len(v):
                a[...] = v

        _parallel(write_meta, list(values))
        self._group.update_attributes({
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "image_size": self.image_size,
            "cameras": list(self.cameras),
            "tasks": list(self.tasks),
            "goals": list(self._goals),
            "frame_arrays": {n: [d, list(s)] for n, (d, s) in self.specs.items()},
            "shard_frames": self.shard_frames,
            "layout": "compact" if self.compact else "standard",
            # only then: demos of one wording per episode keep their attributes (and manifests)
            **({"goal_paraphrases": self._paraphrases} if any(len(p) > 1 for p in self._paraphrases) else {}),
            **self._extra_attrs,
        })
        self._closed = True
        self._summary = {"episodes": e, "frames": self._flushed}
        return self._summary


class DemoReader:
    """Read a demos store. ``path``: an artifact folder (with demos.zarr and manifest.json) or the
    demos.zarr store itself. On open it checks the manifest (content id), the group attributes
    against the manifest's checksum and every array's shape against them; ``verify=True`` also that
    every chunk file exists (see storage.verify_store). Per-episode metadata is loaded eagerly (it
    is small), frames lazily; a chunk that fails to decode is a one-line ArtifactError.
    """

    def __init__(self, path: str | os.PathLike, *, verify: bool = True):
        given = Path(path)
        self.manifest: dict | None = None
        if (given / "manifest.json").exists() or (given.exists() and not (given / "zarr.json").exists()):
            self.manifest = read_manifest(given, kind=DEMOS_KIND)
        self.path = _zarr_path(given)
        if not self.path.exists():
            raise ArtifactError(f"no demos store at {self.path}; point at a demos artifact written by `peract generate`")
        if verify:
            verify_store(self.path)
        self._group = open_group(self.path, "r")
        attrs = dict(self._group.attrs)
        if attrs.get("format") != FORMAT:
            raise ArtifactError(f"{self.path} is not a peract demos store (format {attrs.get('format')!r}); "
                                "point at a demos artifact written by `peract generate`")
        if int(attrs.get("schema_version", -1)) > SCHEMA_VERSION:
            raise ArtifactError(f"{self.path} has demos schema {attrs['schema_version']}, this peract reads "
                                f"up to {SCHEMA_VERSION}; upgrade peract")
        check_attributes(self.manifest, attrs, self.path)
        self.attrs = attrs
        self.image_size: int = int(attrs["image_size"])
        self.cameras: tuple[str, ...] = tuple(attrs["cameras"])
        self.tasks: tuple[str, ...] = tuple(attrs["tasks"])
        self.goals: tuple[str, ...] = tuple(attrs["goals"])
        self.goal_paraphrases: tuple[tuple[str, ...], ...] = tuple(
            tuple(p) for p in attrs.get("goal_paraphrases") or [(g,) for g in self.goals])
        """Every wording of each episode's goal, its ``goals`` entry first."""
        self.specs = {n: (d, tuple(s)) for n, (d, s) in attrs["frame_arrays"].items()}
        meta = self._group["meta"]
        with chunk_errors(f"{self.path}/meta"):
            self.meta: dict[str, np.ndarray] = {n: np.asarray(meta[n][...]) for n in META_ARRAYS}
            self._waypoints = np.asarray(meta["waypoints"][...])
        self.episode_ends = self.meta["episode_ends"]
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)
        self.episode_lengths = self.episode_ends - self.episode_starts
        self._wp_starts = np.concatenate([[0], self.meta["waypoint_ends"][:-1]]).astype(np.int64)
        self._data = self._group["data"]
        self._arrays: dict[str, Any] = {}
        if len(self.goals) != self.num_episodes:
            raise ArtifactError(f"{self.path}: {len(self.goals)} goals for {self.num_episodes} episodes; the store is damaged")
        self._check_shapes()

    def _check_shapes(self) -> None:
        """Every array's shape as the attributes and episode ends say (an edited zarr.json would
        otherwise read as fewer or other frames)."""
        e = len(self.episode_ends)
        n = int(self.episode_ends[-1]) if e else 0
        w = int(self.meta["waypoint_ends"][-1]) if e else 0
        want = {f"meta/{k}": (e,) for k in META_ARRAYS}
        want["meta/waypoints"] = (w, 9)
        want.update({f"data/{k}": (n, *shape) for k, (_, shape) in self.specs.items()})
        for name, shape in want.items():
            got = tuple(self._group[name].shape) if name.startswith("data/") else (
                self._waypoints.shape if name == "meta/waypoints" else self.meta[name[5:]].shape)
            if got != shape:
                raise ArtifactError(f"{self.path}/{name} has shape {got}, expected {shape}; "
                                    "the store is damaged, regenerate it")

    # -- sizes and metadata ---------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_ends))

    def __len__(self) -> int:
        return self.num_episodes

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.num_episodes else 0

    @property
    def array_names(self) -> tuple[str, ...]:
        return tuple(self.specs)

    @property
    def episode_tasks(self) -> list[str]:
        """Task name of every episode."""
        return [self.tasks[i] for i in self.meta["task_index"]]

    def _check_episode(self, i: int) -> int:
        i = int(i)
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range for {self.num_episodes} episodes")
        return i % self.num_episodes

    def episode_slice(self, i: int) -> slice:
        i = self._check_episode(i)
        return slice(int(self.episode_starts[i]), int(self.episode_ends[i]))

    def waypoint_array(self, i: int) -> np.ndarray:
        i = self._check_episode(i)
        return self._waypoints[self._wp_starts[i]:self.meta["waypoint_ends"][i]].copy()

    def waypoints(self, i: int) -> list[Waypoint]:
        return [Waypoint.from_array(row) for row in self.waypoint_array(i)]

    def episode_meta(self, i: int) -> dict:
        """Metadata of episode i without reading any frame data."""
        i = self._check_episode(i)
        return {
            "episode": i,
            "task": self.tasks[int(self.meta["task_index"][i])],
            "episode_index": int(self.meta["episode_index"][i]),
            "variation": int(self.meta["variation"][i]),
            "goal": self.goals[i],
            "seed": int(self.meta["seed"][i]),
            "success": bool(self.meta["success"][i]),
            "num_frames": int(self.episode_lengths[i]),
            "frame_start": int(self.episode_starts[i]),
            "num_waypoints": int(self.meta["waypoint_ends"][i] - self._wp_starts[i]),
        }

    def episodes_table(self) -> list[dict]:
        return [self.episode_meta(i) for i in range(self.num_episodes)]

    def episode_of_frame(self, frame: int) -> tuple[int, int]:
        """(episode, index within episode) of a global frame index."""
        if not 0 <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range for {self.num_frames} frames")
        e = int(np.searchsorted(self.episode_ends, frame, side="right"))
        return e, int(frame - self.episode_starts[e])

    # -- frame data -----------------------------------------------------------------------------
    def _names(self, names: Iterable[str] | None) -> list[str]:
        if names is None:
            return list(self.specs)
        if isinstance(names, str):
            names = [names]
        names = list(names)
        unknown = [n for n in names if n not in self.specs]
        if unknown:
            raise ArtifactError(f"unknown array(s) {', '.join(unknown)}; this store has {', '.join(self.specs)}")
        return names

    def array(self, name: str):
        """The underlying zarr array data/<name> (N, ...)."""
        name = self._names([name])[0]
        if name not in self._arrays:
            self._arrays[name] = self._data[name]
        return self._arrays[name]

    def _read_many(self, names: list[str], selection: slice) -> dict[str, np.ndarray]:
        def read(name):
            with chunk_errors(f"{self.path}/data/{name}"):
                return np.asarray(self.array(name)[selection])
        if len(names) <= 1:
            return {n: read(n) for n in names}
        with ThreadPoolExecutor(min(_READ_THREADS, len(names))) as pool:
            return dict(zip(names, pool.map(read, names)))

    def _chunk_frames(self, name: str) -> int:
        """Frames per (inner) chunk of data/<name>: the smallest unit a read decodes."""
        arr = self.array(name)
        from zarr.codecs import ShardingCodec

        codecs = arr.metadata.codecs
        if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
            return int(codecs[0].chunk_shape[0])
        return int(arr.metadata.chunk_grid.chunk_shape[0])

    def frames(self, start: int = 0, stop: int | None = None, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Global frames [start, stop) of the chosen arrays (all by default)."""
        stop = self.num_frames if stop is None else stop
        return self._read_many(self._names(names), slice(int(start), int(stop)))

    def episode_frames(self, i: int, names: Iterable[str] | None = None, start: int = 0,
                       stop: int | None = None) -> dict[str, np.ndarray]:
        """Frames of episode i (optionally only [start, stop) within it) for the chosen arrays."""
        s = self.episode_slice(i)
        n = s.stop - s.start
        lo, hi, _ = slice(start, stop).indices(n)
        return self._read_many(self._names(names), slice(s.start + lo, s.start + max(hi, lo)))

    def read_frames(self, frames: Sequence[int] | np.ndarray, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Batched read of arbitrary global frame indices (any order, repeats allowed):
        name -> (len(frames), ...) array. Each chunk needed is decoded once; runs of adjacent chunks
        are read with one call, and the calls run in a few threads."""
        idx = np.asarray(frames, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise IndexError(f"frame indices must be in [0, {self.num_frames})")
        names = self._names(names)
        if not idx.size:
            return {n: np.zeros((0,) + self.specs[n][1], self.specs[n][0]) for n in names}
        tasks = []  # (name, start, stop)
        plans = {}
        for n in names:
            c = self._chunk_frames(n)
            blocks = np.unique(idx // c)
            # runs of consecutive chunks -> one read each
            breaks = np.flatnonzero(np.diff(blocks) != 1) + 1
            runs = [(int(b[0]) * c, min((int(b[-1]) + 1) * c, self.num_frames)) for b in np.split(blocks, breaks)]
            plans[n] = runs
            tasks += [(n, a, b) for a, b in runs]

        def read(t):
            n, a, b = t
            with chunk_errors(f"{self.path}/data/{n}"):
                return np.asarray(self.array(n)[a:b])
        if len(tasks) == 1:
            parts = [read(tasks[0])]
        else:
            with ThreadPoolExecutor(min(_READ_THREADS, len(tasks))) as pool:
                parts = list(pool.map(read, tasks))
        out, k = {}, 0
        for n in names:
            runs = plans[n]
            got = parts[k:k + len(runs)]
            k += len(runs)
            starts = np.array([a for a, _ in runs])
            offsets = np.concatenate([[0], np.cumsum([b - a for a, b in runs])[:-1]])
            block = np.concatenate(got) if len(got) > 1 else got[0]
            which = np.searchsorted(starts, idx, side="right") - 1
            out[n] = block[offsets[which] + (idx - starts[which])]
        return out

    def low_dim(self, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """All frames of the low-dimensional arrays (FRAME_ARRAYS by default): robot state only."""
        return self.frames(0, None, LOW_DIM_NAMES if names is None else names)

    def episode(self, i: int, names: Iterable[str] | None = None) -> EpisodeRecord:
        """Episode i as an EpisodeRecord (all arrays unless ``names`` is given)."""
        m = self.episode_meta(i)
        return EpisodeRecord(task=m["task"], variation=m["variation"], goal=m["goal"], seed=m["seed"],
                             success=m["success"], waypoints=self.waypoints(i),
                             frames=self.episode_frames(i, names))

    def __iter__(self) -> Iterator[EpisodeRecord]:
        for i in range(self.num_episodes):
            yield self.episode(i)


def write_demos(out: str | os.PathLike, episodes: Iterable[EpisodeRecord], *, image_size: int | None = None,
                cameras: Sequence[str] = CAMERA_NAMES, tasks: Sequence[str] | None = None,
                config: Mapping[str, Any] | None = None, inputs: Mapping[str, str] | None = None,
                overwrite: bool = False) -> dict:
    """Write episodes as a complete demos artifact at ``out`` (atomically); returns the manifest."""
    episodes = iter(episodes)
    first = next(episodes, None)
    if image_size is None:
        if first is None:
            raise ArtifactError("write_demos needs image_size when there are no episodes")
        image_size = int(first.frames[f"{cameras[0]}_rgb"].shape[1]) if cameras else 0
    with atomic_artifact(out, overwrite=overwrite) as tmp:
        writer = DemoWriter(tmp / ZARR_NAME, image_size, cameras, tasks=tasks)
        if first is not None:
            writer.append(first)
        for ep in episodes:
            writer.append(ep)
        writer.close()
        reader = DemoReader(tmp / ZARR_NAME)
        summary = demos_summary(reader)
        manifest = make_manifest(DEMOS_KIND, dict(config or {"image_size": image_size, "cameras": list(cameras)}),
                                 schema_version=SCHEMA_VERSION, inputs=inputs, summary=summary,
                                 store=tmp / ZARR_NAME)
        write_manifest(tmp, manifest)
    return manifest


def demos_summary(reader: DemoReader) -> dict:
    """Episodes and frames per task and per variation (used in manifests and `peract info`)."""
    per_task: dict[str, dict] = {t: {"episodes": 0, "frames": 0, "variations": {}} for t in reader.tasks}
    for i in range(reader.num_episodes):
        t = reader.tasks[int(reader.meta["task_index"][i])]
        v = str(int(reader.meta["variation"][i]))
        n = int(reader.episode_lengths[i])
        d = per_task[t]
        d["episodes"] += 1
        d["frames"] += n
        dv = d["variations"].setdefault(v, {"episodes": 0, "frames": 0})
        dv["episodes"] += 1
        dv["frames"] += n
    for d in per_task.values():
        d["variations"] = dict(sorted(d["variations"].items(), key=lambda kv: int(kv[0])))
    return {
        "episodes": reader.num_episodes,
        "frames": reader.num_frames,
        "image_size": reader.image_size,
        "cameras": list(reader.cameras),
        "tasks": per_task,
    }


def robot_visual_meshes_of(demos_manifest: dict) -> str:
    """How the demos' cameras drew the robot (``SimConfig.robot_visual_meshes``): evaluation must
    render it the same way. Demos made before the field existed drew the detailed meshes."""
    return demos_manifest["config"].get("sim", {}).get("robot_visual_meshes", LEGACY_ROBOT_VISUAL_MESHES)


def task_modules_of(demos_manifest: dict) -> list[dict]:
    """The user's task modules the demos were generated with (``[{"module", "path", "sha256"}]``,
    ``peract_data.tasks.task_module_files``); empty for the suite's own tasks. The data contract
    carries them, so evaluation loads the same code."""
    return list(demos_manifest["config"].get("task_modules", []))

