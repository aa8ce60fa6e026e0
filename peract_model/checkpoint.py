"""Checkpoints: weights as safetensors, everything else as JSON or tensors-only torch files, so
loading never unpickles code.

    RUN/checkpoints/step-0000500/
        model.safetensors   weights
        optimizer.pt        optimizer state (tensors and numbers; loaded with weights_only=True)
        checkpoint.json     step, model config, data contract, train config, metrics, run id,
                            sha256 of the two files above (verified on every load)
    RUN/checkpoints/last -> step-0000500   (a symlink replaced atomically)

A checkpoint folder is written under a temporary name and renamed when complete, and ``last``
moves only after that, so it always points at a complete checkpoint. A link (``last``, ``best``)
must name a checkpoint of its own run, and a checkpoint in a run must carry that run's id.
Checkpoints are device-independent: weights and optimizer state are saved from CPU copies and load
onto any device (a run trained on a GPU resumes or evaluates on a CPU, and the other way round).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from peract_data.errors import ArtifactError

CHECKPOINT_JSON = "checkpoint.json"
WEIGHTS = "model.safetensors"
OPTIMIZER = "optimizer.pt"
LAST = "last"
BEST = "best"
RUN_CONFIG = "train_config.json"
"""RUN/train_config.json: the run's model config, data contract, resolved train config and shards."""
RESUME_FREE_FIELDS = ("device", "log")
"""TrainConfig fields a resumed run may change: where it runs and what it logs to, not what it computes."""


def training_settings(train_config: dict) -> dict:
    """What a run computes, for hashing: ``train_config`` without the RESUME_FREE_FIELDS."""
    return {k: v for k, v in train_config.items() if k not in RESUME_FREE_FIELDS}


FILES = "files"
"""checkpoint.json field: {file name: sha256} of the weights and optimizer files."""

# Fields of the data contract: what a model was trained on and what its inputs must look like.
CONTRACT_FIELDS = ("voxel_size", "scene_bounds", "rotation_bins", "rotation_convention", "cameras", "image_size",
                   "robot_visual_meshes", "language_encoder", "language_dim", "episode_length", "tasks")


def data_contract(shards) -> dict:
    """The data contract of a voxels artifact (``peract_data.dataset.VoxelShards``): what a model
    trained on it expects of its inputs. Fields missing in older artifacts take their old values."""
    from peract_data.actions import LEGACY_ROTATION_CONVENTION
    from peract_data.sim.world import LEGACY_ROBOT_VISUAL_MESHES

    a = shards.attrs
    return {"voxel_size": int(a["voxel_size"]), "scene_bounds": [float(b) for b in a["scene_bounds"]],
            "rotation_bins": int(a.get("rotation_bins", 72)),
            "rotation_convention": a.get("rotation_convention", LEGACY_ROTATION_CONVENTION),
            "cameras": list(a.get("cameras", [])),
            "image_size": int(a.get("image_size", 128)), "episode_length": int(a.get("episode_length", 25)),
            "robot_visual_meshes": a.get("robot_visual_meshes", LEGACY_ROBOT_VISUAL_MESHES),
            "language_encoder": a["language_encoder"], "language_dim": int(a["language_dim"]),
            "tasks": list(a["tasks"])}


def step_name(step: int) -> str:
    return f"step-{step:07d}"


def check_contract(expected: dict, actual: dict, what: str) -> None:
    """Raise ArtifactError naming every mismatching field of two data contracts.

    ``tasks``: the checked side may use a subset of the trained tasks, never a task the model
    has not seen."""
    bad = []
    for k in CONTRACT_FIELDS:
        if k not in expected or k not in actual:
            continue
        a, b = expected[k], actual[k]
        if k == "tasks":
            unknown = sorted(set(b) - set(a))
            if unknown:
                bad.append(f"tasks {unknown} not trained")
            continue
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and all(
                isinstance(x, (int, float)) for x in [*a, *b]):
            if len(a) != len(b) or any(abs(float(x) - float(y)) > 1e-9 for x, y in zip(a, b)):
                bad.append(f"{k} {list(b)} vs {list(a)}")
        elif (list(a) if isinstance(a, tuple) else a) != (list(b) if isinstance(b, tuple) else b):
            bad.append(f"{k} {b!r} vs {a!r}")
    if bad:
        raise ArtifactError(f"{what} does not match the checkpoint's data contract: {'; '.join(bad)}")


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def step_of(path: str | os.PathLike) -> int | None:
    """The step of a ``step-XXXXXXX`` folder name, else None."""
    name = Path(path).name
    return int(name[5:]) if name.startswith("step-") and name[5:].isdigit() else None


