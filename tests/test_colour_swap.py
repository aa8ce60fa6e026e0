"""Colour swaps (``peract_data.sim.colour_swap``, ``peract frames --colour-swaps``): a permutation of a
task's palette repaints its bodies and renames the goal's colours; replayed, the demo moves as the
stored one did, and only the task's bodies change colour in its images."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from peract_data.sim.colour_swap import colour_permutation, repaint_scene, swap_goal_colours
from peract_data.errors import ArtifactError
from peract_data.tasks import TASKS
from peract_data.tasks.base import COLORS
from peract_data.tasks.push_buttons import PushButtons
from stages.frames import FramesConfig, extract_frames

from task_helpers import task_scene


def test_goal_colours_are_renamed_all_at_once_and_whole_words_only():
    perm = {"red": "blue", "blue": "red", "rose": "rose"}
    assert swap_goal_colours("push the red button, then the blue button", perm) == \
        "push the blue button, then the red button"
    assert swap_goal_colours("stack 2 rose blocks near the reddish one", perm) == "stack 2 rose blocks near the reddish one"


def test_a_permutation_renames_a_colour_the_goal_names_and_is_refused_for_a_goal_without_one():
    for seed in range(20):
        perm = colour_permutation(COLORS, "close the red jar", np.random.default_rng(seed))
        assert sorted(perm.values()) == sorted(COLORS) and perm["red"] != "red"
    with pytest.raises(ValueError, match="names none of the colours"):
        colour_permutation(COLORS, "open the top drawer", np.random.default_rng(0))


def test_tasks_that_name_colours_declare_their_palette():
    named = {n for n, t in TASKS.items() if t.goal_colours is not None}
    assert named == {"close_jar", "insert_onto_square_peg", "light_bulb_in", "push_buttons", "reach_and_drag",
                     "slide_block_to_color_target", "stack_blocks", "stack_cups"}
    for name in named:
        t = TASKS[name]()
        palette = t.goal_colours
        assert all(any(c in t.goal(v).split() for c in palette) for v in range(t.num_variations)), name


def test_repainting_a_scene_changes_the_caps_of_the_buttons_and_nothing_else():
    with task_scene(PushButtons, 0, 3) as (task, world):
        before = {n: p.getVisualShapeData(b.body_id, physicsClientId=world.client) for n, b in world.bodies.items()}
        caps = sorted(task.button_names)
        perm = {c: c for c in COLORS}
        perm[caps[0]], perm[caps[1]] = caps[1], caps[0]
        assert repaint_scene(world, COLORS, perm) == 2
        for name, body in world.bodies.items():
            after = p.getVisualShapeData(body.body_id, physicsClientId=world.client)
            for old, new in zip(before[name], after):
                colour = next((c for c, v in COLORS.items() if np.allclose(v, old[7], atol=1e-4)), None)
                want = COLORS[perm[colour]] if colour and name.startswith("button") else old[7]
                np.testing.assert_allclose(new[7], want, atol=1e-4, err_msg=name)


def test_frames_with_colour_swaps_add_replays_with_the_same_actions_and_other_colours(small_demos, small_keyframes,
                                                                                       tmp_path):
    """Each swapped sample repeats its demo's sample (proprio, targets, depth, masks, the pixels of
    the table and the robot) under a goal that names another colour of the task's palette, with the
    task's bodies repainted; without the option the config has no ``colour_swaps`` key."""
    from peract_data.frames import FrameSamples
    from peract_data.scene import ROBOT_BODY
    from peract_data.tasks.slide_block_to_color_target import TARGET_COLORS

    plain_dir, swap_dir = tmp_path / "plain", tmp_path / "swap"
    extract_frames(small_demos, small_keyframes, plain_dir, FramesConfig(language_encoder="hash", masks=True))
    m = extract_frames(small_demos, small_keyframes, swap_dir,
                       FramesConfig(language_encoder="hash", masks=True, colour_swaps=2))
    plain, swapped = FrameSamples(plain_dir), FrameSamples(swap_dir)
    assert "colour_swaps" not in plain.manifest["config"] and m["config"]["colour_swaps"] == 2
    n = len(plain)
    assert len(swapped) == 3 * n and m["summary"]["colour_swapped_episodes"] == 2
    b0, b = plain.batch(np.arange(n)), swapped.batch(np.arange(len(swapped)))
    c0, c1 = plain.columns, swapped.columns
    goals0, goals1 = plain.attrs["goals"], swapped.attrs["goals"]
    repainted = 0
    for e in np.unique(c0["episode"]).tolist():
        rows0, rows1 = np.flatnonzero(c0["episode"] == e), np.flatnonzero(c1["episode"] == e)
        assert len(rows1) == 3 * len(rows0)
        for t, i in enumerate(rows1.tolist()):
            j = int(rows0[t % len(rows0)])
            original = t < len(rows0)
            for k in ("proprio", "target_pose", "rotation", "gripper_open", "ignore_collisions", "task", "variation"):
                assert np.array_equal(np.asarray(b[k][i]), np.asarray(b0[k][j])), k
            goal, goal0 = goals1[c1["lang_index"][i]], goals0[c0["lang_index"][j]]
            assert (goal == goal0) == original and any(w in TARGET_COLORS for w in goal.split())
            for c in swapped.cameras:
                assert np.array_equal(b[f"{c}_depth"][i], b0[f"{c}_depth"][j])
                assert np.array_equal(b[f"{c}_mask"][i], b0[f"{c}_mask"][j])
                scenery = b0[f"{c}_mask"][j] <= ROBOT_BODY
                assert np.array_equal(b[f"{c}_rgb"][i][scenery], b0[f"{c}_rgb"][j][scenery])
                differs = bool(np.any(b[f"{c}_rgb"][i] != b0[f"{c}_rgb"][j]))
                assert not (original and differs)
                repainted += int(differs)
    assert repainted > 0


def test_colour_swaps_are_refused_for_demos_of_another_recorder_before_anything_is_written(small_demos,
                                                                                             small_keyframes):
    from peract_data.demo_store import DemoReader
    from stages.frames import _colour_swap_plan

    reader = DemoReader(small_demos)
    with pytest.raises(ArtifactError, match=r"--colour-swaps replays the oracle.*drop --colour-swaps"):
        _colour_swap_plan(reader, {"config": {"recorder": "synthetic_recorder:record_demo"}}, [0, 1], 1)
    assert _colour_swap_plan(reader, {"config": {}}, [0, 1], 0) == {}
    with pytest.raises(ArtifactError, match="--colour-swaps must be >= 0"):
        FramesConfig(colour_swaps=-1).validated()


def test_a_recording_that_renders_some_frames_has_their_images_and_zeros_elsewhere():
    from peract_data.episodes import record_demo

    full = record_demo("slide_block_to_color_target", 1, 32)
    shown = [0, 3, full.num_frames - 1]
    some = record_demo("slide_block_to_color_target", 1, 32, render_only=shown)
    assert set(some.frames) == set(full.frames)
    for name, arr in full.frames.items():
        assert some.frames[name].shape == arr.shape, name
        if name.startswith(("front_", "left_shoulder_", "right_shoulder_", "wrist_")):
            assert np.array_equal(some.frames[name][shown], arr[shown]), name
            hidden = np.setdiff1d(np.arange(full.num_frames), shown)
            assert not np.any(some.frames[name][hidden]), name
        else:
            assert np.array_equal(some.frames[name], arr), name
