"""A synthetic demo recorder for tests: same contract as ``peract_data.episodes.record_demo``
(``record_demo(task, seed, image_size) -> EpisodeRecord``), deterministic from the seed, no physics.

* ``synth_reach``, ``synth_push``: episodes of 3-9 frames; some seeds fail in the two documented
  ways (``success=False`` for ``seed % 5 == 3``, ``DemoFailure`` for ``seed % 7 == 4``).
* ``synth_never``: every attempt fails (tests the "too many failures" error).
* ``synth_buggy``: raises ValueError (a recorder bug, not a retryable failure).

Env hooks (read on every call, so they reach spawned worker processes):
``PERACT_SYNTH_DELAY`` seconds to sleep per call (to make a run slow enough to kill midway);
``PERACT_SYNTH_CRASH_AFTER`` = n: the (n+1)-th call in a process raises ``SimulatedCrash`` (a
BaseException, like a kill: nothing catches it).
"""
from __future__ import annotations

import os
import time

import numpy as np

from peract_data.demos import CAMERA_NAMES, FRAME_ARRAYS, EpisodeRecord, Waypoint, camera_arrays
from peract_data.errors import DemoFailure

TASKS = ("synth_reach", "synth_push", "synth_never", "synth_buggy")
NUM_VARIATIONS = 3
_calls = 0


class SimulatedCrash(BaseException):
    """Stands in for the process dying mid-run."""


def _array(rng: np.random.Generator, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return rng.standard_normal(shape).astype(dt)
    if dt == np.uint8:
        return rng.integers(0, 256, size=shape, dtype=np.uint8)
    return rng.integers(-5, 50, size=shape).astype(dt)


def record_demo(task: str, seed: int, image_size: int, variation: int | None = None) -> EpisodeRecord:
    delay = float(os.environ.get("PERACT_SYNTH_DELAY", "0") or 0)
    if delay:
        time.sleep(delay)
    global _calls
    _calls += 1
    crash_after = os.environ.get("PERACT_SYNTH_CRASH_AFTER")
    if crash_after and _calls > int(crash_after):
        raise SimulatedCrash(f"simulated crash after {crash_after} calls")
    if task not in TASKS:
        raise KeyError(task)
    if task == "synth_buggy":
        raise ValueError("synthetic recorder bug")
    if task == "synth_never":
        raise DemoFailure("synthetic: never succeeds", "task_failed")
    if seed % 7 == 4:
        raise DemoFailure(f"synthetic planning failure at seed {seed}", "plan_failed")
    rng = np.random.default_rng([seed, TASKS.index(task)])
    t = 3 + seed % 7
    frames: dict[str, np.ndarray] = {}
    for name, (dtype, shape) in FRAME_ARRAYS.items():
        frames[name] = _array(rng, dtype, (t,) + shape)
    frames["timestep"] = np.arange(t, dtype=np.int32) * 4
    frames["gripper_open"] = (rng.random(t) > 0.5).astype(np.uint8)
    for cam in CAMERA_NAMES:
        for name, (dtype, shape) in camera_arrays(image_size).items():
            frames[f"{cam}_{name}"] = _array(rng, dtype, (t,) + shape)
        # a constant (fill-value-like) block must still be stored as a chunk
        frames[f"{cam}_mask"][0] = 0
    n_wp = int(rng.integers(0, 4))
    waypoints = [Waypoint(rng.standard_normal(3), (q := rng.standard_normal(4)) / np.linalg.norm(q),
                          bool(rng.random() > 0.5), bool(rng.random() > 0.5)) for _ in range(n_wp)]
    seeded = int(rng.integers(0, NUM_VARIATIONS))
    variation = seeded if variation is None else int(variation)
    return EpisodeRecord(task=task, variation=variation, goal=f"{task.replace('_', ' ')} variation {variation}",
                         seed=seed, success=(seed % 5 != 3), waypoints=waypoints, frames=frames)


record_demo.tasks = TASKS  # the task names this recorder accepts (generate validates --tasks against it)
record_demo.num_variations = {t: NUM_VARIATIONS for t in TASKS}  # for --variations balanced