def save_checkpoint(run_dir: str | os.PathLike, step: int, model: torch.nn.Module, optimizer, meta: dict[str, Any]) -> Path:
    """Write ``checkpoints/step-XXXXXXX`` atomically (with the sha256 of its files), then point
    ``last`` at it. Never replaces an existing checkpoint (the caller discards those first)."""
    ckpt_root = Path(run_dir) / "checkpoints"
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / step_name(step)
    if final.exists():
        raise ArtifactError(f"{final} already exists; refusing to replace a checkpoint (resume from it, or pass "
                            "--overwrite to start over)")
    tmp = ckpt_root / f".{step_name(step)}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS))
        torch.save(_to_cpu(optimizer.state_dict()), tmp / OPTIMIZER)
        files = {name: file_sha256(tmp / name) for name in (WEIGHTS, OPTIMIZER)}
        with open(tmp / CHECKPOINT_JSON, "w") as f:
            json.dump({"step": int(step), **meta, FILES: files}, f, indent=2, sort_keys=True)
    except BaseException:  # a full disk: no half-written checkpoint left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp, final)
    link_tmp = ckpt_root / f".{LAST}.tmp-{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, ckpt_root / LAST)  # atomic: `last` is never missing or dangling
    return final


def _to_cpu(obj):
    """``obj`` (nested dicts, lists, tuples) with every tensor copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def _run_id_of(run: Path) -> str | None:
    try:
        return json.loads((run / RUN_CONFIG).read_text()).get("run_id")
    except (OSError, ValueError, AttributeError):
        return None


def _check_belongs(link: Path, ckpt: Path) -> None:
    """A ``last`` / ``best`` link must resolve to a checkpoint of its own run; a checkpoint inside a
    run's ``checkpoints`` folder must carry that run's id (when both record one)."""
    if link.is_symlink() and link.name in (LAST, BEST):
        run = link.parent.parent if link.name == LAST else link.parent
        home = (run / "checkpoints").resolve()
        if ckpt.parent != home:
            raise ArtifactError(f"{link} points outside its run (to {ckpt}); a {link.name} link must name a "
                                f"checkpoint in {run / 'checkpoints'}: fix the link or pass that checkpoint's folder")
    if ckpt.parent.name == "checkpoints":
        run_id = _run_id_of(ckpt.parent.parent)
        own = _read_json(ckpt / CHECKPOINT_JSON).get("run_id")
        if run_id is not None and own is not None and run_id != own:
            raise ArtifactError(f"{ckpt} belongs to another run (run id {own}, {ckpt.parent.parent} is {run_id}); "
                                "it was copied in from elsewhere: remove it or use the run it came from")


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint folder from a checkpoint path, a ``last`` link, a RUN folder or RUN/best;
    links and lineage checked (one-line ArtifactError)."""
    p = Path(path)
    for candidate in (p, p / "checkpoints" / LAST):
        if (candidate / CHECKPOINT_JSON).is_file():
            ckpt = candidate.resolve()
            _check_belongs(candidate, ckpt)
            return ckpt
    raise ArtifactError(f"no checkpoint at {p}: expected {CHECKPOINT_JSON} there or a RUN folder with "
                        "checkpoints/last; train first or fix the path")


