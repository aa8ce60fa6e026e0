"""The generate stage with the synthetic recorder (tests/synthetic_recorder.py): seeds, retries,
workers, shards, resume, content ids. The real simulator is exercised by the last test (skipped
when peract_data.episodes cannot be imported)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import synthetic_recorder as synth
from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError
from peract_data.seeds import SPLIT_SEED_RANGES, SeedRangeError, balanced_variation, episode_seed, split_of_seed
from peract_data.storage import read_manifest
from stages.generate import GenerateConfig, generate_demos, merge_demos, parse_shard, partial_path

REC = "synthetic_recorder:record_demo"
SIZE = 16
TASKS = ("synth_reach", "synth_push")


def cfg(**kw) -> GenerateConfig:
    base = dict(tasks=TASKS, episodes=4, split="train", seed=3, image_size=SIZE)
    base.update(kw)
    return GenerateConfig(**base)


def assert_same_data(a: Path, b: Path) -> None:
    ra, rb = DemoReader(a), DemoReader(b)
    assert ra.array_names == rb.array_names
    for name in ra.array_names:
        x, y = ra.frames(names=[name])[name], rb.frames(names=[name])[name]
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    for name in ra.meta:
        np.testing.assert_array_equal(ra.meta[name], rb.meta[name], err_msg=name)
    assert ra.goals == rb.goals and ra.tasks == rb.tasks
    np.testing.assert_array_equal(ra._waypoints, rb._waypoints)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "demos"
    manifest = generate_demos(cfg(), out, recorder=REC, progress=False)
    return out, manifest


# --- seeds ------------------------------------------------------------------------------------------

def test_seed_ranges_disjoint_and_guarded():
    spans = sorted(SPLIT_SEED_RANGES.values())
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
    assert episode_seed("train", 0, 0, 0, 10) == 0
    assert episode_seed("val", 5, 3, 2, 10) == 1_000_000 + 5 + 32
    assert split_of_seed(episode_seed("test", 0, 7, 1, 10)) == "test"
    with pytest.raises(SeedRangeError, match="leaves the train range"):
        episode_seed("train", 999_990, 1, 0, 10)
    with pytest.raises(ArtifactError):
        episode_seed("train", 0, 0, 10, 10)
    with pytest.raises(ArtifactError, match="unknown split"):
        episode_seed("dev", 0, 0, 0, 10)
    with pytest.raises(SeedRangeError):  # a whole run is checked before anything starts
        cfg(episodes=200_000).validated()


# --- one run -----------------------------------------------------------------------------------------

def test_generate_stores_successes_in_canonical_order(full_run):
    out, manifest = full_run
    assert sorted(p.name for p in out.parent.iterdir()) == ["demos"]  # no partial/tmp left
    r = DemoReader(out)
    assert r.num_episodes == 8 and r.tasks == TASKS
    assert r.episode_tasks == ["synth_reach"] * 4 + ["synth_push"] * 4
    assert list(r.meta["episode_index"]) == [0, 1, 2, 3] * 2
    # seed 3: 3 -> success=False, 4 -> DemoFailure, 5 -> ok; episode 1: 13 fails, 14 ok; ...
    for e in range(r.num_episodes):
        m = r.episode_meta(e)
        seeds = [episode_seed("train", 3, m["episode_index"], a, 10) for a in range(10)]
        first_ok = next(s for s in seeds if s % 5 != 3 and s % 7 != 4)
        assert m["seed"] == first_ok
        ref = synth.record_demo(m["task"], m["seed"], SIZE)
        assert r.episode(e).frames["front_rgb"].tobytes() == ref.frames["front_rgb"].tobytes()
    s = manifest["summary"]["tasks"]["synth_reach"]
    # attempts: episode 0 tries seeds 3 (success=False), 4 (DemoFailure), 5; episodes 1-3 two seeds each
    assert s["episodes"] == 4 and s["attempts"] == 9 and s["failures"] == 5 and s["retries"] == 5
    assert s["failure_reasons"] == {"success=False": 4, "plan_failed": 1}
    assert read_manifest(out) == manifest
    assert manifest["config"]["recorder"] == REC and manifest["config"]["shard"] == [0, 1]


@pytest.mark.slow  # 2 spawn workers
def test_workers_do_not_change_data_or_content_id(full_run, tmp_path):
    out, manifest = full_run
    m2 = generate_demos(cfg(workers=2), tmp_path / "w2", recorder=REC, progress=False)
    assert m2["content_id"] == manifest["content_id"]
    assert m2["config"]["workers"] == 2
    assert_same_data(out, tmp_path / "w2")


def test_content_id_changes_with_config(full_run, tmp_path):
    _, manifest = full_run
    m = generate_demos(cfg(episodes=1, tasks=("synth_reach",)), tmp_path / "a", recorder=REC, progress=False)
    m2 = generate_demos(cfg(episodes=1, tasks=("synth_reach",), seed=4), tmp_path / "b", recorder=REC, progress=False)
    assert len({m["content_id"], m2["content_id"], manifest["content_id"]}) == 3


def test_shards_partition_and_merge_equals_full_run(full_run, tmp_path):
    out, manifest = full_run
    parts = []
    for k in range(3):
        p = tmp_path / f"shard{k}"
        m = generate_demos(cfg(shard=(k, 3)), p, recorder=REC, progress=False)
        assert m["config"]["shard"] == [k, 3]
        parts.append(p)
    seen = []
    for k, p in enumerate(parts):
        r = DemoReader(p)
        idx = list(zip(r.episode_tasks, r.meta["episode_index"].tolist()))
        assert all(i % 3 == k for _, i in idx)
        seen += idx
    assert sorted(seen) == sorted((t, i) for t in TASKS for i in range(4))  # exactly once each
    merged = merge_demos(parts, tmp_path / "merged")
    assert merged["content_id"] == manifest["content_id"]
    assert merged["summary"]["tasks"]["synth_reach"]["attempts"] == manifest["summary"]["tasks"]["synth_reach"]["attempts"]
    assert_same_data(out, tmp_path / "merged")
    with pytest.raises(ArtifactError, match="cover one run"):
        merge_demos(parts[:2], tmp_path / "bad")


def test_too_many_failures_names_the_task(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(ArtifactError, match="task 'synth_never' episode 0: all 3 attempts failed"):
        generate_demos(cfg(tasks=("synth_reach", "synth_never"), episodes=1, max_attempts_per_episode=3), out,
                       recorder=REC, progress=False)
    assert not out.exists()


def test_recorder_bug_is_not_retried(tmp_path):
    with pytest.raises(ValueError, match="synthetic recorder bug"):
        generate_demos(cfg(tasks=("synth_buggy",), episodes=1), tmp_path / "bug", recorder=REC, progress=False)
    assert not (tmp_path / "bug").exists()


def test_interrupted_run_resumes_to_identical_data(full_run, tmp_path, monkeypatch):
    out_full, manifest = full_run
    out = tmp_path / "demos"
    monkeypatch.setattr(synth, "_calls", 0)
    monkeypatch.setenv("PERACT_SYNTH_CRASH_AFTER", "7")  # a few episodes finish, then the "process dies"
    with pytest.raises(synth.SimulatedCrash):
        generate_demos(cfg(), out, recorder=REC, progress=False)
    monkeypatch.delenv("PERACT_SYNTH_CRASH_AFTER")
    assert not out.exists()
    done = list((partial_path(out) / "episodes").glob("*/*.zarr"))
    assert 0 < len(done) < 8
    with pytest.raises(ArtifactError, match="--resume"):
        generate_demos(cfg(), out, recorder=REC, progress=False)
    with pytest.raises(ArtifactError, match="different configuration"):
        generate_demos(cfg(seed=4), out, recorder=REC, progress=False, resume=True)
    m = generate_demos(cfg(), out, recorder=REC, progress=False, resume=True)
    assert m["content_id"] == manifest["content_id"] and m["summary"] == manifest["summary"]
    assert not partial_path(out).exists()
    assert_same_data(out_full, out)
    # --resume on a finished artifact with the same config is a no-op
    assert generate_demos(cfg(), out, recorder=REC, progress=False, resume=True) == m


def test_existing_out_and_overwrite(full_run, tmp_path):
    out = tmp_path / "o"
    generate_demos(cfg(episodes=1, tasks=("synth_reach",)), out, recorder=REC, progress=False)
    with pytest.raises(ArtifactError, match="already exists"):
        generate_demos(cfg(episodes=1, tasks=("synth_reach",)), out, recorder=REC, progress=False)
    m = generate_demos(cfg(episodes=2, tasks=("synth_reach",)), out, recorder=REC, progress=False, overwrite=True)
    assert DemoReader(out).num_episodes == 2 and read_manifest(out) == m


def test_config_validation():
    with pytest.raises(ArtifactError, match="--episodes must be >= 1"):
        cfg(episodes=0).validated()
    with pytest.raises(ArtifactError, match="unknown task"):
        cfg(tasks=("nope",)).validated(synth.TASKS)
    with pytest.raises(ArtifactError, match="twice"):
        cfg(tasks=("synth_reach", "synth_reach")).validated()
    with pytest.raises(ArtifactError, match="--shard 2/2"):
        cfg(shard=(2, 2)).validated()
    assert parse_shard("1/4") == (1, 4)
    for bad in ("3/2", "x/y", "1", "-1/2", "0/0"):
        with pytest.raises(ArtifactError, match="--shard"):
            parse_shard(bad)
    assert cfg().validated().jobs()[:2] == [("synth_reach", 0), ("synth_reach", 1)]


# --- balanced variations -------------------------------------------------------------------------------

def test_balanced_variation_deals_every_variation_once_per_round():
    for v, n in ((4, 10), (3, 9), (50, 10)):
        got = [balanced_variation(v, 0, "open_drawer", i) for i in range(n)]
        for start in range(0, n, v):
            rnd = got[start:start + v]
            assert len(set(rnd)) == len(rnd) and all(0 <= x < v for x in rnd)   # no repeats within a round
        if n >= v:
            assert set(got) == set(range(v))
    rounds = [[balanced_variation(4, s, t, i) for i in range(8)] for s in (0, 1) for t in ("a", "b")]
    assert len({tuple(r) for r in rounds}) > 1                               # shuffled per seed and task
    assert rounds[0] == [balanced_variation(4, 0, "a", i) for i in range(8)]  # a function of its inputs


@pytest.mark.slow  # four generate runs and a merge: > 10 s on 2 cores
def test_generate_balanced_variations_with_retries_and_shards(tmp_path):
    seeded = generate_demos(cfg(episodes=6), tmp_path / "seeded", recorder=REC, progress=False)
    m = generate_demos(cfg(episodes=6, variations="balanced"), tmp_path / "bal", recorder=REC, progress=False)
    assert m["config"]["variations"] == "balanced" and m["content_id"] != seeded["content_id"]
    r = DemoReader(tmp_path / "bal")
    for task in TASKS:
        eps = [i for i in range(r.num_episodes) if r.episode(i).task == task]
        variations = [r.episode(i).variation for i in eps]
        assert sorted(variations) == [0, 0, 1, 1, 2, 2]
        assert variations == [balanced_variation(synth.NUM_VARIATIONS, 3, task, k) for k in range(6)]
    # some first attempts fail (the synthetic recorder's seed rules): their retries kept the variation
    assert m["summary"]["failures"] > 0
    for k in (0, 1):
        generate_demos(cfg(episodes=6, variations="balanced", shard=(k, 2)), tmp_path / f"s{k}", recorder=REC,
                       progress=False)
    merge_demos([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged", progress=False)
    assert_same_data(tmp_path / "merged", tmp_path / "bal")


def test_balanced_variations_need_variation_counts(tmp_path, monkeypatch):
    monkeypatch.delattr(synth.record_demo, "num_variations")
    with pytest.raises(ArtifactError, match="no variation count for synth_reach"):
        generate_demos(cfg(variations="balanced"), tmp_path / "x", recorder=REC, progress=False)
    assert not (tmp_path / "x").exists() and not partial_path(tmp_path / "x").exists()
    with pytest.raises(ArtifactError, match="--variations must be one of"):
        cfg(variations="uniform").validated()


# --- the real simulator ------------------------------------------------------------------------------

@pytest.mark.slow  # 2 spawn workers running PyBullet
def test_real_recorder_generate_with_workers(tmp_path):
    """generate with the real PyBullet recorder and 2 spawn workers: every stored episode is the
    one a direct record_demo call of its seed makes, bit for bit, and passed its success check."""
    from peract_data.episodes import record_demo

    tasks = ("slide_block_to_color_target", "push_buttons")
    m = generate_demos(GenerateConfig(tasks=tasks, episodes=1, split="train", image_size=SIZE, workers=2),
                       tmp_path / "real", progress=False)
    r = DemoReader(tmp_path / "real")
    assert m["summary"]["episodes"] == 2 and m["config"]["recorder"] == "peract_data.sim.recorder:record_demo"
    assert m["config"]["sim"]["grasp_assist"] is False
    for i in range(r.num_episodes):
        ep = r.episode(i)
        assert ep.task == tasks[i] and ep.success
        ref = record_demo(ep.task, ep.seed, SIZE)
        assert ep.goal == ref.goal and ep.variation == ref.variation
        for k, v in ref.frames.items():
            assert ep.frames[k].tobytes() == np.asarray(v, ep.frames[k].dtype).tobytes(), k


def test_real_recorder_takes_a_variation():
    """An explicit variation replaces the seed's and only it: same scene draw, the other goal."""
    from peract_data.episodes import record_demo, variation_for_seed
    from peract_data.tasks import TASKS

    task = "slide_block_to_color_target"
    seeded = variation_for_seed(TASKS[task], 5)[0]
    other = (seeded + 1) % TASKS[task].num_variations
    a = record_demo(task, 5, SIZE, render=False)
    b = record_demo(task, 5, SIZE, render=False, variation=other)
    assert a.variation == seeded and b.variation == other and b.goal == TASKS[task]().goal(other)
    assert b.success
    np.testing.assert_array_equal(a.frames["gripper_pose"][0], b.frames["gripper_pose"][0])
    with pytest.raises(ValueError, match="out of range"):
        record_demo(task, 5, SIZE, render=False, variation=4)
