"""The task suite: one module per task in this package, discovered automatically, plus your own.

``TASKS`` maps each task's name (the paper's, e.g. ``open_drawer``) to its ``Task`` subclass.
Tasks outside the package join the same registry (docs/tasks.md, "Write your own task"):

- ``peract generate --task-module my_tasks.py`` (:func:`load_task_modules`: a ``.py`` file or an
  importable module name);
- an installed package's entry points in the group ``peract.tasks`` (each names a module or a
  ``Task`` subclass), loaded with this package;
- ``PERACT_TASK_MODULES=my_tasks.py[:other.py]`` in the environment, loaded with this package
  (so every command and every worker process sees them, e.g. for ``peract eval``).
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import pkgutil
import sys
import traceback
import warnings
from pathlib import Path
from types import ModuleType

from peract_data.errors import ArtifactError, TaskCodeError
from peract_data.tasks.base import Task

ENTRY_POINT_GROUP = "peract.tasks"
TASK_MODULES_ENV = "PERACT_TASK_MODULES"
PAPER_TASK_ORDER: tuple[str, ...] = (
    "open_drawer", "slide_block_to_color_target", "sweep_to_dustpan_of_size", "meat_off_grill", "turn_tap",
    "put_item_in_drawer", "close_jar", "reach_and_drag", "stack_blocks", "light_bulb_in", "put_money_in_safe",
    "place_wine_at_rack_location", "put_groceries_in_cupboard", "place_shape_in_shape_sorter", "push_buttons",
    "insert_onto_square_peg", "stack_cups", "place_cups",
)
"""The paper's 18 tasks in the column order of its Table 1."""


def _tasks_of(module: ModuleType) -> dict[str, type[Task]]:
    """The named ``Task`` subclasses defined in ``module`` (not those it imports)."""
    return {obj.name: obj for obj in vars(module).values()
            if isinstance(obj, type) and issubclass(obj, Task) and obj is not Task and getattr(obj, "name", None)
            and obj.__module__ == module.__name__}


def _discover() -> dict[str, type[Task]]:
    found: dict[str, type[Task]] = {}
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name in ("base",) or mod.name.startswith("_") or mod.ispkg:
            continue
        found.update(_tasks_of(importlib.import_module(f"{__name__}.{mod.name}")))
    return dict(sorted(found.items()))


TASKS: dict[str, type[Task]] = _discover()


