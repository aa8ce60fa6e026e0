"""Recipes: the settings of a whole run (data, model, training, evaluation) as data.

A recipe is a JSON file here (``default``, ``suite``, ``paper``, ``smoke``) or anywhere (a path),
nested by stage; each section holds overrides of that stage's config dataclass, which declares every
setting once with its default and doc; ``base`` names a recipe whose fields this one starts from
(section by section)::

    {"description": "...", "base": "default", "tasks": [...],
     "generate": {GenerateConfig fields}, "keyframe": {KeyframeStageConfig fields},
     "voxelize": {VoxelizeConfig fields}, "frames": {FramesConfig fields}, "train": {TrainConfig fields},
     "eval": {EvalConfig fields},
     "val_episodes": 5, "test_episodes": 25}

The voxel grid follows the train section's model preset unless the voxelize section sets it; the
method's own settings (network, targets, optimiser) are its model preset's; the train section may
override the preset's training groups as ``"optimizer": {...}`` and ``"targets": {...}``.
Every stage command takes ``--recipe`` (default ``default``); an explicit option overrides the field.

Saved configurations are recipes too, so "a new run like that one, but with X" is one command:

- ``peract pipeline``'s ``OUT/recipe.json`` (the resolved recipe, all sections);
- a run's ``RUN/train_config.json`` (or a checkpoint's ``checkpoint.json``): its train section is
  the run's loop settings, with the optimiser/targets values that differ from the model preset's;
  its tasks, image size, language encoder, episode length and task modules are those of the run's
  data contract; every other setting is the ``default`` recipe's.
"""
from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from peract_data.errors import ArtifactError
from stages.frames import FramesConfig
from stages.generate import GenerateConfig
from stages.keyframe import KeyframeStageConfig
from stages.train import TrainConfig
from peract_model.checkpoint import TRAINING_GROUPS, upgrade_meta
from peract_model.losses import Targets
from peract_model.optim import Optimizer
from peract_model.peract.config import PRESETS as PERACT_PRESETS
from peract_model.registry import METHODS
from stages.evaluate import EvalConfig
from stages.voxelize import VoxelizeConfig

RECIPE_DIR = Path(__file__).parent
DEFAULT_RECIPE = "default"
SECTIONS = {"generate": GenerateConfig, "keyframe": KeyframeStageConfig, "voxelize": VoxelizeConfig,
            "frames": FramesConfig, "train": TrainConfig, "eval": EvalConfig}
METHOD_GROUPS = {"optimizer": Optimizer, "targets": Targets}
"""The train section's nested overrides of the model preset's training groups."""


@dataclass(frozen=True)
class Recipe:
    """A resolved recipe: one typed config per stage."""

    name: str
    """The recipe's name (its file's stem)."""
    description: str
    """What the run is for, in at most two sentences."""
    tasks: tuple[str, ...]
    """Task names of the run (the generate stage's tasks); "all" in the file = every registered task."""
    generate: GenerateConfig
    """Train demos: ``split`` train unless the section says otherwise."""
    keyframe: KeyframeStageConfig
    voxelize: VoxelizeConfig
    frames: FramesConfig
    """The baselines' training data; language encoder and episode length as voxelize's unless set."""
    train: TrainConfig
    eval: EvalConfig
    """Evaluation settings shared by validation and test (the split and episodes are set per run)."""
    val_episodes: int = 5
    """Validation episodes per task for every checkpoint."""
    test_episodes: int = 25
    """Test episodes per task for the best checkpoint (and the w/o-language ablation)."""
    method_overrides: dict = dataclasses.field(default_factory=dict)
    """The train section's ``optimizer`` / ``targets`` groups: overrides of the model preset's
    (``stages.train.with_method_overrides``); empty = the preset's own."""

    def to_dict(self) -> dict[str, Any]:
        """The recipe as a file holds it (``load_recipe`` reads it back): the overrides nested in train."""
        d = json.loads(json.dumps(dataclasses.asdict(self)))
        overrides = d.pop("method_overrides")
        d["train"].update({group: values for group, values in overrides.items() if values})
        return d


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.json"))


