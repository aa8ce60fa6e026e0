"""Rerun logging helpers: cameras, point clouds, poses, trajectories, voxel grids.

Written against rerun-sdk 0.41 (``rr.set_time``, ``rr.Scalars``, ``rr.TransformAxes3D``,
``RecordingStream.set_sinks``); the Rerun API changes often between releases, keep the pin.

Every helper takes an explicit ``rr.RecordingStream`` (never the global one), logs at the
stream's current time (``rec.set_time("frame", sequence=i)``) unless ``static=True``, and takes
NumPy arrays in this project's conventions:

* world frame: PyBullet's, z up, metres (logged ``RIGHT_HAND_Z_UP`` on ``world``);
* cameras: ``K`` for the OpenCV frame (x right, y down, z forward) and ``T`` the camera-to-world
  4x4 of that frame (``peract_data.sim.cameras``). That is Rerun's default pinhole convention
  (``camera_xyz = RDF``), so ``T`` goes into ``Transform3D`` and ``K`` into ``Pinhole`` unchanged.
  A depth pixel at array index (row v, column u) back-projects (``depth_to_points``) to a point
  that the logged transform + pinhole project to image coordinates exactly (u, v); Rerun's own
  depth-image back-projection uses the same integer-pixel formula. (Rerun draws image pixel u over
  [u, u+1), so in the 2D view a projected point sits on the top-left corner of its pixel.)
* gripper poses: ``(x, y, z, qx, qy, qz, qw)`` rows (``gripper_pose``, waypoints).
* voxels: ``peract_data.voxels`` conventions: ``bounds = (xmin, ymin, zmin, xmax, ymax, zmax)``,
  ``voxel_size`` = cells per axis, index (i, j, k) with centre ``min + (idx + 0.5) * cell``.

Entity paths used by ``stages.view`` are the constants below.
"""
from __future__ import annotations

import os
from typing import Iterable, Sequence

import numpy as np

import rerun as rr

from peract_data.geometry import depth_to_points
from peract_data.voxels import in_bounds, unflatten_index, voxel_center, voxel_sizes

WORLD = "world"
SCENE_BOX = "world/scene_bounds"
CAMERAS = "world/cameras"          # world/cameras/<name> (Transform3D + Pinhole), .../rgb, .../depth
POINTS = "world/points"            # fused, coloured point cloud of all cameras
GRIPPER = "world/gripper"          # Transform3D + TransformAxes3D of the tool point
TRAJECTORY = "world/trajectory"    # LineStrips3D of the tool positions so far
WAYPOINTS = "world/waypoints"      # oracle waypoints (static Points3D)
KEYFRAMES = "world/keyframes"      # keyframe tool positions (static Points3D)
NEXT_KEYFRAME = "world/keyframes/next"  # pose of the next keyframe (the action target)
VOXELS = "world/voxels"            # occupied voxels of a sample (Boxes3D)
TARGET = "world/target"            # .../voxel: target voxel (wire box), .../pose: continuous target pose,
                                   # .../discrete: the pose decoded from the discrete action
Q_MAP = "world/q_map"              # top-k voxels of the translation Q-map by softmax probability (Boxes3D)
PREDICTION = "world/prediction"    # .../voxel: the argmax voxel (wire box), .../pose: the predicted pose
Q = "q"                            # q/rotation/x|y|z, q/gripper, q/collide: softmax probabilities (BarChart)
AUGMENTED_VOXELS = "augmented/voxels"  # with --augmented: the augmented copy of the sample, beside world/voxels
AUGMENTED_TARGET = "augmented/target"  # ... and its target (same sub-entities as world/target)
GOAL = "goal"                      # TextDocument
EVENTS = "events"                  # TextLog: goal, keyframes
JOINTS = "robot/joints"            # robot/joints/<i>: Scalars
GRIPPER_OPEN = "robot/gripper_open"

