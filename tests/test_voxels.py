"""Voxelization: back-projection, the 10-channel grid, the NumPy oracle and sparse storage."""
import numpy as np
import pytest
import torch

from peract_data.geometry import depth_to_points
from peract_data.scene import SCENE_BOUNDS
from peract_data.voxels import (
    CH_INDEX, CH_OCC, CH_RGB, CH_XYZ, NUM_CHANNELS, RGB_QUANTIZATION_ERROR, SparseVoxels, densify_batch,
    VoxelGridBuffer, in_bounds, point_to_voxel_coordinate, point_to_voxel_index, points_from_cameras, sparse_from_points, to_dense, to_sparse,
    voxel_center, voxelize_cameras, voxelize_points, voxelize_points_numpy, xyz_quantization_error,
)

V = 32  # small grids keep the tests fast; the conventions do not depend on V


def _random_pose(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def test_points_from_cameras_matches_depth_to_points():
    rng = np.random.default_rng(0)
    B, N, H, W = 2, 3, 6, 8
    depth = rng.uniform(0.2, 2.5, (B, N, H, W)).astype(np.float32)
    K = np.zeros((B, N, 3, 3))
    T = np.zeros((B, N, 4, 4))
    for b in range(B):
        for n in range(N):
            K[b, n] = [[rng.uniform(50, 120), 0, W / 2], [0, rng.uniform(50, 120), H / 2 - 1], [0, 0, 1]]
            T[b, n] = _random_pose(rng)
    out = points_from_cameras(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(T))
    assert out.shape == (B, N * H * W, 3) and out.dtype == torch.float32
    for b in range(B):
        ref = np.concatenate([depth_to_points(depth[b, n], K[b, n], T[b, n]) for n in range(N)])
        np.testing.assert_allclose(out[b].numpy(), ref, atol=2e-6)
    out64 = points_from_cameras(torch.from_numpy(depth.astype(np.float64)), torch.from_numpy(K), torch.from_numpy(T))
    assert out64.dtype == torch.float64
    np.testing.assert_allclose(out64[1].numpy(), np.concatenate(
        [depth_to_points(depth[1, n], K[1, n], T[1, n]) for n in range(N)]), atol=1e-12)


def test_index_conventions():
    lo = np.array(SCENE_BOUNDS[:3])
    hi = np.array(SCENE_BOUNDS[3:])
    assert point_to_voxel_index(lo, SCENE_BOUNDS, 100).tolist() == [0, 0, 0]
    assert point_to_voxel_index(hi, SCENE_BOUNDS, 100).tolist() == [99, 99, 99]  # upper face -> last
    assert point_to_voxel_index(lo + 0.0149, SCENE_BOUNDS, 100).tolist() == [1, 1, 1]
    np.testing.assert_allclose(voxel_center([0, 0, 0], SCENE_BOUNDS, 100), lo + 0.005)
    np.testing.assert_allclose(voxel_center([99, 50, 10], SCENE_BOUNDS, 100), lo + np.array([99.5, 50.5, 10.5]) * 0.01)
    rng = np.random.default_rng(1)
    p = rng.uniform(lo, hi, (1000, 3))
    c = voxel_center(point_to_voxel_index(p, SCENE_BOUNDS, 100), SCENE_BOUNDS, 100)
    assert np.abs(c - p).max() <= 0.005 + 1e-12
    assert in_bounds(p, SCENE_BOUNDS).all() and not in_bounds(hi + 1e-6, SCENE_BOUNDS)
    # continuous coordinates: voxel_center inverts them, and they stay in the voxel of the index
    coord = point_to_voxel_coordinate(p, SCENE_BOUNDS, 100)
    idx = point_to_voxel_index(p, SCENE_BOUNDS, 100)
    np.testing.assert_allclose(voxel_center(coord, SCENE_BOUNDS, 100), p, atol=1e-12)
    assert np.abs(coord - idx).max() <= 0.5
    outside = point_to_voxel_coordinate([hi + 0.3, lo - 0.3], SCENE_BOUNDS, 100)
    assert outside.tolist() == [[99.5] * 3, [-0.5] * 3]       # clipped to the face voxel's far side


def _hand_points():
    """Three points in one voxel, one in another, two outside, one NaN."""
    lo = np.array(SCENE_BOUNDS[:3])
    s = (np.array(SCENE_BOUNDS[3:]) - lo) / V
    a = lo + s * np.array([3.2, 4.5, 5.5])
    pts = np.array([a, a + s * 0.1, a + s * np.array([0.3, 0.2, 0.05]),
                    lo + s * np.array([10.5, 0.5, 31.9]),
                    lo - 0.01, np.array(SCENE_BOUNDS[3:]) + [0, 0.001, 0], [np.nan, 0.0, 0.0]])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [1, 1, 1], [2, 2, 2], [3, 3, 3]], np.uint8)
    return pts.astype(np.float32), rgb


