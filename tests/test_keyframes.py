"""The keyframe heuristic on synthetic state sequences."""
import numpy as np

from peract_data.keyframes import KeyframeConfig, discover_keyframes


def _episode(segments):
    """segments: list of (frames, speed, gripper_open)."""
    vel, grip = [], []
    for n, speed, g in segments:
        vel += [np.full(7, speed)] * n
        grip += [g] * n
    return np.array(vel), np.array(grip)


def test_stops_gripper_changes_and_last_frame():
    vel, grip = _episode([(6, 1.0, 1), (1, 0.0, 1), (6, 1.0, 1), (3, 0.0, 0), (6, 1.0, 0), (1, 0.0, 0)])
    kf = discover_keyframes(vel, grip)
    # stop at 6, gripper change at 13 (its stopped frames are inside the refractory window),
    # last frame 22 (the final stop at 22 is the last frame itself).
    assert kf == [6, 13, 22]


def test_moving_arm_has_no_stop_keyframes():
    vel, grip = _episode([(30, 0.5, 1)])
    assert discover_keyframes(vel, grip) == [29]


def test_threshold_is_configurable():
    vel, grip = _episode([(6, 1.0, 1), (1, 0.15, 1), (6, 1.0, 1)])
    assert discover_keyframes(vel, grip) == [12]
    assert discover_keyframes(vel, grip, KeyframeConfig(velocity_threshold=0.2)) == [6, 12]


def test_adjacent_final_keyframes_merge():
    vel, grip = _episode([(6, 1.0, 1), (2, 0.0, 1)])
    assert discover_keyframes(vel, grip) == [7]


def test_one_long_stop_yields_one_keyframe_within_refractory():
    vel, grip = _episode([(6, 1.0, 1), (4, 0.0, 1), (6, 1.0, 1)])
    assert discover_keyframes(vel, grip) == [6, 15]