__all__ = [
    "WORLD", "SCENE_BOX", "CAMERAS", "POINTS", "GRIPPER", "TRAJECTORY", "WAYPOINTS", "KEYFRAMES",
    "NEXT_KEYFRAME", "VOXELS", "TARGET", "Q_MAP", "PREDICTION", "Q", "GOAL", "EVENTS", "JOINTS", "GRIPPER_OPEN",
    "new_recording", "grpc_url", "attach_sinks", "log_world", "log_camera", "fused_points",
    "log_points", "log_pose", "log_trajectory", "log_markers", "log_scalars", "log_voxels",
    "log_voxel_box", "value_colors", "softmax", "q_map_top_k", "log_q_map", "log_action_distributions", "rrd_index",
]


# ----------------------------------------------------------------------------------------------
# Recordings and sinks
# ----------------------------------------------------------------------------------------------

def new_recording(application_id: str = "peract", recording_id: str | None = None) -> rr.RecordingStream:
    """A non-global recording with only the timelines we set (no log_time / log_tick)."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def grpc_url(addr: str) -> str:
    """``host:port`` (or a full ``rerun+http://...`` URL) -> the viewer's gRPC proxy URL."""
    addr = addr.strip()
    if "://" in addr:
        return addr
    if ":" not in addr:
        addr = f"{addr}:9876"
    return f"rerun+http://{addr}/proxy"


def attach_sinks(rec: rr.RecordingStream, *, save: str | os.PathLike | None = None, spawn: bool = False,
                 connect: str | None = None, spawn_port: int = 9876) -> None:
    """Send ``rec`` to any combination of an .rrd file, a freshly spawned viewer and a running viewer.

    Call before logging anything: data logged earlier does not reach sinks attached later.
    """
    sinks: list = []
    if save is not None:
        sinks.append(rr.FileSink(os.fspath(save)))
    if spawn:
        rr.spawn(port=spawn_port, connect=False)
        sinks.append(rr.GrpcSink(grpc_url(f"127.0.0.1:{spawn_port}")))
    if connect:
        url = grpc_url(connect)
        if not (spawn and url == grpc_url(f"127.0.0.1:{spawn_port}")):
            sinks.append(rr.GrpcSink(url))
    if not sinks:
        raise ValueError("no sink: pass save, spawn or connect")
    rec.set_sinks(*sinks)


# ----------------------------------------------------------------------------------------------
# Scene, cameras, point clouds
# ----------------------------------------------------------------------------------------------

def log_world(rec: rr.RecordingStream, bounds: Sequence[float] | None = None) -> None:
    """Static: z-up world axes and (optionally) the scene bounds as a wire box."""
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if bounds is not None:
        b = np.asarray(bounds, np.float64).reshape(6)
        rec.log(SCENE_BOX, rr.Boxes3D(mins=[b[:3]], sizes=[b[3:] - b[:3]], colors=[(160, 160, 160)],
                                      radii=0.002, labels=["scene bounds"]), static=True)


def log_camera(rec: rr.RecordingStream, entity: str, K: np.ndarray, T_world_cam: np.ndarray,
               resolution: tuple[int, int], *, rgb: np.ndarray | None = None, depth: np.ndarray | None = None,
               far: float | None = None, pose: bool = True, static: bool = False) -> None:
    """One camera at ``entity``: ``Transform3D`` (camera-to-world, OpenCV axes) + ``Pinhole`` (K,
    resolution = (width, height)), its RGB image at ``entity/rgb`` and metric depth at
    ``entity/depth``. Depth pixels at ``far`` or beyond (nothing seen) are logged as 0 = invalid, so
    the viewer does not draw them. ``pose=False`` skips the transform and pinhole (unchanged pose).
    """
    if pose:
        T = np.asarray(T_world_cam, np.float64)
        rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                rr.Pinhole(image_from_camera=np.asarray(K, np.float64), resolution=[int(resolution[0]), int(resolution[1])],
                           image_plane_distance=0.1),
                static=static)
    if rgb is not None:
        rec.log(f"{entity}/rgb", rr.Image(np.ascontiguousarray(rgb)), static=static)
    if depth is not None:
        d = np.asarray(depth, np.float32)
        if far is not None:
            d = np.where(d >= far * (1 - 1e-4), np.float32(0), d)
        rec.log(f"{entity}/depth", rr.DepthImage(d, meter=1.0), static=static)


