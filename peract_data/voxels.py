"""Point clouds from the stored RGB-D cameras, and the 10-channel voxel grid of PerAct.

Grid and index convention
-------------------------
``bounds = (x_min, y_min, z_min, x_max, y_max, z_max)`` in metres (world = robot base frame,
``peract_data.scene.SCENE_BOUNDS``), cut into ``V`` equal cells per axis (1 cm at V = 100).
A point ``p`` falls in voxel ``floor((p - min) / (max - min) * V)``, clipped to ``[0, V - 1]``
(so a point exactly on the upper face belongs to the last voxel). Points outside the closed box
``min <= p <= max`` (and NaN/inf points) are dropped. The grid is channels-first,
``(C, V, V, V)`` with the spatial axes in x, y, z order: ``grid[:, i, j, k]`` is the voxel whose
centre is ``min + (i + 0.5, j + 0.5, k + 0.5) * (max - min) / V``. The flat index of a voxel is
``i * V * V + j * V + k`` (C order).

Channel order (``NUM_CHANNELS = 10``, see the ``CH_*`` constants)
------------------------------------------------------------------
====  ==============  ===================================================================
0-2   ``CH_XYZ``      mean world x, y, z (metres) of the points in the voxel; 0 if empty
3-5   ``CH_RGB``      mean RGB of those points normalised to [-1, 1] (``rgb / 127.5 - 1``);
                      0 if empty
6     ``CH_OCC``      occupancy: 1 if at least one point fell in the voxel, else 0
7-9   ``CH_INDEX``    normalised voxel index ``(i, j, k) / (V - 1)`` in [0, 1]; set everywhere
====  ==============  ===================================================================

This is the paper's 3 point + 3 RGB + 1 occupancy + 3 position-index channels. The reference
code (peract ``voxel/voxel_grid.py``) orders them xyz, rgb, index, occupancy and divides the index
by ``V`` instead of ``V - 1``; use the constants, not literal offsets. With ``C`` feature channels
other than RGB, :func:`voxelize_points` returns ``3 + C + 1 + 3`` channels in the same order.

Sparse storage (:class:`SparseVoxels`)
--------------------------------------
Only occupied voxels are stored: the flat index (int32) plus 6 uint8, i.e. 10 bytes per voxel.
The mean xyz is stored as the offset of the point mean inside its voxel, ``(xyz - corner) / size``
in [0, 1] quantised to ``round(offset * 255)``: the error is at most ``size / 510`` per axis,
**0.0196 mm at 1 cm voxels** (``xyz_quantization_error``). RGB in [-1, 1] is stored as
``round((rgb + 1) * 127.5)``: error at most ``1 / 255`` (half a step of 2/255). Occupancy and the
index channels are implied. ``to_dense(to_sparse(g))`` equals ``g`` up to that quantisation, and a
second round trip is bit-exact (tests/test_voxels.py).

Speed: :class:`VoxelGridBuffer` (a reused grid, with a compiled CPU kernel) is the fast path, as
allocating, zeroing and filling a fresh 40 MB grid costs more than the voxelization itself; fresh
CPU grids are allocated with transparent huge pages (madvise) to avoid the page faults.
Timings: ``bench/voxelize.py``, docs/experiments.md "Voxelization".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

NUM_CHANNELS = 10
CH_XYZ = slice(0, 3)
CH_RGB = slice(3, 6)
CH_OCC = 6
CH_INDEX = slice(7, 10)
CHANNEL_NAMES = ("x", "y", "z", "r", "g", "b", "occupancy", "index_i", "index_j", "index_k")

Bounds = Sequence[float]


# ----------------------------------------------------------------------------------------------
# Index helpers (numpy, any leading shape)
# ----------------------------------------------------------------------------------------------

def _bounds_np(bounds: Bounds) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of one box (6 numbers) or of one box per point ((..., 6), broadcast against the points)."""
    b = np.asarray(bounds, np.float64)
    b = b.reshape(6) if b.size == 6 else b
    lo, hi = b[..., :3], b[..., 3:]
    if b.shape[-1:] != (6,) or np.any(hi <= lo):
        raise ValueError(f"bounds must be (xmin, ymin, zmin, xmax, ymax, zmax) with max > min: {bounds}")
    return lo, hi


