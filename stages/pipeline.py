"""The whole chain from a preset: each stage writes its artifact under ``out/`` and is skipped when
that artifact already exists with the same content id, so an interrupted run resumes.

Stages so far: generate (train demos), keyframe. voxelize, train and eval join as they land.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from peract_data.errors import ArtifactError
from peract_data.storage import code_version, content_id, read_manifest

PRESET_DIR = Path(__file__).parent / "presets"


@dataclass(frozen=True)
class PipelinePreset:
    """A pipeline preset (``stages/presets/<name>.json``)."""

    tasks: tuple[str, ...]
    """Task names of the suite."""
    train_episodes: int = 10
    """Successful train demos per task."""
    seed: int = 0
    """Base seed inside each split's range."""
    workers: int = 2
    """Worker processes for generation."""
    image_size: int = 128
    """Camera image side, pixels."""
    description: str = ""


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def load_preset(name: str) -> PipelinePreset:
    path = PRESET_DIR / f"{name}.json"
    if not path.exists():
        raise ArtifactError(f"unknown preset {name!r}; available: {', '.join(preset_names())}")
    data = json.loads(path.read_text())
    known = {f.name for f in fields(PipelinePreset)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ArtifactError(f"preset {name!r} has unknown fields {unknown}; known: {sorted(known)}")
    data["tasks"] = tuple(data["tasks"])
    return PipelinePreset(**data)


def run_pipeline(preset: PipelinePreset, out: str | os.PathLike, *, progress: bool = True) -> dict:
    """Run every stage of ``preset`` into ``out``; returns {stage: seconds} (0 for skipped)."""
    from stages.generate import GenerateConfig, generate_demos

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    generate_demos(GenerateConfig(tasks=preset.tasks, episodes=preset.train_episodes, split="train",
                                  seed=preset.seed, workers=preset.workers, image_size=preset.image_size),
                   out / "demos_train", resume=True, progress=progress)
    timings["generate"] = time.perf_counter() - start

    from stages.keyframe import KeyframeStageConfig, extract_keyframes

    start = time.perf_counter()
    kf_config = KeyframeStageConfig()
    if not _is_current(out / "keyframes", asdict(kf_config), {"demos": read_manifest(out / "demos_train")["content_id"]}):
        extract_keyframes(out / "demos_train", out / "keyframes", kf_config, overwrite=True)
    timings["keyframe"] = time.perf_counter() - start
    return timings


def _is_current(path: Path, config: dict, inputs: dict) -> bool:
    """Whether ``path`` holds an artifact made from exactly this config, these inputs and this code."""
    if not (path / "manifest.json").exists():
        return False
    return read_manifest(path)["content_id"] == content_id(config, code_version(), inputs)