def register_tasks(tasks: dict[str, type[Task]], where: str) -> tuple[str, ...]:
    """Add ``tasks`` (name -> class) to ``TASKS``; a name another class already holds is refused."""
    for name, cls in tasks.items():
        have = TASKS.get(name)
        if have is not None and have is not cls and (have.__module__, have.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ArtifactError(f"task {name!r} of {where} is already defined by {have.__module__}; rename it")
        for attr in ("num_variations", "template"):
            if not hasattr(cls, attr):
                raise ArtifactError(f"task {name!r} of {where} has no {attr}; see docs/tasks.md, 'Write your own task'")
        for methods in (("oracle",), ("success",), ("build_scene", "reset")):
            if all(getattr(cls, m) is getattr(Task, m) for m in methods):
                raise ArtifactError(f"task {name!r} of {where} has no {' or '.join(m + '()' for m in methods)} method; "
                                    "see docs/tasks.md, 'Write your own task'")
        TASKS[name] = cls
    return tuple(tasks)


def _paper_row(attr: str) -> dict:
    """``{task: its class's attr}`` of every registered task that has one: Table 1's tasks in its
    column order, then any other in name order."""
    names = [n for n in PAPER_TASK_ORDER if n in TASKS] + sorted(n for n in TASKS if n not in PAPER_TASK_ORDER)
    return {n: getattr(TASKS[n], attr) for n in names if getattr(TASKS[n], attr) is not None}


def paper_success_row() -> dict[str, float]:
    """PerAct's success (%) per task in the paper's Table 1 (10 demos a task), in its column order."""
    return _paper_row("paper_success_10_demos")


def paper_keyframes_row() -> dict[str, float]:
    """The average keyframes of the paper's demos per task, in Table 1's column order."""
    return _paper_row("paper_keyframes")


def _is_path(ref: str) -> bool:
    return ref.endswith(".py") or os.sep in ref or "/" in ref


def task_module_ref(ref: str) -> str:
    """``ref`` as it is recorded: a file path made absolute, a module name as given."""
    return os.path.abspath(ref) if _is_path(ref) else ref


def task_module_files(refs) -> list[dict]:
    """``[{"module": ref, "path": file, "sha256": of its bytes}]`` of the user's task modules: what
    the demos' content id and the data contract record, so that edited task code is new data."""
    files = []
    for ref in refs:
        ref = str(ref)
        if _is_path(ref):
            path = Path(ref).expanduser().resolve()
        else:
            spec = importlib.util.find_spec(ref)
            if spec is None or not spec.origin or not os.path.isfile(spec.origin):
                raise ArtifactError(f"task module {ref!r} has no source file to record; pass the path of a .py file")
            path = Path(spec.origin).resolve()
        try:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as e:
            raise ArtifactError(f"cannot read task module {path} ({e.strerror}); pass the path of a .py file") from None
        files.append({"module": ref, "path": str(path), "sha256": digest})
    return files


def load_recorded_task_modules(recorded, given=(), where: str = "the checkpoint") -> tuple[str, ...]:
    """Load the user's task modules that data (or a checkpoint's data contract) ``recorded``
    (:func:`task_module_files`), each file checked against its sha256, or ``given`` instead (files or
    module names, loaded as they are); returns the references loaded, for worker processes."""
    if given:
        refs = tuple(task_module_ref(str(g)) for g in given)
        load_task_modules(refs)
        return refs
    refs = []
    for m in recorded or ():
        path = Path(m["path"])
        if not path.is_file():
            raise ArtifactError(f"{where} was trained on the tasks of {path}, which does not exist here; "
                                f"pass --task-module FILE with that task code")
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if digest != m["sha256"]:
            raise ArtifactError(f"task module {path} has changed since the data of {where} was generated (sha256 "
                                f"{m['sha256'][:12]} -> {digest[:12]}); restore it, or pass --task-module {path} "
                                "to use it as it is now")
        refs.append(str(path))
    load_task_modules(refs)
    return tuple(refs)


def task_code_error(task: str, error: BaseException) -> TaskCodeError | None:
    """A one-line error naming the file, line and method of a user's task ``task`` where ``error``
    was raised (its traceback passes through the task's own file), else None (not the user's code)."""
    cls = TASKS.get(task)
    module = sys.modules.get(cls.__module__) if cls is not None else None
    file = getattr(module, "__file__", None)
    if file is None or cls.__module__.startswith(__name__ + "."):
        return None
    frames = [f for f in traceback.extract_tb(error.__traceback__) if os.path.abspath(f.filename) == os.path.abspath(file)]
    if not frames:
        return None
    where = frames[-1]
    return TaskCodeError(f"task {task!r} of {file} line {where.lineno}, in {where.name}(): {type(error).__name__}: "
                         f"{str(error).splitlines()[0] if str(error) else ''}; fix the task and rerun")


def _import_file(path: Path) -> ModuleType:
    # a stable, unique module name per file, so loading it again returns the same classes
    name = f"peract_user_tasks.{path.stem}_{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ArtifactError(f"cannot load task module {path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as e:
        del sys.modules[name]
        raise ArtifactError(f"task module {path} failed to import ({type(e).__name__}: {e})") from None
    return module


def load_task_module(ref: str) -> tuple[str, ...]:
    """Import the task file (``my_tasks.py``) or module name ``ref`` and register its named
    ``Task`` subclasses; returns their names. ArtifactError when it cannot be imported or defines
    no task."""
    ref = str(ref)
    if _is_path(ref):
        path = Path(ref).expanduser().resolve()
        if not path.is_file():
            raise ArtifactError(f"task module {ref} does not exist; pass the path of a .py file or a module name")
        module = _import_file(path)
    else:
        try:
            module = importlib.import_module(ref)
        except Exception as e:
            raise ArtifactError(f"cannot import task module {ref!r} ({type(e).__name__}: {e}); "
                                "pass the path of a .py file or an importable module name") from None
    found = _tasks_of(module)
    if not found:
        raise ArtifactError(f"task module {ref} defines no Task subclass with a name; see docs/tasks.md")
    return register_tasks(found, f"task module {ref}")


def load_task_modules(refs) -> tuple[str, ...]:
    """:func:`load_task_module` of each of ``refs``; returns all the task names they added."""
    names: list[str] = []
    for ref in refs:
        names += load_task_module(ref)
    return tuple(names)


def _load_entry_points() -> None:
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
            found = _tasks_of(obj) if isinstance(obj, ModuleType) else \
                {obj.name: obj} if isinstance(obj, type) and issubclass(obj, Task) else {}
            if not found:
                raise ArtifactError(f"entry point {ep.name} = {ep.value} is neither a module with tasks nor a Task")
            register_tasks(found, f"entry point {ep.name} = {ep.value}")
        except Exception as e:  # a broken plugin must not take the built-in suite down with it
            warnings.warn(f"peract: skipped the {ENTRY_POINT_GROUP} entry point {ep.name} ({type(e).__name__}: {e})")


_load_entry_points()
load_task_modules(r for r in os.environ.get(TASK_MODULES_ENV, "").split(os.pathsep) if r)

__all__ = ["TASKS", "Task", "load_task_module", "load_task_modules", "register_tasks", "task_module_ref",
           "task_module_files", "task_code_error", "load_recorded_task_modules",
           "ENTRY_POINT_GROUP", "TASK_MODULES_ENV", "PAPER_TASK_ORDER", "paper_success_row", "paper_keyframes_row"]
