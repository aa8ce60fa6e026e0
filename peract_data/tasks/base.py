"""The task protocol: one file per task under peract_data/tasks/, each a ``Task`` subclass.

A task builds its scene on a fresh ``World`` (``reset``), yields the oracle's waypoints one at a
time (``oracle``; a generator so that later waypoints can look at where objects really ended up),
and judges success with the paper's metric (``success``). All randomness comes from the
``numpy.random.Generator`` passed to ``reset``: the same (variation, seed) rebuilds the same scene.
"""
from __future__ import annotations

from typing import ClassVar, Iterator

import numpy as np

from peract_data.demos import Waypoint
from peract_data.sim.world import World

# The paper's 20 colour instances (Appendix A), RGBA in [0, 1].
COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (1.0, 0.0, 0.0, 1.0), "maroon": (0.5, 0.0, 0.0, 1.0), "lime": (0.0, 1.0, 0.0, 1.0),
    "green": (0.0, 0.5, 0.0, 1.0), "blue": (0.0, 0.0, 1.0, 1.0), "navy": (0.0, 0.0, 0.5, 1.0),
    "yellow": (1.0, 1.0, 0.0, 1.0), "cyan": (0.0, 1.0, 1.0, 1.0), "magenta": (1.0, 0.0, 1.0, 1.0),
    "silver": (0.75, 0.75, 0.75, 1.0), "gray": (0.5, 0.5, 0.5, 1.0), "orange": (1.0, 0.5, 0.0, 1.0),
    "olive": (0.5, 0.5, 0.0, 1.0), "purple": (0.5, 0.0, 0.5, 1.0), "teal": (0.0, 0.5, 0.5, 1.0),
    "azure": (0.0, 0.5, 1.0, 1.0), "violet": (0.5, 0.0, 1.0, 1.0), "rose": (1.0, 0.0, 0.5, 1.0),
    "black": (0.0, 0.0, 0.0, 1.0), "white": (1.0, 1.0, 1.0, 1.0),
}
COLOR_NAMES: tuple[str, ...] = tuple(COLORS)


class Task:
    """Base class of every task. Subclasses set the class attributes and implement the methods."""

    name: ClassVar[str]
    """The paper's (RLBench's) task name, e.g. ``open_drawer``."""
    num_variations: ClassVar[int]
    template: ClassVar[str]
    """The language template from the paper's Table 1 (``___`` marks the blanks)."""
    settle_steps: ClassVar[int] = 60
    """Physics steps after ``reset`` so that objects come to rest before the first frame."""

    def __init__(self) -> None:
        self.variation = 0

    def goal(self, variation: int) -> str:
        """The instruction for ``variation``, the paper's template filled in."""
        raise NotImplementedError

    def reset(self, world: World, variation: int, rng: np.random.Generator) -> None:
        """Build the scene for ``variation`` on a fresh world with poses drawn from ``rng``."""
        raise NotImplementedError

    def oracle(self, world: World) -> Iterator[Waypoint]:
        """The expert's waypoints, yielded one by one while they are executed."""
        raise NotImplementedError

    def success(self, world: World) -> bool:
        """The paper's success metric for this task, on the current state."""
        raise NotImplementedError

    @classmethod
    def check_variation(cls, variation: int) -> None:
        if not 0 <= variation < cls.num_variations:
            raise ValueError(f"{cls.name}: variation {variation} out of range 0..{cls.num_variations - 1}")
