"""The task protocol: one file per task under peract_data/tasks/, each a ``Task`` subclass.

A task builds its scene on a fresh ``World`` (``reset``), yields the oracle's waypoints one at a
time (``oracle``; a generator so that later waypoints can look at where objects really ended up),
and judges success with the paper's metric (``success``). All randomness comes from the
``numpy.random.Generator`` passed to ``reset``: the same (variation, seed) rebuilds the same scene.

The base class does what every task repeats: ``reset`` checks the variation, stores it in
``self.variation`` and calls ``build_scene``; ``goal`` fills the template's blanks from
``variation_words``. A task overrides ``goal`` or ``reset`` only where that is not all it needs.
"""
from __future__ import annotations

from typing import ClassVar, Iterator, Mapping, Sequence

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


def other_color(color: str, rng: np.random.Generator) -> str:
    """A distractor colour: one of the other 19, drawn from ``rng``."""
    others = [c for c in COLOR_NAMES if c != color]
    return others[int(rng.integers(len(others)))]


def other_colors(color: str, rng: np.random.Generator, count: int) -> list[str]:
    """``count`` distinct distractor colours among the other 19, drawn from ``rng``."""
    others = [c for c in COLOR_NAMES if c != color]
    return [others[int(i)] for i in rng.choice(len(others), size=count, replace=False)]


BLANK = "___"
"""What marks a blank in a template."""


def fill_template(template: str, words: str | Sequence[str]) -> str:
    """``template`` with its blanks filled by ``words`` in order (one word: a string)."""
    words = (words,) if isinstance(words, str) else tuple(words)
    parts = template.split(BLANK)
    if len(words) != len(parts) - 1:
        raise ValueError(f"template {template!r} has {len(parts) - 1} blanks, got {len(words)} words {words}")
    return "".join(part + word for part, word in zip(parts, words + ("",)))


class Task:
    """Base class of every task. Subclasses set the class attributes, build their scene
    (``build_scene``, or all of ``reset``) and implement ``oracle`` and ``success``."""

    name: ClassVar[str]
    """The paper's (RLBench's) task name, e.g. ``open_drawer``."""
    num_variations: ClassVar[int]
    """How many variations the task has (``len(variation_words)`` where those are given)."""
    template: ClassVar[str]
    """The language template from the paper's Table 1 (``___`` marks the blanks)."""
    variation_words: ClassVar[Sequence[str | tuple[str, ...]] | None] = None
    """What fills the template's blanks for each variation (``variation_words[v]``: a word, or a
    tuple of words for a template with several blanks); set, it gives ``goal``."""
    goal_colours: ClassVar[Mapping[str, tuple[float, float, float, float]] | None] = None
    """The palette (name -> RGBA) whose names the goal uses for bodies of those colours; set, a
    permutation of it applied to the bodies and to the goal is the same task (``peract_data.sim.colour_swap``)."""
    settle_steps: ClassVar[int] = 60
    """Physics steps after ``reset`` so that objects come to rest before the first frame."""
    paper_success_10_demos: ClassVar[float | None] = None
    """PerAct's success (%) on this task in the paper's Table 1 (multi-task, 10 demos a task, 25
    test episodes); None for a task the paper does not report."""
    paper_keyframes: ClassVar[float | None] = None
    """The average keyframes of the paper's demos of this task (its task table), for comparison."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        words = cls.__dict__.get("variation_words")
        if words is not None:
            if "num_variations" not in cls.__dict__:
                cls.num_variations = len(words)
            elif cls.num_variations != len(words):
                raise TypeError(f"{cls.__name__}: {cls.num_variations} variations but {len(words)} variation_words")

    def __init__(self) -> None:
        self.variation = 0

    def goal(self, variation: int) -> str:
        """The instruction for ``variation``, the paper's template filled in."""
        self.check_variation(variation)
        if self.variation_words is None:
            raise NotImplementedError(f"{self.name}: set variation_words or override goal()")
        return fill_template(self.template, self.variation_words[variation])

    def reset(self, world: World, variation: int, rng: np.random.Generator) -> None:
        """Build the scene for ``variation`` on a fresh world with poses drawn from ``rng``: check
        the variation, keep it in ``self.variation`` and call ``build_scene``."""
        self.check_variation(variation)
        self.variation = variation
        self.build_scene(world, rng)

    def build_scene(self, world: World, rng: np.random.Generator) -> None:
        """Build the scene for ``self.variation`` on a fresh world with poses drawn from ``rng``."""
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
