"""The whole chain from a preset (``stages/presets/<name>.json``):

    generate (train demos) -> keyframe -> voxelize -> train -> eval val (every checkpoint, best)
      -> eval test (best) -> eval test without language (the ablation, same seeds)

Every stage writes under ``out/`` and is skipped when its output is already there for the same
inputs and settings, so rerunning after an interruption resumes: generate and train resume
mid-way, validation skips checkpoints already evaluated, and the other stages leave a marker
``out/.done/<stage>.json`` holding the content key of what they made.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from peract_data.errors import ArtifactError
from peract_data.storage import canonical_json, read_manifest, write_json_atomic

PRESET_DIR = Path(__file__).parent / "presets"


@dataclass(frozen=True)
class PipelinePreset:
    """A pipeline preset. Every field is documented; the JSON files set them."""

    tasks: tuple[str, ...]
    """Task names of the suite."""
    train_episodes: int = 10
    """Successful train demos per task."""
    train_variations: str = "seeded"
    """``GenerateConfig.variations`` of the train demos: "seeded" (the paper's random draw) or
    "balanced" (every variation, dealt out evenly). Evaluation episodes always draw theirs from the
    seed."""
    seed: int = 0
    """Base seed inside each split's range."""
    workers: int = 2
    """Worker processes for generation and evaluation."""
    image_size: int = 128
    """Camera image side, pixels."""
    augment_min_gap: int = 0
    """Demo augmentation skips frames this close to their target keyframe
    (``KeyframeStageConfig.augment_min_gap``; 0 = the paper)."""
    model_preset: str = "cpu"
    """``peract_model.presets`` name; its voxel size sets the voxelize stage's."""
    language_encoder: str = "minilm"
    """Goal encoder (``peract_data.language.get_encoder``)."""
    iterations: int = 1500
    batch_size: int = 4
    lr: float = 5e-4
    """LAMB learning rate (the paper's code: 5e-4 at batch 16)."""
    lr_schedule: str = "constant"
    """``TrainConfig.lr_schedule``: "constant" (the paper's code), "cosine" or "wsd" (constant, then
    linear to 0 over the last quarter)."""
    checkpoint_every: int = 500
    augment_translation: float = 0.125
    """Training augmentation: +- metres per axis (paper 0.125)."""
    augment_yaw_degrees: float = 45.0
    """Training augmentation: +- degrees of yaw (paper 45)."""
    trans_label_sigma: float = 0.0
    """``TrainConfig.trans_label_sigma``: Gaussian translation target, std in voxels (0 = one-hot)."""
    subvoxel_targets: bool = False
    """``TrainConfig.subvoxel_targets``: translation Gaussian centred on the continuous target, and the
    agent acting at a position within the argmax voxel read from the heat map."""
    rot_label_sigma: float = 0.0
    """``TrainConfig.rot_label_sigma``: circular Gaussian rotation target, std in bins (0 = one-hot)."""
    bf16: bool | None = None
    """bfloat16 autocast in training (CPU); ``None`` = where the CPU has native bfloat16
    (``stages.train.cpu_has_native_bf16``): 2x faster there, 2x slower elsewhere."""
    val_episodes: int = 5
    """Validation episodes per task for each checkpoint."""
    test_episodes: int = 10
    """Test episodes per task for the best checkpoint (and for the w/o-language ablation)."""
    max_steps: int = 25
    """Actions per evaluation episode."""
    description: str = ""


def train_config_of(preset: PipelinePreset) -> "TrainConfig":
    """The train stage's config for ``preset`` (validated)."""
    from stages.train import TrainConfig, cpu_has_native_bf16

    return TrainConfig(preset=preset.model_preset, iterations=preset.iterations, batch_size=preset.batch_size,
                       lr=preset.lr, lr_schedule=preset.lr_schedule, checkpoint_every=preset.checkpoint_every,
                       seed=preset.seed, augment_translation=preset.augment_translation,
                       augment_yaw_degrees=preset.augment_yaw_degrees,
                       trans_label_sigma=preset.trans_label_sigma, rot_label_sigma=preset.rot_label_sigma,
                       subvoxel_targets=preset.subvoxel_targets,
                       bf16=cpu_has_native_bf16() if preset.bf16 is None else preset.bf16).validated()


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


def _key(*parts) -> str:
    return hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()[:16]


def _done(out: Path, stage: str, key: str) -> bool:
    marker = out / ".done" / f"{stage}.json"
    return marker.exists() and json.loads(marker.read_text()).get("key") == key


def _mark(out: Path, stage: str, key: str) -> None:
    (out / ".done").mkdir(exist_ok=True)
    write_json_atomic(out / ".done" / f"{stage}.json", {"key": key})


def run_pipeline(preset: PipelinePreset, out: str | os.PathLike, *, progress: bool = True) -> dict:
    """Run every stage of ``preset`` into ``out``; returns {"timings": {stage: s}, "test": results,
    "test_no_language": results}."""
    from peract_model.presets import get_preset
    from peract_data.parallel import SpawnPool
    from stages.evaluate import EvalConfig, evaluate_test_split, validate_run
    from stages.generate import GenerateConfig, generate_demos
    from stages.keyframe import KeyframeStageConfig, extract_keyframes
    from stages.train import train
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    demos, kf, vox, run = out / "demos_train", out / "keyframes", out / "voxels", out / "run"

    def timed(stage, fn):
        start = time.perf_counter()
        fn()
        timings[stage] = round(time.perf_counter() - start, 1)

    timed("generate", lambda: generate_demos(
        GenerateConfig(tasks=preset.tasks, episodes=preset.train_episodes, split="train", seed=preset.seed,
                       workers=preset.workers, image_size=preset.image_size, variations=preset.train_variations),
        demos, resume=True, progress=progress))
    demos_id = read_manifest(demos)["content_id"]

    kf_config = KeyframeStageConfig(augment_min_gap=preset.augment_min_gap)
    kf_key = _key(asdict(kf_config), demos_id)

    def keyframe():
        if not _done(out, "keyframe", kf_key):
            extract_keyframes(demos, kf, kf_config, overwrite=True)
            _mark(out, "keyframe", kf_key)
    timed("keyframe", keyframe)

    model = get_preset(preset.model_preset)
    vox_config = VoxelizeConfig(voxel_size=model.voxel_size, patch_size=model.patch_size,
                                language_encoder=preset.language_encoder, workers=preset.workers)
    vox_key = _key(asdict(vox_config), demos_id, read_manifest(kf)["content_id"])

    def voxelize():
        if not _done(out, "voxelize", vox_key):
            voxelize_demos(demos, kf, vox, vox_config, overwrite=True, progress=progress)
            _mark(out, "voxelize", vox_key)
    timed("voxelize", voxelize)

    train_config = train_config_of(preset)
    train_key = _key(asdict(train_config), read_manifest(vox)["content_id"])

    def training():
        if _done(out, "train", train_key):
            return
        resumable = (run / "checkpoints" / "last").exists() and (run / ".pipeline_key").exists() \
            and (run / ".pipeline_key").read_text() == train_key
        if not resumable:
            run.mkdir(parents=True, exist_ok=True)
            (run / ".pipeline_key").write_text(train_key)
        train(vox, run, train_config, resume=resumable, overwrite=not resumable, progress=progress)
        _mark(out, "train", train_key)
    timed("train", training)

    common = dict(max_steps=preset.max_steps, seed=preset.seed, workers=preset.workers)
    results = {}
    # One set of evaluation workers for validation and both test runs: each worker imports torch
    # (~4 s here) once instead of once per checkpoint and per test run.
    with SpawnPool(preset.workers) as pool:
        timed("eval_val", lambda: validate_run(run, EvalConfig(split="val", episodes=preset.val_episodes, **common),
                                               progress=progress, pool=pool))
        for stage, no_lang in (("eval_test", False), ("eval_test_no_language", True)):
            config = EvalConfig(split="test", episodes=preset.test_episodes, no_language=no_lang, **common)
            folder = run / "eval" / ("test-nolang" if no_lang else "test")
            best = os.path.realpath(run / "best")
            key = _key(config.identity(), best, train_key)

            def test(config=config, folder=folder, key=key, stage=stage, no_lang=no_lang):
                if not _done(out, stage, key):
                    evaluate_test_split(run / "best", config, folder, progress=progress, pool=pool,
                                        name="PerAct w/o Lang" if no_lang else "PerAct (peract)")
                    _mark(out, stage, key)
                results[stage] = json.loads((folder / "results.json").read_text())
            timed(stage, test)
    return {"timings": timings, "test": results["eval_test"], "test_no_language": results["eval_test_no_language"]}