def _read_json(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ArtifactError(f"{path} is unreadable ({str(e).splitlines()[0]}); the checkpoint is damaged: "
                            "use another checkpoint of the run or retrain") from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"{path} is not a checkpoint description; the checkpoint is damaged: "
                            "use another checkpoint of the run or retrain")
    return meta


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    """checkpoint.json, checked to hold what loading needs (step, model config, data contract)."""
    file = resolve_checkpoint(path) / CHECKPOINT_JSON
    meta = _read_json(file)
    for key, kind in (("step", int), ("model_config", dict), ("data_contract", dict)):
        if not isinstance(meta.get(key), kind):
            raise ArtifactError(f"{file} has no valid {key}; the checkpoint is damaged or not from peract train: "
                                "use another checkpoint of the run or retrain")
    return meta


def _verified(ckpt: Path, name: str) -> Path:
    """``ckpt/name`` after checking it against the sha256 in checkpoint.json (older checkpoints
    record none): safetensors and torch files carry no checksum of their own."""
    file = ckpt / name
    expected = _read_json(ckpt / CHECKPOINT_JSON).get(FILES, {}).get(name)
    if not file.is_file():
        raise ArtifactError(f"{file} is missing; the checkpoint is incomplete: use another checkpoint or retrain")
    if expected is not None and file_sha256(file) != expected:
        raise ArtifactError(f"{file} does not match its sha256 in {CHECKPOINT_JSON} (damaged or edited); "
                            "use another checkpoint of the run or retrain")
    return file


def verify_checkpoint(path: str | os.PathLike) -> Path:
    """The checkpoint folder of ``path`` with its metadata and both files checked."""
    ckpt = resolve_checkpoint(path)
    read_checkpoint_meta(ckpt)
    for name in (WEIGHTS, OPTIMIZER):
        _verified(ckpt, name)
    return ckpt


def load_weights(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    file = _verified(resolve_checkpoint(path), WEIGHTS)
    try:
        return load_file(str(file), device=str(device))
    except Exception as e:  # a damaged header or a truncated file (safetensors' own error type)
        raise ArtifactError(f"{file} is unreadable ({str(e).splitlines()[0]}); the checkpoint is damaged: "
                            "use another checkpoint of the run or retrain") from None


def load_optimizer_state(path: str | os.PathLike) -> dict:
    """The optimizer state on the CPU (``Optimizer.load_state_dict`` moves it to the parameters' device)."""
    file = _verified(resolve_checkpoint(path), OPTIMIZER)
    try:
        return torch.load(file, weights_only=True, map_location="cpu")
    except Exception:  # anything but tensors and numbers (a pickled object) is refused, never run
        raise ArtifactError(f"{file} is not an optimizer state of tensors and numbers (damaged, or not written by "
                            "peract); peract does not unpickle it: use another checkpoint of the run or retrain") from None


def load_state(model: torch.nn.Module, path: str | os.PathLike, device: str | torch.device = "cpu") -> None:
    """Load a checkpoint's weights into ``model``; weights that do not fit are a one-line error."""
    try:
        model.load_state_dict(load_weights(path, device))
    except RuntimeError as e:
        raise ArtifactError(f"the weights of {resolve_checkpoint(path)} do not fit its model_config "
                            f"({str(e).splitlines()[0]}); the checkpoint is damaged: use another one or retrain") from None


def method_of(path: str | os.PathLike) -> str:
    """The method (``peract_model.methods``) a checkpoint was trained as; "peract" for checkpoints
    written before there were several."""
    return read_checkpoint_meta(path).get("train_config", {}).get("method", "peract")


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu"):
    """(model in eval mode, checkpoint meta) from a checkpoint of any method."""
    from peract_model.methods import get_method

    meta = read_checkpoint_meta(path)
    method = get_method(meta.get("train_config", {}).get("method", "peract"))
    try:
        cfg = method.config_from_dict(meta["model_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise ArtifactError(f"the model_config of {resolve_checkpoint(path)} is invalid ({e}); "
                            "the checkpoint is damaged: use another one or retrain") from None
    model = method.build(cfg)
    load_state(model, path, device)
    return model.to(device).eval(), meta
