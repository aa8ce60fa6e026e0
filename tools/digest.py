"""Digests of what a change must leave as it is, for a refactor's before/after evidence.

    python tools/digest.py runs/a/demos runs/a/run runs/a/run/eval/test/results.json > before.json
    (the same on the changed code's outputs) > after.json; diff before.json after.json

An artifact folder (``manifest.json``) gives its content id and a sha256 of every zarr array's data and
attributes; a run folder (``checkpoints/``) the sha256 of each checkpoint's weights and of its metrics
rows without their wall times; a ``results.json`` the sha256 of its per-step actions and the successes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import zarr
from safetensors.numpy import load_file

TIMES = ("step_time", "data_time", "wall_s")


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _group(g, prefix: str = "") -> dict:
    out = {f"{prefix}@attrs": _sha(json.dumps(dict(g.attrs), sort_keys=True, default=str).encode())}
    for name, a in g.arrays():
        arr = np.ascontiguousarray(a[...])
        out[prefix + name] = _sha(arr.tobytes() + f"{arr.dtype}{arr.shape}".encode())
    for name, sub in g.groups():
        out.update(_group(sub, f"{prefix}{name}/"))
    return out


def artifact_digest(folder: Path) -> dict:
    manifest = json.loads((folder / "manifest.json").read_text())
    return {"content_id": manifest["content_id"],
            **{store.name: _group(zarr.open_group(str(store), mode="r")) for store in sorted(folder.glob("*.zarr"))}}


def run_digest(run: Path) -> dict:
    out = {}
    for ckpt in sorted((run / "checkpoints").glob("step-*")):
        weights = load_file(str(ckpt / "model.safetensors"))
        out[ckpt.name] = _sha(b"".join(k.encode() + np.ascontiguousarray(weights[k]).tobytes() for k in sorted(weights)))
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    out["metrics"] = _sha(json.dumps([{k: v for k, v in r.items() if k not in TIMES} for r in rows],
                                     sort_keys=True).encode())
    return out


def results_digest(path: Path) -> dict:
    episodes = json.loads(path.read_text())["per_episode"]
    actions = [[{k: v for k, v in a.items() if k not in TIMES} for a in e["actions"]] for e in episodes]
    return {"actions": _sha(json.dumps(actions, sort_keys=True).encode()), "n_actions": sum(map(len, actions)),
            "success": [e["success"] for e in episodes]}


def digest(path: Path) -> dict:
    if path.is_file():
        return results_digest(path)
    if (path / "manifest.json").is_file():
        return artifact_digest(path)
    if (path / "checkpoints").is_dir():
        return run_digest(path)
    raise SystemExit(f"{path}: not an artifact folder, a run folder or a results.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    args = ap.parse_args()
    print(json.dumps({str(p): digest(p) for p in args.paths}, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
