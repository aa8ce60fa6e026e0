"""Shared fixtures: small artifacts made once per test session with the real stages."""
import pytest


@pytest.fixture(scope="session")
def small_demos(tmp_path_factory):
    """Two real slide_block demos at 32 px, made by the generate stage."""
    from stages.generate import GenerateConfig, generate_demos

    out = tmp_path_factory.mktemp("artifacts") / "demos"
    generate_demos(GenerateConfig(tasks=("slide_block_to_color_target",), episodes=2, split="train",
                                  image_size=32), out, progress=False)
    return out


@pytest.fixture(scope="session")
def small_keyframes(small_demos, tmp_path_factory):
    """The keyframes artifact of ``small_demos`` (default keyframe settings)."""
    from stages.keyframe import extract_keyframes

    out = tmp_path_factory.mktemp("artifacts") / "keyframes"
    extract_keyframes(small_demos, out)
    return out
