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

import errno
import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from peract_data.errors import ArtifactError
from peract_data.storage import make_temporary, unmark_temporary

CHECKPOINT_JSON = "checkpoint.json"
WEIGHTS = "model.safetensors"
OPTIMIZER = "optimizer.pt"
LAST = "last"
BEST = "best"
RUN_CONFIG = "train_config.json"
"""RUN/train_config.json: the run's model config, data contract, resolved train config and shards."""
RESUME_FREE_FIELDS = ("device", "log")
"""TrainConfig fields a resumed run may change: where it runs and what it logs to, not what it computes."""
TRAINING_GROUPS = ("optimizer", "targets")
"""The groups of a method's config that say how it is trained (the rest is its network)."""


def training_settings(train_config: dict, model_config: dict) -> dict:
    """What a run computes, as one flat dict for hashing (the pipeline's train key, results'
    config_id): the loop's settings but the RESUME_FREE_FIELDS, and the method's training groups."""
    flat = {k: v for k, v in train_config.items() if k not in RESUME_FREE_FIELDS}
    for group in TRAINING_GROUPS:
        flat.update(model_config.get(group, {}))
    return flat


# ----------------------------------------------------------------------------------------------
# Older layouts: one converter
# ----------------------------------------------------------------------------------------------

_RENAMED_TRAIN_FIELDS = {"preset": "model"}
_FLAT_EXTENSIONS = ("lang_film", "action_index_conditioning", "head_proprio", "head_hidden", "subpatch_logits")
_MOVED_TO_MODEL_CONFIG = {"optimizer": ("lr", "lr_schedule", "weight_decay"),
                          "targets": ("trans_label_sigma", "rot_label_sigma", "subvoxel_targets")}
"""Method settings the train config held before each method's config carried them."""
_WITHOUT_TARGETS = ("image_bc_cnn", "image_bc_vit")
"""Methods of that time whose config has no targets (they regress the action)."""


def upgrade_meta(meta: dict) -> dict:
    """A checkpoint.json or RUN/train_config.json of any earlier layout in today's: renamed train
    fields, the method named ("peract" before there were several), PerAct's flat extensions and
    renamed network fields, and the optimiser and targets moved from the train config into the
    method's model config (missing ones take the defaults they had). Today's layout is unchanged."""
    meta = dict(meta)
    train = {_RENAMED_TRAIN_FIELDS.get(k, k): v for k, v in dict(meta.get("train_config") or {}).items()}
    train.setdefault("method", "peract")
    model = dict(meta.get("model_config") or {})
    if train["method"] == "peract":
        model = _upgrade_perceiver_config(model)
    for group, names in _MOVED_TO_MODEL_CONFIG.items():
        moved = {k: train.pop(k) for k in names if k in train}
        if (group == "targets" and train["method"] in _WITHOUT_TARGETS) or not (moved or group in model):
            continue          # nothing to move: the method's own defaults (a method without the group has none)
        model[group] = {**moved, **model.get(group, {})}
    meta["train_config"], meta["model_config"] = train, model
    return meta


def _upgrade_perceiver_config(d: dict) -> dict:
    d = dict(d)
    ext = dict(d.pop("extensions", None) or {})
    if "time_steps" in d:
        d["episode_length"] = d.pop("time_steps")
    d.pop("subvoxel_sigma", None)  # a decoding setting: the targets say it now
    for name in _FLAT_EXTENSIONS:
        if name in d:
            ext[name] = d.pop(name)
    if "head_pool" in d:
        pool = d.pop("head_pool")
        if pool not in ("voxel", "patch-keypoints"):
            raise ArtifactError(f"head_pool {pool!r} was removed (only 'voxel' and 'patch-keypoints' remain); "
                                "retrain the checkpoint")
        ext["patch_keypoints"] = pool == "patch-keypoints"
    d["extensions"] = ext
    return d


FILES = "files"
"""checkpoint.json field: {file name: sha256} of the weights and optimizer files."""

def step_name(step: int) -> str:
    return f"step-{step:07d}"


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
    token = secrets.token_hex(4)
    tmp = make_temporary(ckpt_root / f".{step_name(step)}.tmp-{os.getpid()}-{token}", token)
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS))
        torch.save(_to_cpu(optimizer.state_dict()), tmp / OPTIMIZER)
        files = {name: file_sha256(tmp / name) for name in (WEIGHTS, OPTIMIZER)}
        with open(tmp / CHECKPOINT_JSON, "w") as f:
            json.dump({"step": int(step), **meta, FILES: files}, f, indent=2, sort_keys=True)
    except BaseException as e:  # a full disk: no half-written checkpoint left behind
        full = isinstance(e, Exception) and not isinstance(e, OSError) and _out_of_space(e, tmp)
        shutil.rmtree(tmp, ignore_errors=True)
        if full:  # safetensors and torch.save report it in their own exception types
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(final)) from None
        raise
    unmark_temporary(tmp)
    os.replace(tmp, final)
    link_tmp = ckpt_root / f".{LAST}.tmp-{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, ckpt_root / LAST)  # atomic: `last` is never missing or dangling
    return final


LOW_SPACE_BYTES = 1 << 20
"""Free bytes below which a failed write is taken for a full disk."""


def _out_of_space(e: Exception, folder: Path) -> bool:
    """Whether a writer's non-OSError ``e`` means the disk under ``folder`` is full: it says so
    (safetensors: "os error 28"), or hardly any space is left (torch.save: "unexpected pos")."""
    if "os error 28" in str(e) or "No space left" in str(e):
        return True
    try:
        return shutil.disk_usage(folder).free < LOW_SPACE_BYTES
    except OSError:
        return False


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
    """checkpoint.json in today's layout (:func:`upgrade_meta`), checked to hold what loading needs
    (step, model config, data contract)."""
    file = resolve_checkpoint(path) / CHECKPOINT_JSON
    meta = _read_json(file)
    for key, kind in (("step", int), ("model_config", dict), ("data_contract", dict)):
        if not isinstance(meta.get(key), kind):
            raise ArtifactError(f"{file} has no valid {key}; the checkpoint is damaged or not from peract train: "
                                "use another checkpoint of the run or retrain")
    return upgrade_meta(meta)


def has_checksums(meta: dict) -> bool:
    """Whether a checkpoint.json is of a layout that records its files' sha256: every checkpoint
    with a ``run_id`` (written since 2026-12-18); the older layouts have neither."""
    return "run_id" in meta or FILES in meta


def _verified(ckpt: Path, name: str) -> Path:
    """``ckpt/name`` after checking it against the sha256 in checkpoint.json: safetensors and torch
    files carry no checksum of their own. Only the layouts before run ids (:func:`has_checksums`)
    may lack it, and only outside a run that records a run id."""
    file = ckpt / name
    meta = _read_json(ckpt / CHECKPOINT_JSON)
    files = meta.get(FILES)
    expected = files.get(name) if isinstance(files, dict) else None
    if not file.is_file():
        raise ArtifactError(f"{file} is missing; the checkpoint is incomplete: use another checkpoint or retrain")
    in_run_with_id = ckpt.parent.name == "checkpoints" and _run_id_of(ckpt.parent.parent) is not None
    if not isinstance(expected, str) and (has_checksums(meta) or in_run_with_id):
        raise ArtifactError(f"{ckpt / CHECKPOINT_JSON} records no sha256 of {name} (its {FILES} field was removed "
                            "or damaged), so the file cannot be verified; use another checkpoint of the run or retrain")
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
    """The method (``peract_model.registry``) a checkpoint was trained as."""
    return read_checkpoint_meta(path)["train_config"]["method"]