def voxel_sizes(bounds: Bounds, voxel_size: int) -> np.ndarray:
    """Edge length of one voxel along x, y, z in metres."""
    lo, hi = _bounds_np(bounds)
    return (hi - lo) / voxel_size


def in_bounds(points, bounds: Bounds) -> np.ndarray:
    """True where a (..., 3) point lies in the closed box ``min <= p <= max``."""
    lo, hi = _bounds_np(bounds)
    p = np.asarray(points, np.float64)
    return np.all((p >= lo) & (p <= hi), axis=-1)


def point_to_voxel_index(points, bounds: Bounds, voxel_size: int) -> np.ndarray:
    """(..., 3) metric points -> (..., 3) int64 voxel indices, ``floor((p-min)/(max-min)*V)`` clipped
    to ``[0, V-1]`` (points outside the box map to the nearest face voxel; test with in_bounds)."""
    lo, hi = _bounds_np(bounds)
    p = np.asarray(points, np.float64)
    idx = np.floor((p - lo) / (hi - lo) * voxel_size)
    return np.clip(idx, 0, voxel_size - 1).astype(np.int64)


def point_to_voxel_coordinate(points, bounds: Bounds, voxel_size: int) -> np.ndarray:
    """(..., 3) metric points -> (..., 3) float64 continuous voxel coordinates, voxel ``i``'s centre
    at ``i`` (so ``voxel_center`` inverts it), kept within half a voxel of
    :func:`point_to_voxel_index` (a point outside the box comes back on its face voxel's far side)."""
    lo, hi = _bounds_np(bounds)
    c = (np.asarray(points, np.float64) - lo) / (hi - lo) * voxel_size - 0.5
    idx = point_to_voxel_index(points, bounds, voxel_size)
    return np.clip(c, idx - 0.5, idx + 0.5)


def voxel_center(index, bounds: Bounds, voxel_size: int) -> np.ndarray:
    """(..., 3) voxel indices -> (..., 3) metric centres ``min + (index + 0.5) * (max-min)/V``."""
    lo, hi = _bounds_np(bounds)
    return lo + (np.asarray(index, np.float64) + 0.5) * (hi - lo) / voxel_size


def flat_index(index, voxel_size: int) -> np.ndarray:
    idx = np.asarray(index, np.int64)
    return (idx[..., 0] * voxel_size + idx[..., 1]) * voxel_size + idx[..., 2]


