"""The task suite: one module per task in this package, discovered automatically.

``TASKS`` maps each task's name (the paper's, e.g. ``open_drawer``) to its ``Task`` subclass.
"""
from __future__ import annotations

import importlib
import pkgutil

from peract_data.tasks.base import Task


def _discover() -> dict[str, type[Task]]:
    found: dict[str, type[Task]] = {}
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name in ("base",) or mod.name.startswith("_") or mod.ispkg:
            continue
        module = importlib.import_module(f"{__name__}.{mod.name}")
        for obj in vars(module).values():
            if isinstance(obj, type) and issubclass(obj, Task) and obj is not Task and getattr(obj, "name", None) \
                    and obj.__module__ == module.__name__:
                found[obj.name] = obj
    return dict(sorted(found.items()))


TASKS: dict[str, type[Task]] = _discover()
