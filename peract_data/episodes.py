"""An episode of a registered task in the simulator, started from its seed: the start that demos,
evaluation and replays share (:func:`seeded_episode`), and the oracle demo recorder
(:func:`record_demo`, the ``generate`` stage's default). It sits above both the simulator and the
tasks built on it, so that ``peract_data.sim`` never imports the task registry."""
from __future__ import annotations

from collections.abc import Collection, Mapping
from contextlib import contextmanager

import numpy as np

from peract_data.demos import CAMERA_NAMES, EpisodeRecord, Waypoint
from peract_data.errors import DemoFailure
from peract_data.sim.cameras import CameraRig
from peract_data.sim.colour_swap import repaint_scene, swap_goal_colours
from peract_data.sim.executor import MotionExecutor
from peract_data.sim.recorder import FrameRecorder
from peract_data.sim.world import SimConfig, World
from peract_data.tasks import TASKS


def make_task(name: str):
    """A new instance of the registered task ``name``; ValueError naming the valid tasks otherwise."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(sorted(TASKS))}")
    return TASKS[name]()


def variation_for_seed(task_cls, seed: int) -> tuple[int, np.random.Generator]:
    """The episode's variation and scene RNG both come from its seed alone."""
    rng = np.random.default_rng(seed)
    return int(rng.integers(task_cls.num_variations)), rng


def record_demo(task: str, seed: int, image_size: int = 128, sim_config: SimConfig | None = None,
                max_waypoints: int = 64, render: bool = True, variation: int | None = None,
                colours: Mapping[str, str] | None = None, render_only: Collection[int] | None = None) -> EpisodeRecord:
    """One oracle demo of ``task`` from ``seed``; ``variation`` None takes the seed's
    (:func:`variation_for_seed`), an int overrides it (the scene still comes from the seed).
    ``colours`` (a permutation of the task's ``goal_colours``) repaints the scene and renames the
    goal's colours after the reset (``peract_data.sim.colour_swap``): the same motions, other colours.
    ``render_only`` (frame indices) renders the cameras at those frames only, the rest left zero.
    Raises DemoFailure when a motion fails or the task's success check does not pass (the caller
    retries with the next seed and counts it).

    ``render=False`` records the low-dimensional state only (no camera arrays): for measuring the
    oracle and the keyframe heuristic quickly."""
    cfg = sim_config or SimConfig(image_size=image_size)
    if cfg.image_size != image_size:
        raise ValueError("image_size disagrees with sim_config.image_size")
    with seeded_episode(task, seed, cfg, variation) as (t, variation, world, executor):
        goal = t.goal(variation)
        if colours is not None:
            if t.goal_colours is None:
                raise ValueError(f"{task}: its goal names no colours (Task.goal_colours is None); drop the colour swap")
            repaint_scene(world, t.goal_colours, colours)
            goal = swap_goal_colours(goal, colours)
        world.step_count = 0
        cameras = CameraRig(world.client, image_size=image_size) if render else None
        assert cameras is None or cameras.names == CAMERA_NAMES
        recorder = FrameRecorder(world, executor, cameras, render_only)
        recorder.capture()
        world.step_hooks.append(recorder)
        waypoints: list[Waypoint] = []
        for wp in t.oracle(world):
            waypoints.append(wp)
            if len(waypoints) > max_waypoints:
                raise DemoFailure(f"{task}: oracle yielded more than {max_waypoints} waypoints", "oracle")
            executor.execute(wp)
        # No extra frames here: the executor's dwell (or the gripper's motion) after the last
        # waypoint already recorded the final state, and another stop frame would add a keyframe.
        success = bool(t.success(world))
        if not success:
            raise DemoFailure(f"{task} seed {seed}: success check failed", "task_failed")
        return EpisodeRecord(task=task, variation=variation, goal=goal, seed=seed,
                             success=success, waypoints=waypoints, frames=recorder.arrays())


@contextmanager
def seeded_episode(task: str, seed: int, sim_config: SimConfig, variation: int | None = None):
    """The start that a demo, an evaluation episode and a replay of the same seed share: the task,
    the seed's variation (``variation`` overrides it; the scene still comes from the seed), the
    scene reset and settled in a new world, and a motion executor seeded alike. Yields
    ``(task, variation, world, executor)`` and closes the world on the way out."""
    t = make_task(task)
    seeded, rng = variation_for_seed(type(t), seed)
    variation = seeded if variation is None else variation
    t.check_variation(variation)
    world = World(sim_config)
    try:
        t.reset(world, variation, rng)
        world.step(t.settle_steps)
        yield t, variation, world, MotionExecutor(world, seed=seed)
    finally:
        world.close()
