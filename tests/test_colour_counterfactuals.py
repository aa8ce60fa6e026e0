"""The first action's colour counterfactuals (``peract_data.episodes.colour_counterfactuals``) and
the frames stage's ``colour_counterfactuals`` samples, on real scenes and demos."""
from __future__ import annotations

import numpy as np
import pytest

from peract_data.episodes import colour_counterfactuals, record_demo, seeded_episode
from peract_data.frames import FrameSamples
from peract_data.sim.world import SimConfig
from peract_data.tasks.push_buttons import NUM_BUTTONS, sequence
from stages.frames import COUNTERFACTUAL_KIND, FramesConfig, _moved, extract_frames
from stages.generate import GenerateConfig, generate_demos
from stages.keyframe import extract_keyframes


@pytest.mark.parametrize("task, seed, variation, body", [
    ("push_buttons", 11, 4, lambda colour: f"button_{colour}"),
    ("stack_blocks", 5, 3, None),
    ("light_bulb_in", 7, 9, lambda colour: f"{colour}_holder_bulb"),
])
def test_the_counterfactual_target_is_the_oracles_for_the_other_colour(task, seed, variation, body):
    demo = record_demo(task, seed, render=False, variation=variation)
    cfs = colour_counterfactuals(task, seed, variation)
    assert cfs
    with seeded_episode(task, seed, SimConfig(), variation) as (t, _, world, _):
        scene = {n: world.body_pose(n)[0] for n in world.bodies}
    for goal, first, other in cfs:
        assert np.array_equal(first.position, demo.waypoints[0].position)      # the demo's own first target
        moved = _moved(np.concatenate([first.position, first.quaternion]), first, other)
        assert np.allclose(moved[:3], other.position) and abs(abs(moved[3:] @ other.quaternion) - 1) < 1e-9
        assert goal != demo.goal and goal.split()[:1] == demo.goal.split()[:1]
        colour = next(w for w in goal.replace(",", " ").split() if w not in demo.goal.split())
        if body is not None:
            assert np.allclose(other.position[:2], scene[body(colour)][:2], atol=1e-3)
        else:   # a block of the other colour, the one the oracle would take first
            assert min(np.linalg.norm(other.position[:2] - scene[n][:2]) for n in scene if n.startswith(colour)) < 1e-3
    assert colour_counterfactuals("open_drawer", 1, 0) == []


def test_frames_add_a_counterfactual_first_sample_per_other_colour(tmp_path):
    demos, kf = tmp_path / "demos", tmp_path / "kf"
    generate_demos(GenerateConfig(tasks=("push_buttons",), episodes=2, split="train", variations="balanced",
                                  image_size=32),
                   demos, progress=False)
    extract_keyframes(demos, kf)
    plain = extract_frames(demos, kf, tmp_path / "plain", FramesConfig(language_encoder="hash"))
    m = extract_frames(demos, kf, tmp_path / "cf", FramesConfig(language_encoder="hash", colour_counterfactuals=True))
    assert "colour_counterfactuals" not in plain["config"] and m["content_id"] != plain["content_id"]
    samples = FrameSamples(tmp_path / "cf")
    cols, goals = samples.columns, samples.attrs["goals"]
    # a goal of n of the 3 buttons leaves 3 - n others to name
    variations = dict(zip(cols["episode"].tolist(), cols["variation"].tolist()))
    others = sum(NUM_BUTTONS - len(sequence(v)) for v in variations.values())
    assert m["summary"]["colour_counterfactuals"] == others == m["summary"]["samples"] - plain["summary"]["samples"]
    assert others > 0
    for r in np.flatnonzero(cols["kind"] == COUNTERFACTUAL_KIND):
        e = cols["episode"][r]
        orig = np.flatnonzero((cols["episode"] == e) & (cols["kind"] == 0) & (cols["frame"] == 0))[0]
        assert cols["frame_row"][r] == cols["frame_row"][orig] and cols["keyframe_step"][r] == 0
        assert goals[cols["lang_index"][r]] != goals[cols["lang_index"][orig]]
        assert cols["target_pose"][r][2] == pytest.approx(cols["target_pose"][orig][2])   # above another button
        assert np.linalg.norm(cols["target_pose"][r][:2] - cols["target_pose"][orig][:2]) > 0.1