def unflatten_index(flat, voxel_size: int) -> np.ndarray:
    f = np.asarray(flat, np.int64)
    return np.stack([f // (voxel_size * voxel_size), (f // voxel_size) % voxel_size, f % voxel_size], -1)


# ----------------------------------------------------------------------------------------------
# Back-projection
# ----------------------------------------------------------------------------------------------

def points_from_cameras(depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Batched back-projection: depth (B, N_cam, H, W) metres, K (B, N_cam, 3, 3) intrinsics,
    T (B, N_cam, 4, 4) camera-to-world extrinsics (OpenCV axes) -> (B, N_cam*H*W, 3) world points.

    Same convention and point order as ``peract_data.geometry.depth_to_points`` applied to each
    camera in turn (camera-major, then row-major pixels): ``x = (u - cx) z / fx``,
    ``y = (v - cy) z / fy`` with u the column and v the row. Skew in K is ignored, as there.
    The result has depth's dtype and device. Pixels that saw nothing (depth = far) become far-away
    points that voxelization drops.
    """
    if depth.dim() != 4:
        raise ValueError(f"depth must be (B, N_cam, H, W), got {tuple(depth.shape)}")
    B, N, H, W = depth.shape
    dt, dev = depth.dtype if depth.is_floating_point() else torch.float32, depth.device
    z = depth.to(dt)
    K = torch.as_tensor(K, dtype=dt, device=dev)
    T = torch.as_tensor(T, dtype=dt, device=dev)
    v = torch.arange(H, dtype=dt, device=dev).view(1, 1, H, 1)
    u = torch.arange(W, dtype=dt, device=dev).view(1, 1, 1, W)
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (u - cx) * z / fx
    y = (v - cy) * z / fy
    cam = torch.stack([x, y, z], dim=-1).reshape(B, N, H * W, 3)
    R, t = T[..., :3, :3], T[..., :3, 3]
    world = cam @ R.transpose(-1, -2) + t.unsqueeze(-2)
    return world.reshape(B, N * H * W, 3)


def normalize_rgb(rgb) -> torch.Tensor:
    """uint8 RGB (or floats in [0, 255]) -> float32 in [-1, 1] (``rgb / 127.5 - 1``)."""
    t = torch.as_tensor(rgb)
    return t.to(torch.float32) / 127.5 - 1.0


# ----------------------------------------------------------------------------------------------
# Voxelization (torch)
# ----------------------------------------------------------------------------------------------

_INDEX_GRID_CACHE: dict = {}


def index_grid(voxel_size: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, V, V, V) normalised index channels ``(i, j, k) / (V - 1)`` (cached per V/device/dtype)."""
    key = (voxel_size, str(torch.device(device) if device is not None else "cpu"), dtype)
    g = _INDEX_GRID_CACHE.get(key)
    if g is None:
        V = voxel_size
        a = torch.arange(V, dtype=torch.float64) / max(V - 1, 1)
        g = torch.empty(3, V, V, V, dtype=torch.float64)
        g[0] = a.view(V, 1, 1)
        g[1] = a.view(1, V, 1)
        g[2] = a.view(1, 1, V)
        g = g.to(dtype=dtype, device=device)
        _INDEX_GRID_CACHE[key] = g
    return g


def _features_to_float(features: torch.Tensor, dtype) -> torch.Tensor:
    if features.dtype == torch.uint8:
        return features.to(dtype) / 127.5 - 1.0
    return features.to(dtype)


# Large fresh CPU tensors: ask the kernel for transparent huge pages before the first touch, since
# with 4 kB pages the page faults of a new 40 MB grid cost more than the voxelization itself; NumPy
# already does this madvise for its large arrays, torch only under THP_MEM_ALLOC_ENABLE=1 set
# before start-up. Harmless where unsupported (falls back silently).
_HUGE = 2 << 20
_MADV_HUGEPAGE = 14
_madvise = None


def _get_madvise():
    global _madvise
    if _madvise is None:
        _madvise = False
        try:
            import ctypes
            import sys
            if sys.platform.startswith("linux"):
                libc = ctypes.CDLL(None, use_errno=True)
                fn = libc.madvise
                fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
                fn.restype = ctypes.c_int
                _madvise = fn
        except (OSError, AttributeError):
            _madvise = False
    return _madvise


def _zeros(shape, dtype, device) -> torch.Tensor:
    device = torch.device(device)
    if device.type != "cpu":
        return torch.zeros(shape, dtype=dtype, device=device)
    t = torch.empty(shape, dtype=dtype)
    nbytes = t.numel() * t.element_size()
    mad = _get_madvise() if nbytes >= 4 * _HUGE else False
    if mad:
        p = t.data_ptr()
        a, e = (p + _HUGE - 1) & ~(_HUGE - 1), (p + nbytes) & ~(_HUGE - 1)
        if e > a:
            mad(a, e - a, _MADV_HUGEPAGE)
    return t.zero_()


def _voxel_means(pts: torch.Tensor, feats: torch.Tensor, bounds: Bounds, V: int):
    """Occupied voxels of a (B, P, 3) cloud: ascending ``b * V^3 + flat`` ids (U,) int64 and the
    mean of ``[xyz, feats]`` per voxel (U, 3 + C). In-bounds test and indices in float64, with the
    same operations as :func:`voxelize_points_numpy`.

    Out-of-bounds points are not removed (a ``nonzero`` + gathers of every array) but sent to one
    sentinel id past the last voxel, grouped with the rest and dropped at the end; ids are int32
    while ``B * V^3`` fits (32-bit keys sort faster)."""
    B, P, _ = pts.shape
    dev, dt = pts.device, pts.dtype
    C = feats.shape[-1]
    lo_np, hi_np = _bounds_np(bounds)
    lo = torch.as_tensor(lo_np, dtype=torch.float64, device=dev)
    hi = torch.as_tensor(hi_np, dtype=torch.float64, device=dev)
    V3 = V * V * V
    sentinel = B * V3
    id_dtype = torch.int32 if sentinel < 2**31 - 1 else torch.int64
    p64 = pts.reshape(B * P, 3).to(torch.float64)
    d = p64 - lo
    # p in [lo, hi] per axis; IEEE subtraction keeps the sign exactly, NaN compares False
    valid = torch.minimum(d, hi - p64).amin(dim=1) >= 0
    ijk = (d / (hi - lo) * V).floor_().clamp_(0, V - 1).to(id_dtype)
    vox = (ijk[:, 0] * V + ijk[:, 1]) * V + ijk[:, 2]
    if B > 1:
        vox += torch.arange(B, dtype=id_dtype, device=dev).repeat_interleave(P) * V3
    vox.masked_fill_(~valid, sentinel)
    occupied, inv, counts = torch.unique(vox, sorted=True, return_inverse=True, return_counts=True)
    sums = torch.zeros(occupied.numel(), 3 + C, dtype=dt, device=dev)
    sums[:, :3].index_add_(0, inv, pts.reshape(B * P, 3))  # two adds into column views: no
    if C:                                                   # (P, 3 + C) concatenation
        sums[:, 3:].index_add_(0, inv, feats.reshape(B * P, C))
    mean = sums / counts.unsqueeze(1).to(dt)
    if occupied.numel() and int(occupied[-1]) == sentinel:
        occupied, mean = occupied[:-1], mean[:-1]
    return occupied.to(torch.int64), mean


def voxelize_points(points: torch.Tensor, features: torch.Tensor | None, bounds: Bounds,
                    voxel_size: int, out: torch.Tensor | None = None) -> torch.Tensor:
    """Points (B, P, 3) metres and features (B, P, C) -> (B, 3 + C + 1 + 3, V, V, V) float grid.

    ``features`` of dtype uint8 are RGB in [0, 255] and are normalised to [-1, 1]; floating
    features are averaged as given (pass RGB already in [-1, 1], e.g. via :func:`normalize_rgb`).
    ``None`` means no feature channels. Channel order: see the module docstring (10 channels for
    RGB). Device and float dtype follow ``points`` (float32 if points are not floating).
    ``out``: optional contiguous buffer of the output's shape, dtype and device to reuse (it is
    overwritten); saves the allocation of a fresh grid per call.

    Voxel indices and the in-bounds test are computed in float64 whatever the input dtype, exactly
    as :func:`voxelize_points_numpy` does, so points on a voxel face land in the same voxel.
    Vectorised, no Python loop over points: ``torch.unique`` groups the points by voxel, one
    ``index_add_`` sums them into a compact (occupied, channels) table (cache-friendly, unlike
    scattering every point into the 40 MB grid), and one flat write puts the means and
    occupancy of all occupied voxels of the batch into the zeroed grid (``index_copy_``).
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, P, 3), got {tuple(points.shape)}")
    B, P, _ = points.shape
    dev = points.device
    dt = points.dtype if points.is_floating_point() else torch.float32
    pts = points.to(dt)
    if features is None:
        feats = pts.new_zeros(B, P, 0)
    else:
        if features.shape[:2] != (B, P):
            raise ValueError(f"features must be (B, P, C) matching points, got {tuple(features.shape)}")
        feats = _features_to_float(features.to(dev), dt)
    C = feats.shape[-1]
    V = int(voxel_size)
    V3 = V * V * V
    nch = 3 + C + 1 + 3
    occ_ch = 3 + C
    shape = (B, nch, V, V, V)
    if out is None:
        out = _zeros(shape, dt, dev)
    else:
        if tuple(out.shape) != shape or out.dtype != dt or out.device != dev or not out.is_contiguous():
            raise ValueError(f"out must be a contiguous {shape} {dt} tensor on {dev}")
        out.zero_()

    occupied, mean = _voxel_means(pts, feats, bounds, V)
    _write_means(out, out, occupied, mean)
    out.view(B, nch, V3)[:, occ_ch + 1:] = index_grid(V, dev, dt).view(1, 3, V3)
    return out


def _write_means(out: torch.Tensor, storage: torch.Tensor, occupied: torch.Tensor,
                 mean: torch.Tensor) -> torch.Tensor:
    """Write the means and occupancy of the occupied voxels (ids ``b * V^3 + flat``) into the
    (B, nch, V, V, V) grid ``out`` (channels-first or channels_last_3d), whose memory is the
    contiguous tensor ``storage``, with one flat ``index_copy_``; returns the offsets written."""
    V3 = out.shape[2] * out.shape[3] * out.shape[4]
    s_b, s_c, s_v = out.stride(0), out.stride(1), out.stride(4)
    occ_ch = mean.shape[1]
    # offset of (b, channel, voxel) = b * s_b + channel * s_c + voxel * s_v (s_v = stride of k,
    # and of the flat voxel index in either layout)
    base = (occupied // V3) * s_b + (occupied % V3) * s_v
    tgt = (base.view(-1, 1) + torch.arange(occ_ch + 1, device=out.device).view(1, -1) * s_c).view(-1)
    if tgt.numel():
        vals = torch.cat([mean, mean.new_ones(mean.shape[0], 1)], dim=1)
        storage.view(-1).index_copy_(0, tgt, vals.view(-1).to(out.dtype))
    return tgt


def _cpu_kernel():
    """The compiled one-pass voxelization kernel (numba), or None without numba. Compiled on
    first use and cached on disk next to this module."""
    global _KERNEL
    if _KERNEL is None:
        try:
            import numba
        except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
            _KERNEL = False
            return None

        @numba.njit(cache=True, nogil=True)
        def voxelize_into(grid, points, rgb, lo, hi, V, previous, occupied):
            # grid: flat channels-last (B, V, V, V, 10) float32 storage; clears the 7 value channels
            # of the ``previous`` voxels, accumulates sums and counts of every in-bounds point, turns
            # them into means and occupancy 1, and writes the occupied ids (b * V^3 + flat) into
            # ``occupied``; returns their number. Same float64 index arithmetic as the numpy
            # reference; float32 sums in point order as the torch path.
            C = 10
            for t in range(previous.shape[0]):
                o = previous[t] * C
                for c in range(7):
                    grid[o + c] = 0.0
            V3 = V * V * V
            e0, e1, e2 = hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]
            n = 0
            for b in range(points.shape[0]):
                for p in range(points.shape[1]):
                    x, y, z = np.float64(points[b, p, 0]), np.float64(points[b, p, 1]), np.float64(points[b, p, 2])
                    if not (x >= lo[0] and x <= hi[0] and y >= lo[1] and y <= hi[1]
                            and z >= lo[2] and z <= hi[2]):
                        continue  # also NaN
                    i = min(max(int(np.floor((x - lo[0]) / e0 * V)), 0), V - 1)
                    j = min(max(int(np.floor((y - lo[1]) / e1 * V)), 0), V - 1)
                    k = min(max(int(np.floor((z - lo[2]) / e2 * V)), 0), V - 1)
                    vid = b * V3 + (i * V + j) * V + k
                    o = vid * C
                    if grid[o + 6] == 0.0:
                        occupied[n] = vid
                        n += 1
                    grid[o] += points[b, p, 0]
                    grid[o + 1] += points[b, p, 1]
                    grid[o + 2] += points[b, p, 2]
                    for c in range(3):
                        grid[o + 3 + c] += np.float32(rgb[b, p, c]) / np.float32(127.5) - np.float32(1.0)
                    grid[o + 6] += 1.0
            for t in range(n):
                o = occupied[t] * C
                count = grid[o + 6]
                for c in range(6):
                    grid[o + c] /= count
                grid[o + 6] = 1.0
            return n

        _KERNEL = voxelize_into
    return _KERNEL or None


_KERNEL = None


class VoxelGridBuffer:
    """A dense (B, 10, V, V, V) grid that is voxelized into again and again (the evaluation loop,
    benchmarks): the index channels are written once, and each call clears only the voxels the
    previous call occupied (~2 % of the grid) instead of zeroing and refilling 40 MB per frame.
    The values are those :func:`voxelize_points` / :func:`densify_batch` return.

    ``channels_last`` (default) lays the grid out as ``torch.channels_last_3d`` - the layout the
    model's 3D convs run fastest on (``TrainConfig.channels_last``) - so the 7 values of a voxel
    share a cache line and writing or clearing a voxel touches one line instead of seven.

    On CPU (channels-last, float32, uint8 RGB) :meth:`voxelize` runs a compiled one-pass kernel
    (numba): per point the same float64 index arithmetic as :func:`voxelize_points_numpy`, the
    sums and counts accumulated straight into the grid, then one division per occupied voxel. It
    gives the values of the torch path (tests/test_voxels.py) several times faster, because the
    torch path needs ~30 passes over the points (sort-based grouping, scatter, gathers).
    ``use_kernel=False`` (or another device / dtype) takes the torch path.

    The returned tensor *is* the buffer: the next call overwrites it. Copy it (or finish with it)
    before voxelizing the next frame.
    """

    def __init__(self, batch_size: int, voxel_size: int, bounds: Bounds,
                 device=None, dtype=torch.float32, channels_last: bool = True, use_kernel: bool = True):
        self.batch_size, self.voxel_size, self.bounds = int(batch_size), int(voxel_size), bounds
        B, V = self.batch_size, self.voxel_size
        dev = device if device is not None else "cpu"
        if channels_last:
            self._storage = _zeros((B, V, V, V, NUM_CHANNELS), dtype, dev)
            self.grid = self._storage.permute(0, 4, 1, 2, 3)
        else:
            self._storage = _zeros((B, NUM_CHANNELS, V, V, V), dtype, dev)
            self.grid = self._storage
        self.grid[:, CH_INDEX] = index_grid(V, self.grid.device, dtype)
        self._written = torch.empty(0, dtype=torch.int64, device=self.grid.device)
        """Ids ``b * V^3 + flat`` of the voxels the last call occupied (cleared by the next)."""
        self._use_kernel = (use_kernel and channels_last and self.grid.device.type == "cpu"
                            and dtype == torch.float32 and _cpu_kernel() is not None)

    def _write(self, occupied: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        if self._written.numel():
            w = self._written
            V3 = self.voxel_size ** 3
            s_b, s_c, s_v = self.grid.stride(0), self.grid.stride(1), self.grid.stride(4)
            base = (w // V3) * s_b + (w % V3) * s_v
            offsets = base.view(-1, 1) + torch.arange(7, device=w.device).view(1, -1) * s_c
            self._storage.view(-1).index_fill_(0, offsets.view(-1), 0.0)
        _write_means(self.grid, self._storage, occupied, mean)
        self._written = occupied
        return self.grid

    def voxelize(self, points: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) points and (B, P, 3) RGB (uint8, or floats in [-1, 1]) -> the 10-channel grid,
        as :func:`voxelize_points`."""
        if points.dim() != 3 or points.shape[0] != self.batch_size or points.shape[-1] != 3:
            raise ValueError(f"points must be ({self.batch_size}, P, 3), got {tuple(points.shape)}")
        if features.shape[:2] != points.shape[:2] or features.shape[-1] != 3:
            raise ValueError(f"features must be (B, P, 3) RGB matching points, got {tuple(features.shape)}")
        if self._use_kernel and features.dtype == torch.uint8:
            return self._voxelize_kernel(points, features)
        dt = self.grid.dtype
        pts = points.to(device=self.grid.device, dtype=dt)
        feats = _features_to_float(features.to(self.grid.device), dt)
        return self._write(*_voxel_means(pts, feats, self.bounds, self.voxel_size))

    def _voxelize_kernel(self, points: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        kernel = _cpu_kernel()
        pts = np.ascontiguousarray(points.detach().cpu().numpy(), dtype=np.float32)
        col = np.ascontiguousarray(rgb.cpu().numpy())
        lo, hi = _bounds_np(self.bounds)
        occupied = np.empty(pts.shape[0] * pts.shape[1], np.int64)
        n = kernel(self._storage.view(-1).numpy(), pts, col, lo, hi, self.voxel_size,
                   self._written.numpy(), occupied)
        self._written = torch.from_numpy(occupied[:n].copy())
        return self.grid

    def densify(self, items: Sequence["SparseVoxels"]) -> torch.Tensor:
        """:class:`SparseVoxels` of ``batch_size`` frames -> the grid, as :func:`densify_batch`."""
        if len(items) != self.batch_size:
            raise ValueError(f"expected {self.batch_size} SparseVoxels, got {len(items)}")
        V = self.voxel_size
        lo, hi = _bounds_np(self.bounds)
        size = (hi - lo) / V
        vals = np.concatenate([_sparse_values(s, V, lo, size)[:, :6] for s in items], axis=0)
        ids = np.concatenate([s.indices.astype(np.int64) + b * V ** 3 for b, s in enumerate(items)])
        dev = self.grid.device
        return self._write(torch.from_numpy(ids).to(dev), torch.from_numpy(vals).to(dev))


def voxelize_cameras(rgb, depth, K, T, bounds: Bounds, voxel_size: int) -> torch.Tensor:
    """Convenience: rgb (B, N_cam, H, W, 3) uint8, depth (B, N_cam, H, W), K, T -> (B, 10, V, V, V)."""
    depth = torch.as_tensor(depth)
    pts = points_from_cameras(depth, K, T)
    B = depth.shape[0]
    feats = torch.as_tensor(rgb).to(depth.device).reshape(B, -1, 3)
    return voxelize_points(pts, feats, bounds, voxel_size)


# ----------------------------------------------------------------------------------------------
# NumPy reference (test oracle and benchmark baseline)
# ----------------------------------------------------------------------------------------------

def voxelize_points_numpy(points: np.ndarray, features: np.ndarray | None, bounds: Bounds,
                          voxel_size: int) -> np.ndarray:
    """Straightforward NumPy version of :func:`voxelize_points` (``np.add.at``), same conventions.

    points (P, 3) or (B, P, 3); features (…, C) (uint8 -> normalised, as there). Returns float32
    (3 + C + 1 + 3, V, V, V), or with a leading B if points had one.
    """
    pts = np.asarray(points, np.float64)
    batched = pts.ndim == 3
    if not batched:
        pts = pts[None]
        features = None if features is None else np.asarray(features)[None]
    B, P, _ = pts.shape
    if features is None:
        feats = np.zeros((B, P, 0))
    else:
        f = np.asarray(features)
        feats = f.astype(np.float64) / 127.5 - 1.0 if f.dtype == np.uint8 else f.astype(np.float64)
    C = feats.shape[-1]
    V = int(voxel_size)
    lo, hi = _bounds_np(bounds)
    nch = 3 + C + 1 + 3
    out = np.zeros((B, nch, V, V, V), np.float32)
    a = np.arange(V, dtype=np.float64) / max(V - 1, 1)
    for bi in range(B):
        p, fe = pts[bi], feats[bi]
        keep = np.all((p >= lo) & (p <= hi), axis=1)
        p, fe = p[keep], fe[keep]
        ijk = np.clip(np.floor((p - lo) / (hi - lo) * V), 0, V - 1).astype(np.int64)
        flat = (ijk[:, 0] * V + ijk[:, 1]) * V + ijk[:, 2]
        sums = np.zeros((V ** 3, 3 + C))
        cnt = np.zeros(V ** 3)
        np.add.at(sums, flat, np.concatenate([p, fe], axis=1))
        np.add.at(cnt, flat, 1.0)
        occ = cnt > 0
        mean = np.zeros_like(sums)
        mean[occ] = sums[occ] / cnt[occ, None]
        o = out[bi].reshape(nch, V ** 3)
        o[: 3 + C] = mean.T
        o[3 + C] = occ
        out[bi, 3 + C + 1] = a[:, None, None]
        out[bi, 3 + C + 2] = a[None, :, None]
        out[bi, 3 + C + 3] = a[None, None, :]
    return out if batched else out[0]


# ----------------------------------------------------------------------------------------------
# Sparse storage
# ----------------------------------------------------------------------------------------------

def xyz_quantization_error(bounds: Bounds, voxel_size: int) -> float:
    """Largest per-axis error in metres of the stored mean xyz (half a 1/255 step of a voxel)."""
    return float(voxel_sizes(bounds, voxel_size).max() / 510.0)


RGB_QUANTIZATION_ERROR = 1.0 / 255.0
"""Largest error of the stored RGB channels (in the [-1, 1] units of the grid)."""


@dataclass
class SparseVoxels:
    """The occupied voxels of one 10-channel grid (see the module docstring).

    ``indices`` (N,) int32 flat voxel indices ``i*V*V + j*V + k``, ascending; ``xyz`` (N, 3) uint8
    point-mean offsets inside the voxel (``round(255 * (xyz - corner) / size)``); ``rgb`` (N, 3)
    uint8 (``round((rgb + 1) * 127.5)``). 10 bytes per occupied voxel.
    """

    indices: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.indices.nbytes + self.xyz.nbytes + self.rgb.nbytes)


def to_sparse(dense, bounds: Bounds) -> SparseVoxels:
    """(10, V, V, V) grid (torch or numpy) -> :class:`SparseVoxels` of its occupied voxels."""
    g = dense.detach().cpu().numpy() if isinstance(dense, torch.Tensor) else np.asarray(dense)
    if g.ndim != 4 or g.shape[0] != NUM_CHANNELS or not (g.shape[1] == g.shape[2] == g.shape[3]):
        raise ValueError(f"expected a (10, V, V, V) grid, got {g.shape}")
    V = g.shape[1]
    flatg = g.reshape(NUM_CHANNELS, -1)
    idx = np.flatnonzero(flatg[CH_OCC] > 0.5)
    return _quantize(idx, flatg[CH_XYZ, idx].T, flatg[CH_RGB, idx].T, V, bounds)


def _quantize(idx: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, V: int, bounds: Bounds) -> SparseVoxels:
    lo, hi = _bounds_np(bounds)
    size = (hi - lo) / V
    corner = lo + unflatten_index(idx, V) * size
    off = (xyz.astype(np.float64) - corner) / size
    q_xyz = np.clip(np.rint(off * 255.0), 0, 255).astype(np.uint8)
    q_rgb = np.clip(np.rint((rgb.astype(np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return SparseVoxels(indices=idx.astype(np.int32), xyz=q_xyz, rgb=q_rgb)


def _sparse_values(s: SparseVoxels, voxel_size: int, lo: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(N, 7) float32: xyz, rgb, occupancy of the stored voxels (the dequantisation)."""
    idx = s.indices.astype(np.int64)
    corner = lo + unflatten_index(idx, voxel_size) * size
    xyz = corner + s.xyz.astype(np.float64) / 255.0 * size
    rgb = s.rgb.astype(np.float64) / 127.5 - 1.0
    return np.concatenate([xyz, rgb, np.ones((len(idx), 1))], axis=1).astype(np.float32)


def to_dense(sparse: SparseVoxels, voxel_size: int, bounds: Bounds,
             device=None) -> torch.Tensor:
    """:class:`SparseVoxels` -> (10, V, V, V) float32 torch grid."""
    return densify_batch([sparse], voxel_size, bounds, device=device)[0]


def densify_batch(items: Sequence[SparseVoxels], voxel_size: int, bounds: Bounds,
                  device=None) -> torch.Tensor:
    """List of :class:`SparseVoxels` -> (B, 10, V, V, V) float32: one flat ``index_copy_`` (an
    index_put) writes all occupied channels of the whole batch, plus one broadcast copy of the
    index channels. ``device`` picks where the grid is built (the small tables are moved there)."""
    V = int(voxel_size)
    V3 = V ** 3
    B = len(items)
    lo, hi = _bounds_np(bounds)
    size = (hi - lo) / V
    dev = torch.device(device) if device is not None else torch.device("cpu")
    out = _zeros((B, NUM_CHANNELS, V3), torch.float32, dev)
    if B:
        vals = np.concatenate([_sparse_values(s, V, lo, size) for s in items], axis=0)
        flat = np.concatenate([s.indices.astype(np.int64) for s in items])
        bidx = np.repeat(np.arange(B, dtype=np.int64), [len(s) for s in items])
        if len(flat):
            # flat offsets b * 10 * V3 + channel * V3 + voxel for channels 0..6 (xyz, rgb, occupancy)
            tgt = (bidx * (NUM_CHANNELS * V3) + flat)[:, None] + np.arange(7, dtype=np.int64)[None] * V3
            out.view(-1).index_copy_(0, torch.from_numpy(tgt.reshape(-1)).to(dev),
                                     torch.from_numpy(vals.reshape(-1)).to(dev))
        out[:, CH_INDEX] = index_grid(V, dev, torch.float32).view(1, 3, V3)
    return out.view(B, NUM_CHANNELS, V, V, V)


def sparse_from_points(points, rgb, bounds: Bounds, voxel_size: int) -> SparseVoxels:
    """Voxelize one frame's (P, 3) points with (P, 3) uint8 RGB straight to :class:`SparseVoxels`
    without building the dense grid; equals ``to_sparse(voxelize_points(...)[0])``."""
    pts = torch.as_tensor(points)
    pts = (pts if pts.is_floating_point() else pts.to(torch.float32))[None]
    feats = _features_to_float(torch.as_tensor(rgb).to(pts.device)[None], pts.dtype)
    if feats.shape[-1] != 3:
        raise ValueError("sparse storage holds RGB: features must have 3 channels")
    occupied, mean = _voxel_means(pts, feats, bounds, int(voxel_size))
    m = mean.cpu().numpy()
    return _quantize(occupied.cpu().numpy(), m[:, :3], m[:, 3:6], int(voxel_size), bounds)