def test_voxelize_channels_by_hand():
    pts, rgb = _hand_points()
    g = voxelize_points(torch.from_numpy(pts)[None], torch.from_numpy(rgb)[None], SCENE_BOUNDS, V)[0]
    assert g.shape == (NUM_CHANNELS, V, V, V) and g.dtype == torch.float32
    assert g[CH_OCC].sum() == 2                                    # out-of-bounds and NaN dropped
    v0 = g[:, 3, 4, 5]
    np.testing.assert_allclose(v0[CH_XYZ].numpy(), pts[:3].astype(np.float64).mean(0), atol=1e-6)
    np.testing.assert_allclose(v0[CH_RGB].numpy(), rgb[:3].mean(0) / 127.5 - 1, atol=1e-6)
    assert v0[CH_OCC] == 1
    np.testing.assert_allclose(v0[CH_INDEX].numpy(), np.array([3, 4, 5]) / (V - 1), atol=1e-7)
    v1 = g[:, 10, 0, 31]
    np.testing.assert_allclose(v1[CH_RGB].numpy(), np.array([10, 20, 30]) / 127.5 - 1, atol=1e-6)
    empty = g[:, 0, 0, 0]
    assert torch.all(empty[:7] == 0) and torch.all(empty[CH_INDEX] == 0)
    np.testing.assert_allclose(g[CH_INDEX, V - 1, V - 1, V - 1].numpy(), [1, 1, 1])


def test_torch_matches_numpy_oracle():
    rng = np.random.default_rng(2)
    B, P = 2, 20000
    pts = rng.uniform(-0.3, 1.2, (B, P, 3)).astype(np.float32)
    pts[:, :500] = rng.uniform(0.4, 0.45, (B, 500, 3))               # dense cluster: many per voxel
    rgb = rng.integers(0, 256, (B, P, 3), dtype=np.uint8)
    g = voxelize_points(torch.from_numpy(pts), torch.from_numpy(rgb), SCENE_BOUNDS, V).numpy()
    ref = voxelize_points_numpy(pts, rgb, SCENE_BOUNDS, V)
    assert g.shape == ref.shape == (B, 10, V, V, V)
    np.testing.assert_allclose(g, ref, atol=1e-5, rtol=0)
    # unbatched numpy call and float features
    ref0 = voxelize_points_numpy(pts[0], rgb[0].astype(np.float32) / 127.5 - 1, SCENE_BOUNDS, V)
    np.testing.assert_allclose(g[0], ref0, atol=1e-5, rtol=0)


def test_out_buffer_reuse_and_empty_input():
    rng = np.random.default_rng(8)
    pts = torch.from_numpy(rng.uniform(0, 0.9, (2, 3000, 3)).astype(np.float32))
    rgb = torch.from_numpy(rng.integers(0, 256, (2, 3000, 3), dtype=np.uint8))
    fresh = voxelize_points(pts, rgb, SCENE_BOUNDS, V)
    buf = torch.full_like(fresh, 7.0)                                # stale contents are cleared
    assert voxelize_points(pts, rgb, SCENE_BOUNDS, V, out=buf) is buf and torch.equal(buf, fresh)
    other = voxelize_points(pts[:, :10], rgb[:, :10], SCENE_BOUNDS, V, out=buf)
    assert torch.equal(other, voxelize_points(pts[:, :10], rgb[:, :10], SCENE_BOUNDS, V))
    with pytest.raises(ValueError):
        voxelize_points(pts, rgb, SCENE_BOUNDS, V, out=torch.zeros(1, 10, V, V, V))
    empty = voxelize_points(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3, dtype=torch.uint8), SCENE_BOUNDS, V)
    assert empty[0, :7].abs().sum() == 0 and empty[0, CH_INDEX].max() == 1
    outside = voxelize_points(torch.full((1, 5, 3), 5.0), None, SCENE_BOUNDS, V)
    assert outside[0, 3].sum() == 0                                  # occupancy is channel 3 without features