def fused_points(depths: Iterable[np.ndarray], Ks: Iterable[np.ndarray], Ts: Iterable[np.ndarray],
                 rgbs: Iterable[np.ndarray] | None = None, bounds: Sequence[float] | None = None,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """World points (N, 3) float32 of all cameras (``depth_to_points``), and their uint8 RGB (N, 3),
    kept only inside ``bounds`` (closed box). ``stride`` > 1 keeps every stride-th pixel per axis."""
    pts, cols = [], []
    rgbs = list(rgbs) if rgbs is not None else None
    for c, (d, K, T) in enumerate(zip(depths, Ks, Ts)):
        d = np.asarray(d)
        p = depth_to_points(d, np.asarray(K), np.asarray(T)).reshape(d.shape + (3,))
        col = None if rgbs is None else np.asarray(rgbs[c]).reshape(d.shape + (3,))
        if stride > 1:
            p = p[::stride, ::stride]
            col = None if col is None else col[::stride, ::stride]
        p = p.reshape(-1, 3)
        keep = np.isfinite(p).all(axis=1)
        if bounds is not None:
            keep &= in_bounds(p, bounds)
        pts.append(p[keep].astype(np.float32))
        if col is not None:
            cols.append(col.reshape(-1, 3)[keep].astype(np.uint8))
    points = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
    colors = (np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)) if rgbs is not None else None
    return points, colors


def log_points(rec: rr.RecordingStream, entity: str, points: np.ndarray, colors: np.ndarray | None = None,
               radius: float = 0.003, static: bool = False) -> None:
    rec.log(entity, rr.Points3D(np.asarray(points, np.float32), colors=colors, radii=radius), static=static)


# ----------------------------------------------------------------------------------------------
# Poses, trajectories, markers, scalars
# ----------------------------------------------------------------------------------------------

def log_pose(rec: rr.RecordingStream, entity: str, pose: np.ndarray, axis_length: float = 0.05,
             static: bool = False) -> None:
    """A pose ``(x, y, z, qx, qy, qz, qw)`` as ``Transform3D`` + ``TransformAxes3D`` (x red, y green,
    z blue; for the Panda tool frame z is the approach axis)."""
    p = np.asarray(pose, np.float64).reshape(7)
    rec.log(entity, rr.Transform3D(translation=p[:3], quaternion=rr.Quaternion(xyzw=p[3:7])),
            rr.TransformAxes3D(axis_length), static=static)


def log_trajectory(rec: rr.RecordingStream, entity: str, positions: np.ndarray,
                   color: tuple[int, int, int] = (255, 140, 0), radius: float = 0.002, static: bool = False) -> None:
    pos = np.asarray(positions, np.float32).reshape(-1, 3)
    rec.log(entity, rr.LineStrips3D([pos], colors=[color], radii=radius), static=static)


def log_markers(rec: rr.RecordingStream, entity: str, positions: np.ndarray, labels: Sequence[str] | None = None,
                color: tuple[int, int, int] = (255, 0, 255), radius: float = 0.008, static: bool = True) -> None:
    pos = np.asarray(positions, np.float32).reshape(-1, 3)
    rec.log(entity, rr.Points3D(pos, colors=[color], radii=radius, labels=list(labels) if labels is not None else None),
            static=static)


def log_scalars(rec: rr.RecordingStream, prefix: str, values: np.ndarray) -> None:
    """``prefix/<i>`` = values[i] (one ``Scalars`` series per entry)."""
    for i, v in enumerate(np.asarray(values, np.float64).reshape(-1)):
        rec.log(f"{prefix}/{i}", rr.Scalars(float(v)))


# ----------------------------------------------------------------------------------------------
# Voxel grids
# ----------------------------------------------------------------------------------------------

