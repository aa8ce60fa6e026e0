"""tools/grounding.py: the colour of the first coloured body an episode's actions reach, on real scenes."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from grounding import coloured_bodies, first_reached, measure, named_colour  # noqa: E402

from peract_data.episodes import record_demo  # noqa: E402
from peract_data.tasks.push_buttons import sequence  # noqa: E402


def test_the_oracle_reaches_the_named_button_first_and_a_distractor_reads_as_another_colour():
    seed, variation = 11, 4
    goal_colour = sequence(variation)[0]
    bodies = coloured_bodies("push_buttons", seed, variation)
    assert len(bodies) == 3 and goal_colour in {c for c, _ in bodies.values()}
    assert named_colour("push the navy button, then the red button") == "navy"

    demo = record_demo("push_buttons", seed, render=False, variation=variation)
    assert named_colour(demo.goal) == goal_colour
    oracle = [wp.position for wp in demo.waypoints]
    assert first_reached(oracle, bodies, radius=0.05) == goal_colour

    other = next(xy for c, xy in bodies.values() if c != goal_colour)
    far = [np.array([0.9, 0.9, 0.3])]
    assert first_reached(far, bodies, radius=0.05) is None
    counts = measure([("push_buttons", seed, variation, demo.goal, oracle),
                      ("push_buttons", seed, variation, demo.goal, [[*other, 0.2], *oracle]),
                      ("push_buttons", seed, variation, demo.goal, far)], radius=0.05)["push_buttons"]
    assert (counts["episodes"], counts["named"], counts["other"], counts["none"]) == (3, 1, 1, 1)
    assert np.allclose(counts["chance"], 1 / 3)
