"""VoxelShards (dense batches from a voxels artifact) and TaskUniformSampler."""
from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest
import torch

from peract_data.actions import ActionSpace, discretize
from peract_data.augmentation import AugmentConfig
from peract_data.dataset import TaskUniformSampler, VoxelShards, loss_targets
from peract_data.errors import ArtifactError
from peract_data.scene import SCENE_BOUNDS
from peract_data.voxels import CH_OCC, voxel_center
from stages.voxelize import VoxelizeConfig, voxelize_demos

V = 20
TASK = "slide_block_to_color_target"


@pytest.fixture(scope="module")
def artifacts(small_demos, small_keyframes, tmp_path_factory):
    """The same samples stored twice: default chunking, and tiny voxel chunks (many chunks and shard
    files per sample, a partial last shard) to exercise the ragged reads."""
    import stages.voxelize as vz

    demos, kf = small_demos, small_keyframes
    root = tmp_path_factory.mktemp("ds")
    cfg = VoxelizeConfig(voxel_size=V, language_encoder="hash", augment_copies=1, shard_size=4)
    voxelize_demos(demos, kf, root / "default", cfg)
    mp = pytest.MonkeyPatch()
    mp.setattr(vz, "VOXEL_CHUNK", 100)
    mp.setattr(vz, "VOXEL_SHARD_CHUNKS", 3)
    try:
        voxelize_demos(demos, kf, root / "small", cfg)
    finally:
        mp.undo()
    return root / "default", root / "small"


@pytest.fixture(scope="module")
def ds(artifacts):
    return VoxelShards(artifacts[0])


def test_open_and_sample(ds):
    assert len(ds) == ds.manifest["summary"]["samples"] > 0
    assert ds.tasks == (TASK,) and ds.samples_per_task() == {TASK: len(ds)}
    x = ds[3]
    assert x["voxels"].shape == (10, V, V, V) and x["voxels"].dtype == torch.float32
    assert x["proprio"].shape == (4,) and x["proprio"].dtype == torch.float32
    assert x["lang_tokens"].shape == (77, 64) and x["lang_mask"].dtype == torch.bool and x["lang_mask"].any()
    assert x["translation"].shape == (3,) and x["translation"].dtype == torch.long
    assert x["rotation"].shape == (3,) and x["gripper_open"].shape == () and x["ignore_collisions"].dtype == torch.long
    assert int(x["index"]) == 3 and int(x["task"]) == 0
    # the target voxel index agrees with the stored continuous pose
    p = x["target_pose"].numpy()
    a = discretize(p[:3], p[3:], 1, 1, ActionSpace(bounds=SCENE_BOUNDS, voxel_size=V))
    assert tuple(x["translation"].tolist()) == a.translation
    t = loss_targets(ds.batch([3]))
    assert set(t) == {"trans_index", "trans_coord", "rot_bins", "grip", "collide"}


def test_batch_equals_single_samples(artifacts, ds):
    small = VoxelShards(artifacts[1])
    assert small._chunk == 100 and ds._chunk == 65536
    idx = [len(ds) - 1, 0, 5, 5, 2]
    b = ds.batch(idx)
    b_small = small.batch(idx)
    for k in b:
        assert torch.equal(b[k], b_small[k]), k
    for j, i in enumerate(idx):
        x = ds[i]
        for k in b:
            assert torch.equal(b[k][j], x[k]), k
    for i in range(len(ds)):  # every sample, across chunk and shard boundaries
        s0, s1 = ds.sparse([i])[0], small.sparse([i])[0]
        np.testing.assert_array_equal(s0.indices, s1.indices)
        np.testing.assert_array_equal(s0.xyz, s1.xyz)
        assert len(s0) == int(ds.voxel_ends[i] - ds.voxel_starts[i])


def test_pickles_for_dataloader_workers(ds):
    ds2 = pickle.loads(pickle.dumps(ds))
    assert torch.equal(ds2.batch([1, 4])["voxels"], ds.batch([1, 4])["voxels"])
    cached = VoxelShards(ds.path, cache_chunks=4)
    assert torch.equal(cached.batch([1, 4])["voxels"], ds.batch([1, 4])["voxels"])
    assert torch.equal(cached.batch([4, 1])["voxels"], ds.batch([4, 1])["voxels"])  # from the cache


