"""The data layer's architecture as tests: the data never imports the model; the simulator never
imports the tasks built on it; and outside the simulator and the tasks nothing in the data layer
imports pybullet, so voxels, actions, augmentation and the datasets load without it. Imports are
read from the source (function-level ones included) like ``test_no_stage_imports_another``."""
from __future__ import annotations

import ast
import functools
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "peract_data"
SIMULATOR = ("peract_data.sim", "peract_data.tasks", "peract_data.episodes")
"""What runs the simulator: the PyBullet world, the tasks on it, and their seeded episodes."""


def _name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _file(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _under(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _module_level(tree: ast.Module):
    """The nodes that run when the module is imported: everything outside function bodies."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        yield node
        todo.extend(ast.iter_child_nodes(node))


@functools.lru_cache(maxsize=None)
def imports(module: str, module_level_only: bool = False) -> frozenset[str]:
    """Modules that ``module`` imports (``from a import b`` counts ``a`` and ``a.b``), relative
    imports resolved; with ``module_level_only`` those outside function bodies only."""
    path = _file(module)
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in _module_level(tree) if module_level_only else ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return frozenset(found)


def imported_closure(module: str, module_level_only: bool = False) -> dict[str, str]:
    """Every module that importing ``module`` imports, directly or through the project's modules:
    ``{imported: the project module whose source imports it}``."""
    seen: dict[str, str] = {}
    visited, todo = {module}, [module]
    while todo:
        current = todo.pop()
        for name in imports(current, module_level_only):
            parts = name.split(".")
            for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
                sub = ".".join(parts[:i])
                seen.setdefault(sub, current)
                if sub not in visited and _file(sub) is not None:
                    visited.add(sub)
                    todo.append(sub)
    return seen


def _modules(where: Path = DATA) -> list[str]:
    return sorted(_name(p) for p in where.rglob("*.py"))


def test_data_never_imports_the_model():
    for module in _modules():
        bad = sorted(n for n in imports(module) if _under(n, ("peract_model", "stages", "peract_cli")))
        assert not bad, f"{module} imports {bad}: the data layer sits below the model, the stages and the CLI"


def test_simulator_never_imports_the_tasks():
    for module in _modules(DATA / "sim"):
        closure = imported_closure(module)
        bad = sorted(n for n in closure if _under(n, ("peract_data.tasks", "peract_data.episodes")))
        assert not bad, f"{module} imports {bad[0]} (through {closure[bad[0]]}): the tasks are built on the simulator"


def test_only_the_simulator_imports_pybullet():
    """Outside the simulator nothing imports pybullet, nor the simulator at module level (a
    function may, when it runs an episode)."""
    for module in _modules():
        if _under(module, SIMULATOR):
            continue
        direct = sorted(n for n in imports(module) if _under(n, ("pybullet", "pybullet_data")))
        assert not direct, f"{module} imports {direct}"
        closure = imported_closure(module, module_level_only=True)
        bad = sorted(n for n in closure if _under(n, SIMULATOR + ("pybullet",)))
        assert not bad, f"importing {module} imports {bad[0]} (through {closure[bad[0]]})"


def test_data_modules_load_without_pybullet():
    """Importing every data module outside the simulator leaves pybullet (and the model) unloaded."""
    modules = [m for m in _modules() if not _under(m, SIMULATOR)]
    assert {"peract_data.voxels", "peract_data.actions", "peract_data.augmentation", "peract_data.dataset",
            "peract_data.scene"} <= set(modules)
    code = ("import importlib, sys\n"
            f"for m in {modules!r}:\n"
            "    importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'peract_model')"
            " or m.startswith(('peract_data.sim', 'peract_data.tasks'))))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