def test_voxel_grid_buffer_equals_fresh_grids_frame_after_frame():
    # consecutive frames occupy different voxels: what the previous frame left must be cleared
    rng = np.random.default_rng(11)
    kernel = VoxelGridBuffer(2, V, SCENE_BOUNDS)                        # compiled CPU kernel
    torch_cl = VoxelGridBuffer(2, V, SCENE_BOUNDS, use_kernel=False)     # torch path, channels-last
    torch_cf = VoxelGridBuffer(2, V, SCENE_BOUNDS, channels_last=False)  # torch path, channels-first
    assert kernel._use_kernel and not torch_cl._use_kernel and not torch_cf._use_kernel
    assert kernel.grid.is_contiguous(memory_format=torch.channels_last_3d) and torch_cf.grid.is_contiguous()
    for n in (4000, 50, 4000, 0):
        pts = rng.uniform(-0.2, 1.0, (2, n, 3)).astype(np.float32)
        pts[:, :n // 10] = rng.uniform(0.4, 0.42, (2, n // 10, 3))     # many points per voxel
        if n >= 3:  # the closed box's corners belong to the grid, NaN points do not
            pts[0, :3] = [SCENE_BOUNDS[:3], SCENE_BOUNDS[3:], [np.nan, 0.5, 0.5]]
        rgb = rng.integers(0, 256, (2, n, 3), dtype=np.uint8)
        pts_t, rgb_t = torch.from_numpy(pts), torch.from_numpy(rgb)
        fresh = voxelize_points(pts_t, rgb_t, SCENE_BOUNDS, V)
        for buf in (torch_cl, torch_cf):
            g = buf.voxelize(pts_t, rgb_t)
            assert g is buf.grid and torch.equal(g, fresh)
        g = kernel.voxelize(pts_t, rgb_t)
        assert g is kernel.grid
        assert torch.equal(g[:, CH_OCC], fresh[:, CH_OCC]) and torch.equal(g[:, CH_INDEX], fresh[:, CH_INDEX])
        torch.testing.assert_close(g, fresh, atol=1e-6, rtol=0)
        np.testing.assert_allclose(g.numpy(), voxelize_points_numpy(pts, rgb, SCENE_BOUNDS, V), atol=1e-5, rtol=0)
        sparse = [sparse_from_points(pts_t[b], rgb_t[b], SCENE_BOUNDS, V) for b in range(2)]
        assert torch.equal(torch_cl.densify(sparse), densify_batch(sparse, V, SCENE_BOUNDS))
    with pytest.raises(ValueError, match="points must be"):
        kernel.voxelize(torch.zeros(1, 10, 3), torch.zeros(1, 10, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="expected 2 SparseVoxels"):
        kernel.densify(sparse[:1])


def test_feature_channel_count_and_no_features():
    pts = torch.rand(1, 100, 3)
    assert voxelize_points(pts, torch.rand(1, 100, 5), SCENE_BOUNDS, 8).shape == (1, 3 + 5 + 1 + 3, 8, 8, 8)
    assert voxelize_points(pts, None, SCENE_BOUNDS, 8).shape == (1, 7, 8, 8, 8)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.uniform(-0.1, 1.0, (2, 5000, 3)).astype(np.float32))
    rgb = torch.from_numpy(rng.integers(0, 256, (2, 5000, 3), dtype=np.uint8))
    cpu = voxelize_points(pts, rgb, SCENE_BOUNDS, V)
    gpu = voxelize_points(pts.cuda(), rgb.cuda(), SCENE_BOUNDS, V)
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-5, rtol=0)


