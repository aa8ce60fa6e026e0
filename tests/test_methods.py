"""The method is the unit: one package per method, a registry, a one-way model layer, and one
converter for the checkpoints of earlier layouts (real ones, written by the code of 2026-12-22)."""
import ast
import json
from pathlib import Path

import pytest
import torch

from peract_model.checkpoint import RESUME_FREE_FIELDS, read_checkpoint_meta, training_settings, upgrade_meta
from peract_model.losses import Targets
from peract_model.optim import Optimizer
from peract_model.registry import METHODS, get_method, load_model

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "peract_model"
OLD = Path(__file__).parent / "data" / "checkpoints-2026-12-22"
"""checkpoint.json files of the layout before the method configs carried their targets and optimiser:
a smoke-recipe PerAct run (with its weights), and the default recipe's c2farm_bc and image_bc_vit runs."""


def _imports(path: Path) -> set[str]:
    """The peract_model modules ``path`` imports, at module level or in a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.startswith("peract_model") and _module_file(n) is not None}
    return out


def _module_file(name: str) -> Path | None:
    parts = name.split(".")
    for candidate in (ROOT.joinpath(*parts).with_suffix(".py"), ROOT.joinpath(*parts, "__init__.py")):
        if candidate.is_file():
            return candidate
    return None


def test_the_model_layer_has_no_import_circle():
    files = {p: ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
             for p in MODEL.rglob("*.py")}
    graph = {mod: {m for m in _imports(p) if m != mod} for p, mod in files.items()}
    state: dict[str, int] = {}

    def visit(mod, stack):
        if state.get(mod) == 1:
            raise AssertionError(f"import circle: {' -> '.join(stack[stack.index(mod):] + [mod])}")
        if state.get(mod) == 2 or mod not in graph:
            return
        state[mod] = 1
        for dep in sorted(graph[mod]):
            visit(dep, stack + [mod])
        state[mod] = 2

    for mod in sorted(graph):
        visit(mod, [])


def test_every_method_is_one_package_with_a_config_and_a_modeling_module():
    for name, method in METHODS.items():
        module = type(method).__module__                     # peract_model.<package>.modeling
        package, leaf = module.rsplit(".", 1)
        assert leaf == "modeling" and package.count(".") == 1, name
        assert (ROOT / package.replace(".", "/") / "config.py").is_file(), name
        assert method.config_class.__module__ == f"{package}.config", name
        for preset, cfg in method.presets.items():
            assert isinstance(cfg, method.config_class) and cfg.validate() is cfg, (name, preset)
            assert type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg, (name, preset)
            assert isinstance(cfg.optimizer, Optimizer), (name, preset)


def test_an_old_peract_checkpoint_loads_and_acts_as_it_did():
    meta = read_checkpoint_meta(OLD / "peract_smoke")
    assert "lr" not in meta["train_config"] and meta["model_config"]["optimizer"] == {
        "lr": 5e-4, "lr_schedule": "constant", "weight_decay": 1e-6}
    model, meta = load_model(OLD / "peract_smoke")
    cfg = model.cfg
    assert cfg.targets == Targets() and cfg.optimizer == Optimizer()
    assert cfg == get_method("peract").model_config("smoke", meta["data_contract"])   # today's smoke preset
    torch.manual_seed(0)
    n = cfg.voxel_size
    out = model(torch.rand(1, 10, n, n, n), torch.rand(1, 4) * 2 - 1, torch.randn(1, 5, cfg.lang_dim),
                torch.ones(1, 5, dtype=torch.bool))
    # the sums the code of 2026-12-22 printed for the same input (fp32; other CPU kinds round differently)
    sums = {k: float(v.detach().double().sum()) for k, v in out.items()}
    assert sums == pytest.approx({"trans": -5288.4683, "rot": -4.2368, "grip": -0.0305, "collide": -0.0285},
                                 rel=1e-3, abs=1e-3)
    assert int(out["trans"].flatten().argmax()) == 1367


@pytest.mark.parametrize("folder,method", [("c2farm_cpu", "c2farm_bc"), ("image_bc_vit_cpu", "image_bc_vit")])
def test_old_baseline_checkpoints_convert_to_todays_cpu_presets(folder, method):
    """The default recipe trained them with its lr, schedule and targets: today's cpu presets carry the
    same, so the converted config is the one a new run builds, and the run's settings hash the same."""
    old = json.loads((OLD / folder / "checkpoint.json").read_text())
    meta = upgrade_meta(old)
    m = get_method(method)
    assert m.config_from_dict(meta["model_config"]) == m.model_config("cpu", meta["data_contract"])
    flat_before = {k: v for k, v in old["train_config"].items() if k not in RESUME_FREE_FIELDS}
    if method == "image_bc_vit":        # it has no targets: they were never part of what it computes
        flat_before = {k: v for k, v in flat_before.items()
                       if k not in ("trans_label_sigma", "rot_label_sigma", "subvoxel_targets")}
    assert training_settings(meta["train_config"], meta["model_config"]) == flat_before
    assert upgrade_meta(meta) == meta                    # today's layout is left as it is
