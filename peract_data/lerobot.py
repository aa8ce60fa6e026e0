"""LeRobot's dataset class, found in whichever package provides it.

``lerobot`` (``lerobot.datasets.lerobot_dataset``) or its standalone copy ``lerobot-dataset``
(``ledataset.datasets.lerobot_dataset``), both 0.4.x: on-disk format v3.0. On Python 3.11 with the
CPU torch 2.13 only ``lerobot-dataset`` installs (``lerobot`` 0.4.4 needs torch < 2.11).

Both import ``torchvision`` at module level without declaring it; PyPI's torchvision is built
against CUDA torch and cannot load beside the CPU torch (``operator torchvision::nms does not
exist``, and with it installed sentence-transformers fails to import, which breaks the MiniLM
language encoder). When no working torchvision is importable, the class is imported with a
stand-in ``torchvision`` that provides only what LeRobot's image (not video) datasets touch,
``transforms.ToTensor`` (a PIL image -> CHW float tensor in [0, 1], torchvision's definition);
the stand-in is removed from ``sys.modules`` right after the import, so nothing else sees it.
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.machinery
import importlib.util
import sys
import types
from typing import Iterator

from peract_data.errors import ArtifactError

__all__ = ["LEROBOT_FORMAT", "VIDEO_CODEC", "lerobot_dataset_class"]

LEROBOT_FORMAT = "v3.0"
"""The LeRobot on-disk format this exporter writes (``meta/info.json`` ``codebase_version``)."""
VIDEO_CODEC = "libsvtav1"
"""The codec of video exports: LeRobot's default when it records (AV1, in PyAV's FFmpeg)."""
_MODULES = ("lerobot.datasets.lerobot_dataset", "ledataset.datasets.lerobot_dataset")
INSTALL_HINT = ("install the optional extra: pip install 'peract[lerobot]' and "
                "pip install --no-deps lerobot-dataset==0.4.4 (make install does both)")


class _ToTensor:
    """torchvision.transforms.ToTensor for PIL images and HWC uint8 arrays."""

    def __call__(self, pic):
        import numpy as np
        import torch

        a = np.asarray(pic)
        if a.ndim == 2:
            a = a[:, :, None]
        t = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))
        return t.float().div(255) if t.dtype == torch.uint8 else t.float()


def _torchvision_works() -> bool:
    if importlib.util.find_spec("torchvision") is None:
        return False
    try:
        import torchvision  # noqa: F401
        return True
    except Exception:  # the CUDA wheel beside a CPU torch raises RuntimeError
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        return False


@contextlib.contextmanager
def _torchvision_stand_in() -> Iterator[None]:
    if _torchvision_works():
        yield
        return
    tv = types.ModuleType("torchvision")
    tr = types.ModuleType("torchvision.transforms")
    tr.ToTensor = _ToTensor
    tv.transforms = tr
    tv.__spec__ = importlib.machinery.ModuleSpec("torchvision", None)
    tr.__spec__ = importlib.machinery.ModuleSpec("torchvision.transforms", None)
    sys.modules["torchvision"], sys.modules["torchvision.transforms"] = tv, tr
    try:
        yield
    finally:
        for name in ("torchvision", "torchvision.transforms"):
            if sys.modules.get(name) in (tv, tr):
                del sys.modules[name]


def lerobot_dataset_class():
    """``LeRobotDataset`` of the installed LeRobot (format v3.0); ArtifactError when none is."""
    for name in _MODULES:
        if importlib.util.find_spec(name.split(".")[0]) is None:
            continue
        try:
            import datasets  # noqa: F401 - before the stand-in: it records whether torchvision exists
        except ImportError as e:
            raise ArtifactError(f"LeRobot export needs the datasets package ({e}); {INSTALL_HINT}") from None
        try:
            with _torchvision_stand_in():
                module = importlib.import_module(name)
        except ImportError as e:
            raise ArtifactError(f"cannot import {name} ({e}); {INSTALL_HINT}") from None
        version = getattr(module, "CODEBASE_VERSION", None)
        if version != LEROBOT_FORMAT:
            raise ArtifactError(f"{name} writes LeRobot format {version}, this exporter needs {LEROBOT_FORMAT}; "
                                "install lerobot-dataset 0.4.x")
        return module.LeRobotDataset
    raise ArtifactError(f"no LeRobot dataset library is installed; {INSTALL_HINT}")