def test_voxelize_cameras_end_to_end():
    """A flat wall of depth seen by a camera looking down -z lands in one layer of voxels."""
    H = W = 16
    K = np.array([[20.0, 0, W / 2], [0, 20.0, H / 2 - 1], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])                        # camera looking straight down
    T[:3, 3] = [0.45, 0.0, 0.8]
    depth = np.full((1, 1, H, W), 0.5, np.float32)                 # plane z = 0.3
    rgb = np.full((1, 1, H, W, 3), 200, np.uint8)
    g = voxelize_cameras(torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(K[None, None]),
                         torch.from_numpy(T[None, None]), SCENE_BOUNDS, V)[0]
    k = point_to_voxel_index([0.45, 0.0, 0.3], SCENE_BOUNDS, V)[2]
    occ = g[CH_OCC]
    assert occ.sum() > 0 and occ[:, :, k].sum() == occ.sum()
    z = g[2][occ > 0]
    torch.testing.assert_close(z, torch.full_like(z, 0.3), atol=1e-5, rtol=0)


# --- sparse ---------------------------------------------------------------------------------

def _scene_grid(Vs=V, seed=4):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.uniform([0, -0.4, 0], [0.9, 0.4, 0.005], (20000, 3)),      # table
                          rng.uniform([0.3, 0.0, 0.0], [0.4, 0.1, 0.1], (5000, 3))])       # box
    rgb = rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)
    return voxelize_points(torch.from_numpy(pts.astype(np.float32))[None], torch.from_numpy(rgb)[None],
                           SCENE_BOUNDS, Vs)[0], pts, rgb


def test_sparse_round_trip_and_error_bound():
    g, pts, rgb = _scene_grid()
    s = to_sparse(g, SCENE_BOUNDS)
    assert s.indices.dtype == np.int32 and s.xyz.dtype == np.uint8 and s.rgb.dtype == np.uint8
    assert len(s) == int(g[CH_OCC].sum()) and s.nbytes == 10 * len(s)
    assert np.all(np.diff(s.indices) > 0)
    d = to_dense(s, V, SCENE_BOUNDS)
    assert d.shape == g.shape and d.dtype == torch.float32
    # occupancy and index channels are exact; xyz and rgb within the stated quantisation
    assert torch.equal(d[CH_OCC], g[CH_OCC]) and torch.equal(d[CH_INDEX], g[CH_INDEX])
    bound = xyz_quantization_error(SCENE_BOUNDS, V)
    assert bound == pytest.approx((1.0 / V) / 510)
    assert (d[CH_XYZ] - g[CH_XYZ]).abs().max().item() <= bound + 1e-6   # + float32 rounding
    assert (d[CH_RGB] - g[CH_RGB]).abs().max().item() <= RGB_QUANTIZATION_ERROR + 1e-6
    # the 100^3 bound quoted in the docs: 1 cm / 510 = 0.0196 mm
    assert xyz_quantization_error(SCENE_BOUNDS, 100) == pytest.approx(1.96e-5, rel=1e-2)
    # exact for the stored precision: a second round trip changes nothing, bit for bit
    s2 = to_sparse(d, SCENE_BOUNDS)
    for f in ("indices", "xyz", "rgb"):
        assert np.array_equal(getattr(s, f), getattr(s2, f))
    assert torch.equal(to_dense(s2, V, SCENE_BOUNDS), d)
    # sparse_from_points is the same thing in one call
    s3 = sparse_from_points(pts.astype(np.float32), rgb, SCENE_BOUNDS, V)
    assert np.array_equal(s3.indices, s.indices) and np.array_equal(s3.xyz, s.xyz)


def test_densify_batch_matches_to_dense():
    items = [to_sparse(_scene_grid(seed=s)[0], SCENE_BOUNDS) for s in (5, 6)]
    items.append(SparseVoxels(np.zeros(0, np.int32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.uint8)))
    batch = densify_batch(items, V, SCENE_BOUNDS)
    assert batch.shape == (3, NUM_CHANNELS, V, V, V)
    for b, s in enumerate(items):
        assert torch.equal(batch[b], to_dense(s, V, SCENE_BOUNDS))
    assert batch[2, :7].abs().sum() == 0 and batch[2, CH_INDEX].max() == 1
    assert densify_batch([], V, SCENE_BOUNDS).shape == (0, NUM_CHANNELS, V, V, V)