def _voxel_indices(indices: np.ndarray, voxel_size: int) -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim == 1:  # flat C-order indices i*V*V + j*V + k
        idx = unflatten_index(idx, voxel_size)
    idx = idx.reshape(-1, 3).astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= voxel_size):
        raise ValueError(f"voxel indices must be in [0, {voxel_size})")
    return idx


def log_voxels(rec: rr.RecordingStream, entity: str, indices: np.ndarray, colors: np.ndarray | None,
               voxel_size: int, bounds: Sequence[float], *, fill: bool = True, shrink: float = 1.0,
               static: bool = False) -> int:
    """Occupied voxels as one ``Boxes3D`` batch at their world centres.

    ``indices``: (M, 3) voxel indices (i, j, k) or (M,) flat C-order indices; ``colors``: (M, 3)
    uint8 RGB, one colour for all, or None. ``shrink`` < 1 draws each box smaller than its cell
    (gaps make dense grids readable). Returns M.
    """
    idx = _voxel_indices(indices, voxel_size)
    centers = voxel_center(idx, bounds, voxel_size).astype(np.float32)
    half = (voxel_sizes(bounds, voxel_size) * 0.5 * shrink).astype(np.float32)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            raise ValueError("voxel colors must be uint8 RGB")
    rec.log(entity, rr.Boxes3D(centers=centers, half_sizes=[half], colors=colors,
                               fill_mode=rr.components.FillMode.Solid if fill else rr.components.FillMode.MajorWireframe),
            static=static)
    return len(idx)


def log_voxel_box(rec: rr.RecordingStream, entity: str, index: Sequence[int], voxel_size: int,
                  bounds: Sequence[float], color: tuple[int, int, int] = (255, 0, 0), label: str | None = None,
                  scale: float = 1.6, static: bool = False) -> None:
    """Highlight one voxel (e.g. the target translation) with a wire box ``scale`` times its cell."""
    idx = _voxel_indices(np.asarray(index).reshape(1, 3), voxel_size)
    center = voxel_center(idx, bounds, voxel_size).astype(np.float32)
    half = (voxel_sizes(bounds, voxel_size) * 0.5 * scale).astype(np.float32)
    rec.log(entity, rr.Boxes3D(centers=center, half_sizes=[half], colors=[color], radii=0.0015,
                               labels=[label] if label else None), static=static)


_VIRIDIS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], np.float64)


