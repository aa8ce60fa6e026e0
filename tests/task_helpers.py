"""What the task tests share: a task's scene built as the recorder builds it (reset, then the
settle steps), and bodies put somewhere by hand."""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import numpy as np
import pybullet as p

from peract_data.sim.world import World
from peract_data.tasks.base import Task


def make_scene(task_cls: type[Task], variation: int, seed: int) -> tuple[Task, World]:
    """A ``task_cls`` reset to ``variation`` from ``seed`` on a fresh world, settled; the caller closes the world."""
    task = task_cls()
    world = World()
    task.reset(world, variation, np.random.default_rng(seed))
    world.step(task.settle_steps)
    return task, world


@contextmanager
def task_scene(task_cls: type[Task], variation: int, seed: int) -> Iterator[tuple[Task, World]]:
    """``make_scene`` whose world is closed when the block ends."""
    task, world = make_scene(task_cls, variation, seed)
    try:
        yield task, world
    finally:
        world.close()


def teleport(world: World, name: str, pos, quat=(0.0, 0.0, 0.0, 1.0), settle: int = 0) -> None:
    """Put body ``name`` at ``pos`` with orientation ``quat``, at rest, then step ``settle`` times."""
    body = world.bodies[name].body_id
    p.resetBasePositionAndOrientation(body, list(pos), list(quat), physicsClientId=world.client)
    p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=world.client)
    world.step(settle)