def _section(cls, values: dict, where: str, **defaults):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    method_fields = {f.name for group in (Optimizer, Targets) for f in dataclasses.fields(group)}
    if cls is TrainConfig and unknown and set(unknown) <= method_fields:
        raise ArtifactError(f"{where} sets {', '.join(unknown)}, which the method's model preset declares "
                            "(peract_model/<method>/config.py): choose another model preset, or pass the option "
                            f"(--{unknown[0].replace('_', '-')}) to peract train")
    if unknown:
        raise ArtifactError(f"{where} has unknown fields {unknown}; known: {sorted(known)}")
    check_types(cls, values, where)
    kw = {**defaults, **values}
    if isinstance(kw.get("task_module"), str):   # one file: "task_module": "my_tasks.py"
        kw["task_module"] = (kw["task_module"],)
    for name in ("tasks", "shard", "cameras", "task_module", "scene_bounds"):
        if isinstance(kw.get(name), list):
            kw[name] = tuple(kw[name])
    for f in dataclasses.fields(cls):   # a nested group saved as an object (a pipeline's recipe.json)
        group = f.default_factory
        if isinstance(kw.get(f.name), dict) and dataclasses.is_dataclass(group):
            known = sorted(g.name for g in dataclasses.fields(group))
            if set(kw[f.name]) - set(known):
                raise ArtifactError(f"{where}.{f.name} has unknown fields {sorted(set(kw[f.name]) - set(known))}; "
                                    f"known: {known}")
            kw[f.name] = group(**kw[f.name])
    return cls(**kw)


def _method_overrides(train: dict, where: str) -> dict:
    """Pop the train section's nested ``optimizer`` / ``targets`` groups (checked field by field)."""
    overrides = {}
    for group, cls in METHOD_GROUPS.items():
        values = train.pop(group, None)
        if values is None:
            continue
        known = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(values, dict) or set(values) - known:
            raise ArtifactError(f"{where}.{group} must be an object of {sorted(known)}, got {values!r}")
        overrides[group] = dict(values)
    return overrides


STRING_OR_LIST = ("task_module",)
"""Tuple fields a recipe may also give as one string (one task file)."""


def check_types(cls, values: dict, where: str, prefix: str = "") -> None:
    """ArtifactError (naming the field) unless every value in ``values`` has the declared type of
    ``cls``'s field: a JSON ``"false"`` is a string, not a boolean, and would read as True."""
    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        hint, field = hints[name], prefix + name
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            known = sorted(f.name for f in dataclasses.fields(hint))
            unknown = sorted(set(value) - set(known))
            if unknown:
                raise ArtifactError(f"{where}: {field} has unknown fields {unknown}; known: {known}")
            check_types(hint, value, where, f"{field}.")
        elif not _has_type(value, hint) and not (name in STRING_OR_LIST and isinstance(value, str)):
            raise ArtifactError(f"{where}: {field} must be {_type_name(hint)}, got {json.dumps(value)}; "
                                f"fix the recipe (JSON true/false for booleans, numbers without quotes)")