def value_colors(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """(M,) scalars -> (M, 3) uint8 colours on a 5-stop viridis ramp (e.g. Q-values of voxels)."""
    v = np.asarray(values, np.float64).reshape(-1)
    if not v.size:
        return np.zeros((0, 3), np.uint8)
    lo = float(np.min(v)) if vmin is None else vmin
    hi = float(np.max(v)) if vmax is None else vmax
    t = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(v)
    x = t * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(np.int64), len(_VIRIDIS) - 2)
    f = (x - i)[:, None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# Model outputs: the translation Q-map and the rotation / gripper / collide distributions
# ----------------------------------------------------------------------------------------------

def softmax(logits: np.ndarray, axis: int = -1) -> np.ndarray:
    """Numerically stable softmax (float64)."""
    x = np.asarray(logits, np.float64)
    x = np.exp(x - np.max(x, axis=axis, keepdims=True))
    return x / np.sum(x, axis=axis, keepdims=True)


def q_map_top_k(q: np.ndarray, k: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` most probable voxels of one (V, V, V) translation Q-map under the softmax over all
    V³ voxels: (k, 3) indices (i, j, k) and their probabilities (k,), most probable first (ties by
    flat index)."""
    q = np.asarray(q, np.float64)
    if q.ndim != 3 or len(set(q.shape)) != 1:
        raise ValueError(f"a translation Q-map is (V, V, V), got {q.shape}")
    if k < 1:
        raise ValueError(f"top-k must be >= 1, got {k}")
    p = softmax(q.reshape(-1))
    k = min(int(k), p.size)
    top = np.argpartition(-p, k - 1)[:k] if k < p.size else np.arange(p.size)
    top = top[np.lexsort((top, -p[top]))]
    return unflatten_index(top, q.shape[0]), p[top]


def log_q_map(rec: rr.RecordingStream, entity: str, q: np.ndarray, bounds: Sequence[float], k: int = 1000,
              shrink: float = 0.6, static: bool = False) -> dict:
    """The top-``k`` voxels of a (V, V, V) translation Q-map (:func:`q_map_top_k`) as solid boxes
    ``shrink`` times their cell, coloured by probability (:func:`value_colors`, viridis from 0 to
    the highest probability); the probabilities themselves go beside the boxes as an ``AnyValues``
    column ``probability`` (same order as the boxes). Returns {"voxels", "max_probability", "mass"} (mass = the
    probability the k voxels cover)."""
    q = np.asarray(q)
    V = int(q.shape[-1])
    idx, prob = q_map_top_k(q, k)
    centers = voxel_center(idx, bounds, V).astype(np.float32)
    half = (voxel_sizes(bounds, V) * 0.5 * shrink).astype(np.float32)
    rec.log(entity, rr.Boxes3D(centers=centers, half_sizes=[half], colors=value_colors(prob, 0.0, float(prob[0])),
                               fill_mode=rr.components.FillMode.Solid),
            rr.AnyValues(probability=prob.astype(np.float32)), static=static)
    return {"voxels": int(len(idx)), "max_probability": float(prob[0]), "mass": float(prob.sum())}


ROTATION_AXES = ("x", "y", "z")


def log_action_distributions(rec: rr.RecordingStream, prefix: str, rot_logits: np.ndarray | None = None,
                             grip_logits: np.ndarray | None = None, collide_logits: np.ndarray | None = None,
                             static: bool = False) -> dict:
    """Softmax probabilities as ``BarChart``s: ``prefix/rotation/x|y|z`` (one bar per Euler bin of
    roll, pitch, yaw; ``rot_logits`` (3, bins)), ``prefix/gripper`` (bars: closed, open) and
    ``prefix/collide`` (bars: avoid, ignore collisions). Any of the three may be None (not logged).
    Returns the probabilities logged, as lists."""
    out: dict = {}
    if rot_logits is not None:
        p = softmax(np.asarray(rot_logits).reshape(3, -1))
        for axis, row in zip(ROTATION_AXES, p):
            rec.log(f"{prefix}/rotation/{axis}", rr.BarChart(row.astype(np.float32), color=(80, 160, 255)),
                    static=static)
        out["rotation"] = p.tolist()
    for name, logits in (("gripper", grip_logits), ("collide", collide_logits)):
        if logits is not None:
            p = softmax(np.asarray(logits).reshape(-1))
            rec.log(f"{prefix}/{name}", rr.BarChart(p.astype(np.float32), color=(255, 160, 60)), static=static)
            out[name] = p.tolist()
    return out


# ----------------------------------------------------------------------------------------------
# Reading a recording back
# ----------------------------------------------------------------------------------------------

def rrd_index(path: str | os.PathLike, timeline: str = "frame") -> dict[str, dict]:
    """What an .rrd holds, read with the installed SDK (``rerun.chunk.RrdReader``):
    ``{entity_path: {"static": bool, "frames": sorted list of ``timeline`` values, "components": [...]}}``.
    Entity paths are given without the leading slash; Rerun's internal ``__properties`` is left out."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(os.fspath(path)).stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        e = out.setdefault(entity, {"static": False, "frames": set(), "components": set()})
        rb = chunk.to_record_batch()
        timelines = set(chunk.timeline_names)
        for name in rb.schema.names:  # archetype components ("Boxes3D:centers") and AnyValues columns
            if name not in timelines and not name.startswith("rerun."):
                e["components"].add(name)
        if chunk.is_static:
            e["static"] = True
        elif timeline in chunk.timeline_names:
            e["frames"].update(int(x) for x in rb.column(timeline).to_numpy())
    for e in out.values():
        e["frames"] = sorted(e["frames"])
        e["components"] = sorted(e["components"])
    return out
