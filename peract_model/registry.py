"""The methods ``peract train --method NAME`` trains and ``peract eval`` evaluates, in the paper's
Table 1 order. A method is one package, ``peract_model/<name>/`` (``config.py``: its config and
presets; ``modeling.py``: its network, batch, loss, policy and :class:`~peract_model.method.Method`),
plus one line here.

    method = get_method("c2farm_bc")
    data = method.open_data("runs/frames"); cfg = method.model_config("cpu", method.contract(data))
    model = method.build(cfg)
    batch = method.batch(data, indices, cfg, augment, rng)                  # one training batch
    losses = method.losses(model, batch, cfg, device, autocast, channels_last)   # losses["loss"].backward()
"""
from __future__ import annotations

import os

import torch

from peract_data.errors import ArtifactError
from peract_model.c2farm.modeling import C2FARMMethod
from peract_model.checkpoint import load_state, read_checkpoint_meta, resolve_checkpoint
from peract_model.device import resolve_device
from peract_model.image_bc.modeling import ImageBCMethod
from peract_model.method import Method
from peract_model.peract.modeling import PerActMethod
from peract_model.rvt.modeling import RVTMethod

METHODS: dict[str, Method] = {m.name: m for m in (
    ImageBCMethod("image_bc_cnn", "Image-BC (CNN)", vit=False),
    ImageBCMethod("image_bc_vit", "Image-BC (ViT)", vit=True),
    C2FARMMethod(),
    PerActMethod(),
    RVTMethod(),
)}
PAPER_ORDER = tuple(METHODS)
"""Table 1's rows (PerAct w/o Lang is PerAct evaluated with ``--no-language``, before PerAct)."""


def get_method(name: str) -> Method:
    """The registered method ``name``; ArtifactError listing the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ArtifactError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None


def method_title(name: str, no_language: bool = False) -> str:
    """The results-table row of ``name`` (``PerAct w/o Lang`` for PerAct without language)."""
    if name == "peract" and no_language:
        return "PerAct w/o Lang"
    return get_method(name).title + (" w/o Lang" if no_language else "")


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu"):
    """(model in eval mode, checkpoint meta) from a checkpoint of any method."""
    meta = read_checkpoint_meta(path)
    method = get_method(meta["train_config"]["method"])
    try:
        cfg = method.config_from_dict(meta["model_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise ArtifactError(f"the model_config of {resolve_checkpoint(path)} is invalid ({e}); "
                            "the checkpoint is damaged: use another one or retrain") from None
    model = method.build(cfg)
    load_state(model, path, device)
    return model.to(device).eval(), meta


def load_policy(checkpoint: str | os.PathLike, *, no_language: bool = False, device: str | torch.device = "cpu",
                method: str | None = None):
    """The checkpoint's closed-loop policy (its method's) on ``device`` (a ``torch.device`` or auto /
    cpu / cuda[:i]); ``method``: refuse a checkpoint of another method."""
    meta = read_checkpoint_meta(checkpoint)
    trained = meta["train_config"]["method"]
    if method is not None and trained != method:
        raise ArtifactError(f"{checkpoint} is a {trained} checkpoint, not a {method} one; "
                            "use peract_model.registry.load_policy without method= for any method")
    dev = resolve_device(device) if isinstance(device, str) else device
    model, meta = load_model(checkpoint, dev)
    policy = get_method(trained).policy(model, meta, no_language)
    policy.meta = meta
    return policy


def count_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["METHODS", "PAPER_ORDER", "get_method", "method_title", "load_model", "load_policy", "count_parameters"]
