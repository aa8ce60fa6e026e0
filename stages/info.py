"""``info``: describe any peract output.

``info(path)`` returns a dict. For an artifact (a folder with a manifest: demos, keyframes,
voxels) the manifest's common fields plus what the kind's handler adds (``INFO_HANDLERS``), read
with the library's readers. The training and evaluation outputs have no manifest; they are told
apart by their files (``OUTPUT_HANDLERS``):

- ``run`` (``peract train --out RUN``: ``checkpoints/``, ``train_config.json``): steps done, the
  checkpoints, last and best, validation scores, data contract, train config, shards;
- ``checkpoint`` (``RUN/checkpoints/step-*``, ``RUN/best``, ``.../last``: ``checkpoint.json``):
  step, parameters, metrics at that step, model and train config, data contract;
- ``evaluation`` (``peract eval --checkpoint``: ``results.json``): per-task success, episodes,
  wall time, checkpoint, split;
- ``validation`` (``RUN/eval/val``: ``step-*.json``): mean success per checkpoint, the best.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any, Callable

from peract_data.dataset import STORE as VOXELS_STORE, VoxelShards
from peract_data.demo_store import ZARR_NAME, DemoReader, demos_summary
from peract_data.errors import ArtifactError
from peract_data.keyframes import STORE as KEYFRAMES_STORE, KeyframeSet, format_keyframe_summary
from peract_data.storage import MANIFEST_NAME, disk_bytes, read_manifest, verify_store
from peract_model.checkpoint import load_optimizer_state, load_weights, resolve_checkpoint, verify_checkpoint

__all__ = ["info", "format_info"]

InfoHandler = Callable[[Path, dict, bool], dict]
INFO_HANDLERS: dict[str, InfoHandler] = {}
TextFormatter = Callable[[dict], list[str]]
TEXT_FORMATTERS: dict[str, TextFormatter] = {}


def register_info(kind: str, formatter: TextFormatter | None = None):
    """Decorator: ``handler(path, manifest, verify) -> dict`` of kind-specific fields."""
    def deco(fn: InfoHandler) -> InfoHandler:
        INFO_HANDLERS[kind] = fn
        if formatter is not None:
            TEXT_FORMATTERS[kind] = formatter
        return fn
    return deco


def info(path: str | os.PathLike, *, verify: bool = False) -> dict:
    """Describe the output at ``path`` (an artifact, a run, a checkpoint, an evaluation folder).
    ``verify=True`` also reads every chunk of an artifact (checksums)."""
    path = Path(path)
    kind = output_kind(path)
    if kind is not None:
        d = {"path": str(path), "kind": kind, **OUTPUT_HANDLERS[kind][0](path), "bytes": disk_bytes(path)}
        if kind in ("run", "checkpoint"):
            d["verified"] = _verify_checkpoints(path, kind) if verify else "not verified (pass --verify)"
        return d
    manifest = read_manifest(path)
    d: dict[str, Any] = {
        "path": str(path),
        "kind": manifest["kind"],
        "schema_version": manifest["schema_version"],
        "content_id": manifest["content_id"],
        "created_by": manifest["created_by"],
        "config": manifest["config"],
        "inputs": manifest["inputs"],
        "bytes": disk_bytes(path),
    }
    handler = INFO_HANDLERS.get(manifest["kind"])
    if handler is not None:
        d.update(handler(path, manifest, verify))
    else:
        d["summary"] = manifest["summary"]
        if verify:  # a kind without a handler: every zarr store it holds
            for store in sorted(path.glob("*.zarr")):
                verify_store(store, deep=True)
    return d


def _demos_info(path: Path, manifest: dict, verify: bool) -> dict:
    if verify:
        verify_store(path / ZARR_NAME, deep=True)
    r = DemoReader(path, verify=True)
    s = demos_summary(r)
    gen = manifest.get("summary", {}).get("tasks", {})
    for t, d in s["tasks"].items():
        for k in ("attempts", "failures", "retries"):
            if k in gen.get(t, {}):
                d[k] = gen[t][k]
    seeds = r.meta["seed"]
    return {
        "episodes": s["episodes"],
        "frames": s["frames"],
        "tasks": s["tasks"],
        "cameras": list(r.cameras),
        "image_size": r.image_size,
        "split": r.attrs.get("split", manifest["config"].get("split")),
        "shard": r.attrs.get("shard", manifest["config"].get("shard")),
        "seeds": [int(seeds.min()), int(seeds.max())] if len(seeds) else [],
        "arrays": {n: {"dtype": dt, "shape": ["N", *shape]} for n, (dt, shape) in r.specs.items()},
        "verified": "all chunks decoded, checksums ok" if verify else "chunk files present",
    }


def _demos_text(d: dict) -> list[str]:
    lines = [f"episodes: {d['episodes']}  frames: {d['frames']}  split: {d['split']}  "
             f"shard: {d['shard'][0]}/{d['shard'][1]}" if d.get("shard") else f"episodes: {d['episodes']}  frames: {d['frames']}",
             f"cameras: {', '.join(d['cameras'])}  image size: {d['image_size']}x{d['image_size']}",
             f"seeds: {d['seeds'][0]}..{d['seeds'][1]}" if d["seeds"] else "seeds: -",
             f"check: {d.get('verified', '-')}"]
    width = max([4] + [len(t) for t in d["tasks"]])
    lines.append(f"{'task':<{width}}  {'episodes':>8}  {'frames':>7}  variations (episodes)")
    for t, td in d["tasks"].items():
        var = ", ".join(f"{v}:{vd['episodes']}" for v, vd in td["variations"].items()) or "-"
        lines.append(f"{t:<{width}}  {td['episodes']:>8}  {td['frames']:>7}  {var}")
    return lines


register_info("demos", _demos_text)(_demos_info)


def _keyframes_info(path: Path, manifest: dict, verify: bool) -> dict:
    if verify:
        verify_store(path / KEYFRAMES_STORE, deep=True)
    kf = KeyframeSet(path)
    return {"episodes": kf.num_episodes, "samples": len(kf.samples["episode"]),
            "matched_episodes": int(kf.match.sum()), "tasks": manifest["summary"]["tasks"],
            "verified": "all chunks decoded, checksums ok" if verify else "chunk files present"}


def _keyframe_table(d: dict) -> list[str]:
    return format_keyframe_summary({"summary": d}).splitlines()


def _keyframes_text(d: dict) -> list[str]:
    return [f"episodes: {d['episodes']}  samples: {d['samples']}  keyframes match waypoints: "
            f"{d['matched_episodes']}/{d['episodes']}", f"check: {d['verified']}", *_keyframe_table(d)]


register_info("keyframes", _keyframes_text)(_keyframes_info)


def _voxels_info(path: Path, manifest: dict, verify: bool) -> dict:
    if verify:
        verify_store(path / VOXELS_STORE, deep=True)
    attrs = VoxelShards(path).attrs
    s = manifest["summary"]
    return {
        "samples": s["samples"], "voxel_size": attrs.get("voxel_size"), "tasks": s["tasks"],
        "goals": attrs.get("goals", []), "language_encoder": attrs.get("language_encoder"),
        "language_dim": attrs.get("language_dim"), "scene_bounds": attrs.get("scene_bounds"),
        "bytes_per_sample": s["bytes_per_sample"], "dense_bytes_per_sample": s["dense_bytes_per_sample"],
        "occupancy": s["occupancy"], "augmentation": s["augmentation"],
        "verified": "all chunks decoded, checksums ok" if verify else "chunk files present",
    }


def _voxels_text(d: dict) -> list[str]:
    lines = [f"samples: {d['samples']}  voxels: {d['voxel_size']}^3  language: {d['language_encoder']} "
             f"({d['language_dim']}-d, {len(d['goals'])} goals)",
             f"bytes/sample: {d['bytes_per_sample']:.0f} on disk vs {d['dense_bytes_per_sample']} dense  "
             f"occupancy: {100 * d['occupancy']['mean']:.2f} %",
             f"check: {d.get('verified', '-')}"]
    width = max([4] + [len(t) for t in d["tasks"]])
    lines.append(f"{'task':<{width}}  {'samples':>7}  {'pairs':>5}  {'demo-aug':>8}  {'copies':>6}")
    for t, td in d["tasks"].items():
        lines.append(f"{t:<{width}}  {td['samples']:>7}  {td['keyframe_pairs']:>5}  {td['demo_augmented']:>8}  "
                     f"{td['augmented_copies']:>6}")
    return lines


register_info("voxels", _voxels_text)(_voxels_info)


# ------------------------------------------------------------------------------------------------
# Outputs without a manifest: training runs, checkpoints, evaluation and validation folders
# ------------------------------------------------------------------------------------------------

CHECKPOINT_JSON = "checkpoint.json"   # peract_model.checkpoint's names, without importing torch
RUN_CONFIG = "train_config.json"
RESULTS = "results.json"


def output_kind(path: Path) -> str | None:
    """``run``, ``checkpoint``, ``evaluation`` or ``validation`` for those outputs, else None (an
    artifact, or not a peract output: ``read_manifest`` says which)."""
    if not path.is_dir() or (path / MANIFEST_NAME).exists():
        return None
    if (path / CHECKPOINT_JSON).is_file():
        return "checkpoint"
    if (path / "checkpoints").is_dir() or (path / RUN_CONFIG).is_file():
        return "run"
    if (path / RESULTS).is_file():
        return "evaluation"
    if any(path.glob("step-*.json")):
        return "validation"
    return None


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path} is unreadable ({type(e).__name__}: {e}); it is damaged") from None


def _parameters(weights: Path) -> int | None:
    """Parameter count of a safetensors file, from its header (no tensor is read)."""
    try:
        with open(weights, "rb") as f:
            n = struct.unpack("<Q", f.read(8))[0]
            header = json.loads(f.read(n))
    except (OSError, ValueError, struct.error):
        return None
    total = 0
    for name, t in header.items():
        if name != "__metadata__":
            count = 1
            for d in t["shape"]:
                count *= int(d)
            total += count
    return total


def _metrics_brief(m: dict | None) -> dict:
    keys = ("loss", "loss_trans", "loss_trans_coarse", "loss_rot", "loss_grip", "loss_collide", "acc_trans_1vox",
            "acc_trans_coarse_1vox", "acc_rot", "acc_grip", "acc_collide", "lr")
    return {k: m[k] for k in keys if m and k in m}


def _checkpoint_info(path: Path) -> dict:
    meta = _read_json(path / CHECKPOINT_JSON)
    real = path.resolve()
    run = real.parent.parent if real.parent.name == "checkpoints" else None
    return {"step": int(meta["step"]), "checkpoint": real.name, "run": str(run) if run else None,
            "parameters": _parameters(path / "model.safetensors"), "metrics": _metrics_brief(meta.get("metrics")),
            "train_config": meta.get("train_config", {}), "model_config": meta.get("model_config", {}),
            "data_contract": meta.get("data_contract", {}), "shards": meta.get("shards", {}),
            "world_size": meta.get("world_size", 1), "checksums": _checksums(meta)}


def _checksums(meta: dict) -> str:
    """Which integrity layout a checkpoint.json has (``peract_model.checkpoint.has_checksums``)."""
    if isinstance(meta.get("files"), dict):
        return "sha256 of each file recorded"
    if "run_id" in meta:
        return "its files' sha256 were removed: loaders refuse it"
    return "older layout (before 2026-12-18): no sha256 of its files, loaded unverified"


def _verify_checkpoints(path: Path, kind: str) -> str:
    """Check what every loader checks, for the checkpoint at ``path`` or every checkpoint of the
    run (and its last and best links): metadata, links, sha256, and that the tensors load."""

    if kind == "checkpoint":
        ckpts = [path]
    else:
        ckpts = sorted(p for p in (path / "checkpoints").glob("step-*") if (p / CHECKPOINT_JSON).is_file())
        ckpts += [link for link in (path / "checkpoints" / "last", path / "best") if link.exists() or link.is_symlink()]
    for c in ckpts:
        ckpt = verify_checkpoint(resolve_checkpoint(c) if c.is_symlink() else c)
        load_weights(ckpt)
        load_optimizer_state(ckpt)
    return f"{len(ckpts)} checkpoint(s) and link(s): metadata, sha256 and tensors ok"


def _val_scores(folder: Path) -> dict[str, float]:
    out = {}
    for p in sorted(folder.glob("step-*.json")):
        try:
            out[p.stem] = float(_read_json(p)["aggregated"]["mean_success_rate"])
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _run_info(path: Path) -> dict:
    cfg = _read_json(path / RUN_CONFIG) if (path / RUN_CONFIG).is_file() else {}
    ckpt_root = path / "checkpoints"
    steps = sorted(p.name for p in ckpt_root.glob("step-*") if (p / CHECKPOINT_JSON).is_file()) \
        if ckpt_root.is_dir() else []
    last = best = None
    if (ckpt_root / "last" / CHECKPOINT_JSON).is_file():
        m = _read_json(ckpt_root / "last" / CHECKPOINT_JSON)
        last = {"checkpoint": (ckpt_root / "last").resolve().name, "step": int(m["step"]),
                "metrics": _metrics_brief(m.get("metrics"))}
        cfg = {**{k: m[k] for k in ("model_config", "data_contract", "train_config", "shards") if k in m}, **cfg}
    validation = {}
    eval_root = path / "eval"
    if eval_root.is_dir():
        for split in sorted(p for p in eval_root.iterdir() if p.is_dir()):
            scores = _val_scores(split)
            if scores:
                validation[split.name] = scores
    if (path / "best" / CHECKPOINT_JSON).is_file():
        name = (path / "best").resolve().name
        best = {"checkpoint": name, "step": int(_read_json(path / "best" / CHECKPOINT_JSON)["step"]),
                "validation": {s: v[name] for s, v in validation.items() if name in v}}
    tests = {}
    if eval_root.is_dir():
        for p in sorted(eval_root.glob(f"*/{RESULTS}")):
            r = _read_json(p)
            tests[p.parent.name] = {"step": r.get("step"), "mean_success_rate": r["aggregated"]["mean_success_rate"],
                                    "episodes": r["aggregated"]["episodes"]}
    metrics = path / "metrics.jsonl"
    rows = sum(1 for line in open(metrics) if line.strip()) if metrics.is_file() else 0
    train_config = cfg.get("train_config", {})
    return {"steps_done": last["step"] if last else 0, "iterations": train_config.get("iterations"),
            "metrics_rows": rows, "checkpoints": steps, "last": last, "best": best, "validation": validation,
            "tests": tests, "train_config": train_config, "model_config": cfg.get("model_config", {}),
            "data_contract": cfg.get("data_contract", {}), "shards": cfg.get("shards", {}),
            "world_size": cfg.get("world_size", 1),
            "files": [n for n in ("metrics.jsonl", "loss.png", "tensorboard") if (path / n).exists()]}


def _evaluation_info(path: Path) -> dict:
    r = _read_json(path / RESULTS)
    cfg = r.get("config", {})
    per_task = {t: {k: v.get(k) for k in ("success_rate", "successes", "episodes", "mean_steps", "mean_wall_s",
                                          "failure_reasons")} for t, v in r["per_task"].items()}
    episodes = r.get("per_episode", [])
    return {"checkpoint": r.get("checkpoint"), "step": r.get("step"), "split": cfg.get("split"),
            "no_language": cfg.get("no_language", False), "episode_length": cfg.get("episode_length"),
            "device": cfg.get("device"), "per_task": per_task,
            "mean_success_rate": r["aggregated"]["mean_success_rate"], "episodes": r["aggregated"]["episodes"],
            "wall_s": r.get("wall_s"), "episode_wall_s": [e.get("wall_s") for e in episodes],
            "recording": r.get("recording"), "files": sorted(p.name for p in path.iterdir() if not p.name.startswith("."))}


def _validation_info(path: Path) -> dict:
    scores = _val_scores(path)
    best = max(scores, key=lambda n: (scores[n], n)) if scores else None
    return {"split": path.name, "scores": scores, "best": best,
            "plot": "success_vs_step.png" if (path / "success_vs_step.png").exists() else None}


def _contract_line(c: dict) -> str:
    if not c:
        return "data contract: -"
    return (f"data contract: {c.get('voxel_size')}^3 voxels, {len(c.get('cameras', []))} cameras at "
            f"{c.get('image_size')} px, {c.get('language_encoder')} language ({c.get('language_dim')}-d), "
            f"episode length {c.get('episode_length')}, tasks {', '.join(c.get('tasks', []))}")


def _config_line(name: str, cfg: dict) -> str:
    return f"{name}: " + (", ".join(f"{k}={v}" for k, v in sorted(cfg.items())) if cfg else "-")


def _metrics_text(m: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in m.items()) if m else "-"


def _run_text(d: dict) -> list[str]:
    last, best = d["last"], d["best"]
    lines = [f"steps done: {d['steps_done']} of {d['iterations']}  ({d['metrics_rows']} metrics rows; "
             f"{len(d['checkpoints'])} checkpoint(s): {', '.join(d['checkpoints']) or '-'})",
             f"last: {last['checkpoint']} ({_metrics_text(last['metrics'])})" if last else "last: -"]
    if best:
        val = ", ".join(f"{s} {v:.1f} %" for s, v in best["validation"].items())
        lines.append(f"best: {best['checkpoint']}" + (f" ({val})" if val else ""))
    else:
        lines.append("best: - (peract eval --run RUN marks it)")
    for split, scores in d["validation"].items():
        lines.append(f"{split}: " + ", ".join(f"{n} {v:.1f} %" for n, v in scores.items()))
    for name, t in d["tests"].items():
        lines.append(f"eval/{name}: {t['mean_success_rate']:.1f} % mean success over {t['episodes']} episodes "
                     f"(step {t['step']})")
    shards = d["shards"]
    lines += [f"shards: {shards.get('path', '-')} (content id {shards.get('content_id', '-')})  "
              f"world size: {d['world_size']}",
              _contract_line(d["data_contract"]), _config_line("train config", d["train_config"]),
              "files: " + (", ".join(d["files"]) or "-"), f"check: {d.get('verified', '-')}"]
    return lines


def _checkpoint_text(d: dict) -> list[str]:
    params = f"{d['parameters']:,} parameters" if d["parameters"] is not None else "parameters: ?"
    return [f"step {d['step']} ({d['checkpoint']}) of run {d['run'] or '-'}; {params}",
            f"metrics at this step: {_metrics_text(d['metrics'])}",
            f"shards: {d['shards'].get('path', '-')} (content id {d['shards'].get('content_id', '-')})",
            _contract_line(d["data_contract"]), _config_line("train config", d["train_config"]),
            f"integrity: {d['checksums']}", f"check: {d.get('verified', '-')}"]


def _evaluation_text(d: dict) -> list[str]:
    walls = [w for w in d["episode_wall_s"] if w is not None]
    wall = (f"{d['wall_s']:.1f} s in total" if d.get("wall_s") is not None else "wall time: -") +         (f", {sum(walls) / len(walls):.1f} s per episode" if walls else "")
    lines = [f"checkpoint {d['checkpoint']} (step {d['step']}), split {d['split']}"
             f"{', without language' if d['no_language'] else ''}, device {d['device'] or '-'}",
             f"mean success {d['mean_success_rate']:.1f} % over {d['episodes']} episodes; {wall}"]
    width = max([4] + [len(t) for t in d["per_task"]])
    lines.append(f"{'task':<{width}}  {'success':>7}  {'episodes':>8}  {'steps':>5}  {'wall s':>6}  failures")
    for t, v in d["per_task"].items():
        fails = ", ".join(f"{k} {n}" for k, n in (v.get("failure_reasons") or {}).items()) or "-"
        w = v.get("mean_wall_s")
        lines.append(f"{t:<{width}}  {v['success_rate']:>6.1f}%  {v['episodes']:>8}  {v['mean_steps']:>5}  "
                     f"{'-' if w is None else format(w, '6.1f'):>6}  {fails}")
    if d.get("recording"):
        lines.append(f"recording: {d['recording']['path']} ({d['recording']['bytes'] / 1e6:.1f} MB)")
    return lines


def _validation_text(d: dict) -> list[str]:
    lines = [f"{n}: {v:.1f} % mean success" + ("  <- best" if n == d["best"] else "") for n, v in d["scores"].items()]
    return lines + ([f"plot: {d['plot']}"] if d["plot"] else [])


OUTPUT_HANDLERS: dict[str, tuple[Callable[[Path], dict], TextFormatter]] = {
    "run": (_run_info, _run_text), "checkpoint": (_checkpoint_info, _checkpoint_text),
    "evaluation": (_evaluation_info, _evaluation_text), "validation": (_validation_info, _validation_text),
}
_OUTPUT_TITLES = {"run": "training run", "checkpoint": "checkpoint", "evaluation": "evaluation results",
                  "validation": "validation results"}


def format_info(d: dict) -> str:
    """Human-readable text for ``peract info``."""
    if d["kind"] in OUTPUT_HANDLERS:
        return "\n".join([f"{d['path']}: {_OUTPUT_TITLES[d['kind']]}, {d['bytes'] / 1e6:.1f} MB",
                          *OUTPUT_HANDLERS[d["kind"]][1](d)])
    mb = d["bytes"] / 1e6
    lines = [f"{d['path']}: {d['kind']} artifact (schema {d['schema_version']}), content id {d['content_id']}, "
             f"{d['created_by']}, {mb:.1f} MB"]
    if d.get("inputs"):
        lines.append("inputs: " + ", ".join(f"{k}={v}" for k, v in d["inputs"].items()))
    fmt = TEXT_FORMATTERS.get(d["kind"])
    if fmt is not None:
        lines += fmt(d)
    elif "summary" in d:
        lines += [f"{k}: {v}" for k, v in d["summary"].items()]
    return "\n".join(lines)