def _has_type(value, hint) -> bool:
    """Whether a JSON value fits a field's type hint (bool is not an int; an int is a float)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_has_type(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_has_type(v, args[0]) for v in value)
        return len(value) == len(args) and all(_has_type(v, a) for v, a in zip(value, args))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, hint)
    return True  # a type this checker does not know: the config's own validation decides


def _type_name(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def load_recipe(name_or_path: str | os.PathLike = DEFAULT_RECIPE) -> Recipe:
    """The recipe named ``name_or_path`` (a file in ``stages/recipes/``) or at that path."""
    text = str(name_or_path)
    path = _recipe_path(text)
    if not path.is_file():
        raise ArtifactError(f"unknown recipe {text!r}; available: {', '.join(recipe_names())}, or a path to a .json")
    data = _read_with_base(path, ())
    top = {"name", "description", "tasks", *SECTIONS, "val_episodes", "test_episodes"}
    unknown = sorted(set(data) - top)
    if unknown:
        raise ArtifactError(f"recipe {path} has unknown fields {unknown}; known: {sorted(top)}")
    check_types(Recipe, {k: data[k] for k in ("description", "val_episodes", "test_episodes") if k in data},
                f"recipe {path}")
    tasks = data.get("tasks", ())
    if tasks != "all" and not _has_type(tasks, tuple[str, ...]):
        raise ArtifactError(f"recipe {path}: tasks must be \"all\" or a list of task names, got {json.dumps(tasks)}")
    if tasks == "all":  # the whole registered suite: the recipe grows with it
        from peract_data.tasks import TASKS  # noqa: PLC0415 - imports the simulator

        tasks = tuple(TASKS)
    tasks = tuple(tasks)
    sec = {k: dict(data.get(k, {})) for k in SECTIONS}
    overrides = _method_overrides(sec["train"], f"recipe {path} section train")
    train = _section(TrainConfig, sec["train"], f"recipe {path} section train")
    model = PERACT_PRESETS.get(train.model)
    grid = {} if model is None else {"voxel_size": model.voxel_size, "patch_size": model.patch_size}
    voxelize = _section(VoxelizeConfig, sec["voxelize"], f"recipe {path} section voxelize", **grid)
    return Recipe(
        name=data.get("name", path.stem), description=data.get("description", ""), tasks=tasks,
        generate=_section(GenerateConfig, sec["generate"], f"recipe {path} section generate",
                          tasks=tasks, episodes=10, split="train"),
        keyframe=_section(KeyframeStageConfig, sec["keyframe"], f"recipe {path} section keyframe"),
        voxelize=voxelize,
        frames=_section(FramesConfig, sec["frames"], f"recipe {path} section frames",
                        language_encoder=voxelize.language_encoder, episode_length=voxelize.episode_length),
        train=train,
        eval=_section(EvalConfig, sec["eval"], f"recipe {path} section eval"),
        val_episodes=data.get("val_episodes", 5), test_episodes=data.get("test_episodes", 25),
        method_overrides=overrides)


def _read_with_base(path: Path, seen: tuple) -> dict:
    """A recipe file's fields over those of its ``base`` recipe (section by section)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(f"recipe {path} is not valid JSON: {e}; fix the file") from None
    if not isinstance(data, dict):
        raise ArtifactError(f"recipe {path} must be a JSON object of fields, got {type(data).__name__}; fix the file")
    if "train_config" in data and "model_config" in data:   # a run's train_config.json, a checkpoint.json
        data = recipe_of_run_config(data, path)
    bad = [k for k in SECTIONS if not isinstance(data.get(k, {}), dict)]
    if bad:
        raise ArtifactError(f"recipe {path}: section {bad[0]} must be a JSON object of fields, got "
                            f"{json.dumps(data[bad[0]])}; fix the file")
    base = data.pop("base", None)
    if base is None:
        return data
    base_path = _recipe_path(str(base), relative_to=path.parent)
    if base_path.resolve() in seen:
        raise ArtifactError(f"recipe {path} has a base cycle through {base_path}; remove one of the base fields")
    merged = _read_with_base(base_path, (*seen, path.resolve()))
    for key, value in data.items():
        merged[key] = {**merged.get(key, {}), **value} if key in SECTIONS else value
    return merged


def recipe_of_run_config(meta: dict, path: Path) -> dict:
    """A recipe's fields from a run's saved settings (``RUN/train_config.json``): see the module doc."""
    meta = upgrade_meta(meta)
    train = {k: v for k, v in meta["train_config"].items() if k in {f.name for f in dataclasses.fields(TrainConfig)}}
    method = METHODS.get(train.get("method", TrainConfig.method))
    if method is None:
        raise ArtifactError(f"{path} was trained with method {train.get('method')!r}, which is not registered here")
    preset = method.preset(train.get("model", TrainConfig.model)).to_dict()
    for group in TRAINING_GROUPS:
        saved = meta["model_config"].get(group) or {}
        changed = {k: v for k, v in saved.items() if preset.get(group, {}).get(k) != v}
        if changed:
            train[group] = changed
    contract = meta.get("data_contract", {})
    data_fields = {k: contract[k] for k in ("language_encoder", "episode_length") if k in contract}
    generate = {k: contract[k] for k in ("image_size",) if k in contract}
    if contract.get("task_modules"):
        generate["task_module"] = [m["path"] for m in contract["task_modules"]]
    recipe = {"name": path.parent.name, "description": f"the settings of the run {path.parent}", "base": DEFAULT_RECIPE,
              "generate": generate, "voxelize": dict(data_fields), "frames": dict(data_fields), "train": train}
    if contract.get("tasks"):
        recipe["tasks"] = list(contract["tasks"])
    return recipe


def _recipe_path(text: str, relative_to: Path | None = None) -> Path:
    """The file of a recipe name (``stages/recipes/NAME.json``) or path (relative to ``relative_to``)."""
    if text.endswith(".json") or os.sep in text:
        path = Path(text)
        return path if path.is_absolute() or relative_to is None or path.is_file() else relative_to / path
    return RECIPE_DIR / f"{text}.json"


__all__ = ["Recipe", "load_recipe", "recipe_names", "recipe_of_run_config", "DEFAULT_RECIPE", "SECTIONS",
           "METHOD_GROUPS"]
