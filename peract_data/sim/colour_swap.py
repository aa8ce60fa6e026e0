"""Colour swaps: a permutation of a task's colour palette applied to its scene and to its goal.

For a task whose goal names bodies by their colour (``Task.goal_colours``), repainting every body of
colour c in colour ``perm[c]`` and renaming c to ``perm[c]`` in the goal is the same task, solved by
the same actions: the physics never reads a colour. Replaying a demo so repainted gives new pairings
of colour words and pixels from the same 10 demos (``peract frames --colour-swaps``).
"""
from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np
import pybullet as p

from peract_data.sim.world import World

RGBA_TOLERANCE = 1e-4
"""How close (per channel) a visual shape's RGBA must be to a palette colour to count as it."""

__all__ = ["colour_permutation", "swap_goal_colours", "repaint_scene"]


def colour_permutation(palette: Mapping[str, tuple], goal: str, rng: np.random.Generator) -> dict[str, str]:
    """A random permutation of ``palette``'s names that renames at least one colour ``goal`` names."""
    names = list(palette)
    named = [c for c in names if re.search(rf"\b{re.escape(c)}\b", goal)]
    if not named:
        raise ValueError(f"the goal {goal!r} names none of the colours {', '.join(names)}")
    while True:
        perm = dict(zip(names, (names[i] for i in rng.permutation(len(names)))))
        if any(perm[c] != c for c in named):
            return perm


def swap_goal_colours(goal: str, perm: Mapping[str, str]) -> str:
    """``goal`` with every colour word ``c`` (a whole word) replaced by ``perm[c]``, all at once."""
    pattern = r"\b(" + "|".join(re.escape(c) for c in sorted(perm, key=len, reverse=True)) + r")\b"
    return re.sub(pattern, lambda m: perm[m.group(1)], goal)


def repaint_scene(world: World, palette: Mapping[str, tuple], perm: Mapping[str, str]) -> int:
    """Repaint every visual shape of the task's bodies (not the table or the robot) whose RGBA is a
    colour c of ``palette`` in ``palette[perm[c]]``; returns how many shapes changed colour."""
    colours = {name: np.asarray(rgba, np.float64) for name, rgba in palette.items()}
    changed = 0
    for name, info in world.bodies.items():
        if name in ("table", "robot"):
            continue
        shapes = p.getVisualShapeData(info.body_id, physicsClientId=world.client)
        per_link: dict[int, int] = {}
        for shape in shapes:
            link = int(shape[1])
            index = per_link.get(link, 0)
            per_link[link] = index + 1
            rgba = np.asarray(shape[7], np.float64)
            colour = next((c for c, v in colours.items() if np.abs(v - rgba).max() < RGBA_TOLERANCE), None)
            if colour is None or perm[colour] == colour:
                continue
            p.changeVisualShape(info.body_id, link, shapeIndex=index, rgbaColor=list(palette[perm[colour]]),
                                physicsClientId=world.client)
            changed += 1
    return changed
