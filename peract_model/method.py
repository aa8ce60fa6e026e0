"""What a method package provides (``peract_model/<method>/``: ``config.py`` + ``modeling.py``): its
config's common behaviour (:class:`MethodConfig`) and the :class:`Method` the training loop,
checkpoints and evaluation drive. The registry (``peract_model.registry``) names the methods."""
from __future__ import annotations

import dataclasses
import typing
from typing import Any, Callable, Mapping

import numpy as np
import torch

from peract_data.errors import ArtifactError
from peract_data.frames import FrameSamples, frames_contract


class MethodConfig:
    """Mixin of a method's frozen config dataclass: ``to_dict`` / ``from_dict`` (nested configs and
    tuples included, unknown keys refused) and ``replace`` (validated). Subclasses define ``validate``."""

    def validate(self):
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError (catches stale configs: older
        layouts go through ``peract_model.checkpoint.upgrade_meta`` first)."""
        return _from_dict(cls, d, "").validate()

    def replace(self, **changes):
        return dataclasses.replace(self, **changes).validate()


def _from_dict(cls, d: Mapping[str, Any], where: str):
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(where + k for k in set(d) - set(names))
    if unknown:
        top = where.split(".")[0] if where else cls.__name__
        raise ValueError(f"unknown {top} fields: {unknown}")
    kw = {}
    for k, v in d.items():
        if dataclasses.is_dataclass(hints[k]) and isinstance(v, Mapping):
            kw[k] = _from_dict(hints[k], v, f"{where}{k}.")
        else:
            kw[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def check_ints(cfg, names, minimum: int = 1) -> None:
    """ValueError naming the field when one of ``names`` is not an int >= ``minimum``."""
    for name in names:
        v = getattr(cfg, name)
        for x in (v if isinstance(v, tuple) else (v,)):
            if not isinstance(x, int) or isinstance(x, bool) or x < minimum:
                raise ValueError(f"{type(cfg).__name__}.{name} must be int(s) >= {minimum}, got {v!r}")


class Method:
    """How one method plugs into the shared training loop and evaluation: its config class and
    presets, the artifact it trains on, its network, batch, loss and closed-loop policy."""

    name: str = ""
    title: str = ""
    """Its row in the results tables (the paper's name)."""
    data_kind: str = ""
    """The artifact kind it trains on, and the stage that writes it."""
    data_stage: str = ""
    config_class: type = MethodConfig
    presets: Mapping[str, Any] = {}
    """Named configs (data) of the method: ``paper``, ``cpu``, ``smoke``, ..."""

    def preset(self, name: str):
        if name not in self.presets:
            raise ArtifactError(f"unknown model preset {name!r} for --method {self.name}; known: "
                                f"{', '.join(sorted(self.presets))}")
        return self.presets[name]

    def config_from_dict(self, d: dict):
        return self.config_class.from_dict(d)

    def build(self, cfg) -> torch.nn.Module:
        raise NotImplementedError

    def open_data(self, path, device=None):
        """The training data at ``path``; ``device``: where the training runs (a hint: the data may
        be placed there)."""
        raise NotImplementedError

    def contract(self, data) -> dict:
        """The data contract of the training data: what the model's inputs must look like."""
        raise NotImplementedError

    def model_config(self, preset: str, contract: dict):
        """The preset fitted to the data contract (language width, image size...); ArtifactError when
        the data cannot feed it."""
        raise NotImplementedError

    def batch(self, data, indices: np.ndarray, cfg, augment, rng: np.random.Generator) -> dict:
        """One training batch: the model's inputs and targets, augmented with ``augment`` (an
        ``AugmentConfig`` or None) drawing from ``rng``; ``lang_tokens`` and ``lang_mask`` among them."""
        raise NotImplementedError

    def losses(self, net, batch: dict, cfg, device, autocast: Callable, channels_last: bool) -> dict[str, torch.Tensor]:
        """Forward (under ``autocast()``) and loss: ``loss`` with grad and detached metrics."""
        raise NotImplementedError

    def policy(self, model, meta: dict, no_language: bool):
        """The closed-loop policy of a loaded checkpoint (``peract_model.policy.GoalPolicy``)."""
        raise NotImplementedError


class FramesMethod(Method):
    """A method trained on the frames artifact (the cameras' images; C2F-ARM-BC, RVT): its data, its
    contract and its preset fitted to the data's language width and rotation bins."""

    data_kind = data_stage = "frames"

    def open_data(self, path, device=None):
        return FrameSamples(path)

    def contract(self, data):
        return frames_contract(data)

    def model_config(self, preset, contract):
        return fit_config(self.preset(preset), lang_dim=contract["language_dim"],
                          rotation_bins=contract["rotation_bins"])


def fit_config(cfg, **changes):
    """``cfg`` with ``changes``, validated; a ValueError becomes the command's one-line ArtifactError."""
    try:
        return dataclasses.replace(cfg, **changes).validate()
    except ValueError as e:
        raise ArtifactError(str(e)) from None


__all__ = ["Method", "FramesMethod", "MethodConfig", "check_ints", "fit_config"]