def test_on_the_fly_augmentation(ds):
    idx = list(range(len(ds)))
    plain = ds.batch(idx)
    a1 = ds.batch(idx, augment=AugmentConfig(), rng=np.random.default_rng(7))
    a2 = ds.batch(idx, augment=AugmentConfig(), rng=np.random.default_rng(7))
    for k in a1:
        assert torch.equal(a1[k], a2[k]), k
    pos = a1["target_pose"][:, :3].numpy()
    assert np.all(pos >= np.asarray(SCENE_BOUNDS[:3])) and np.all(pos <= np.asarray(SCENE_BOUNDS[3:]))
    assert not torch.equal(a1["voxels"], plain["voxels"])
    assert not torch.equal(a1["translation"], plain["translation"])
    assert torch.equal(a1["ignore_collisions"], plain["ignore_collisions"])
    assert torch.equal(a1["proprio"], plain["proprio"])
    space = ActionSpace(bounds=SCENE_BOUNDS, voxel_size=V)
    for j in range(len(idx)):
        p = a1["target_pose"][j].numpy()
        assert tuple(a1["translation"][j].tolist()) == discretize(p[:3], p[3:], 1, 1, space).translation
    for b in (plain, a1):   # the continuous target: in its label's voxel, back to metres exactly
        assert (b["translation_coord"] - b["translation"].float()).abs().max() <= 0.5
        np.testing.assert_allclose(voxel_center(b["translation_coord"].numpy(), SCENE_BOUNDS, V),
                                   b["target_pose"][:, :3].numpy(), atol=1e-5)
    assert set(loss_targets(a1)) >= {"trans_index", "trans_coord"}
    # occupancy is roughly preserved (points leaving the box are dropped, some voxels merge)
    n0 = plain["voxels"][:, CH_OCC].sum().item()
    assert 0.5 * n0 < a1["voxels"][:, CH_OCC].sum().item() <= n0
    with pytest.raises(ValueError, match="rng"):
        ds.batch([0], augment=AugmentConfig())


def test_refuses_other_kinds_and_damage(artifacts, small_demos, tmp_path):
    demos = small_demos
    with pytest.raises(ArtifactError, match="expected 'voxels'"):
        VoxelShards(demos)
    broken = tmp_path / "broken"
    shutil.copytree(artifacts[1], broken)
    shard_files = sorted((broken / "shards.zarr" / "voxels" / "index" / "c").iterdir())
    assert len(shard_files) > 1
    shard_files[0].unlink()
    with pytest.raises(ArtifactError, match="missing"):
        VoxelShards(broken)
    with pytest.raises(IndexError):
        VoxelShards(artifacts[0]).batch([10 ** 6])


def test_sampler_is_task_uniform():
    task_ids = np.array([0] * 1000 + [1] * 10 + [3] * 90)
    s = TaskUniformSampler(task_ids, batch_size=8, seed=0)
    draws = np.concatenate([next(s) for _ in range(1500)])
    tasks = task_ids[draws]
    frac = np.array([(tasks == t).mean() for t in (0, 1, 3)])
    np.testing.assert_allclose(frac, 1 / 3, atol=0.03)
    # within a task every sample is reachable, roughly uniformly
    ones = draws[tasks == 1]
    assert set(ones.tolist()) == set(range(1000, 1010))
    counts = np.bincount(ones - 1000)
    assert counts.min() > 0.5 * counts.mean()
    # two tasks with 100x different sample counts: ~50/50
    s2 = TaskUniformSampler(np.array([5] * 2000 + [9] * 20), batch_size=4, seed=1)
    t2 = np.array([5] * 2000 + [9] * 20)[np.concatenate([next(s2) for _ in range(1000)])]
    assert abs((t2 == 9).mean() - 0.5) < 0.04


def test_sampler_is_deterministic_and_resumes_exactly():
    task_ids = np.array([0] * 7 + [1] * 30 + [2] * 3)
    a = TaskUniformSampler(task_ids, batch_size=4, seed=11)
    b = TaskUniformSampler(task_ids, batch_size=4, seed=11)
    first = [next(a) for _ in range(5)]
    assert all(np.array_equal(x, next(b)) for x in first)
    state = json.loads(json.dumps(a.state_dict()))  # survives a JSON checkpoint
    expected = [next(a) for _ in range(20)]
    c = TaskUniformSampler(task_ids, batch_size=4, seed=999)
    c.load_state_dict(state)
    assert c.batches == 5
    assert all(np.array_equal(x, next(c)) for x in expected)
    other = TaskUniformSampler(np.array([0] * 8 + [1] * 30 + [2] * 3), batch_size=4)
    with pytest.raises(ValueError, match="different dataset"):
        other.load_state_dict(state)
    d = TaskUniformSampler(task_ids, batch_size=4, seed=12)
    assert not np.array_equal(np.concatenate(first), np.concatenate([next(d) for _ in range(5)]))


def test_sampler_on_the_dataset(ds):
    s = TaskUniformSampler(ds.task_ids, batch_size=4, seed=0)
    b = ds.batch(next(s))
    assert b["voxels"].shape == (4, 10, V, V, V)
