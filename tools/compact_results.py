"""A reported row's test result as a compact summary for ``docs/results/`` (~14 kB for the suite, committed):
``results.json`` without its episodes (their per-step actions), keeping ``method``, ``step``,
``run`` (``config_id``, ``seed``, ...), ``config``, ``per_task`` (with the per-variation rates) and
``aggregated``, plus ``training``: the samples seen and the training samples per second, read off
the run's checkpoint and ``metrics.jsonl`` when they are at hand. ``tools/table1.py docs/results``
rebuilds Table 1 from these files.

    python tools/compact_results.py runs/suite-rvt/run/eval/test/results.json --out docs/results/suite_rvt-seed0.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from peract_data.storage import write_atomic

KEPT = ("method", "step", "run", "config", "per_task", "aggregated", "wall_s")
"""The fields of results.json a compact summary keeps (``per_episode`` and the checkpoint path go)."""


def checkpoint_of(results_file: Path, results: dict) -> tuple[Path, dict | None]:
    """The evaluated checkpoint's folder and its checkpoint.json (None where the run is gone)."""
    ckpt = (results_file.parent / results.get("checkpoint", "")).resolve()
    meta_file = ckpt / "checkpoint.json"
    return ckpt, json.loads(meta_file.read_text()) if meta_file.exists() else None


def training_figures(ckpt: Path, meta: dict) -> dict:
    """``samples_seen`` (steps x batch x ranks) and ``samples_per_s`` over the logged step and data
    times of the checkpoint's run (checkpoint writes excluded), from its checkpoint.json ``meta``."""
    train = meta.get("train_config", {})
    samples = int(meta["step"]) * int(train.get("batch_size", 0)) * int(meta.get("world_size", 1))
    out = {"samples_seen": samples, "batch_size": train.get("batch_size"), "steps": meta["step"]}
    metrics = ckpt.parent.parent / "metrics.jsonl"
    if metrics.exists():
        rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
        rows = [r for r in rows if r.get("step", 0) <= int(meta["step"]) and "step_time" in r]
        seconds = sum(r["step_time"] + r.get("data_time", 0.0) for r in rows)
        if rows and seconds > 0:
            per_step = samples / int(meta["step"])
            out |= {"train_s": round(seconds, 1), "samples_per_s": round(len(rows) * per_step / seconds, 2)}
    return out


def compact(results_file: Path) -> dict:
    results = json.loads(results_file.read_text())
    missing = [k for k in ("method", "run", "config", "per_task", "aggregated") if k not in results]
    if missing:
        raise SystemExit(f"{results_file} is not a peract eval results.json (no {', '.join(missing)})")
    if results["config"].get("split") != "test":
        raise SystemExit(f"{results_file} is a {results['config'].get('split')} result; docs/results holds test results")
    out = {k: results[k] for k in KEPT if k in results}
    ckpt, meta = checkpoint_of(results_file, results)
    if meta is not None:
        if "model" not in out["run"]:   # evaluated before results named the model preset
            out["run"] = {**out["run"], "model": meta.get("train_config", {}).get("model")}
        out["training"] = training_figures(ckpt, meta)
    return out


def to_text(summary: dict) -> str:
    """JSON with a line per field and per task: small, and a task's change is a one-line diff."""
    def line(v):
        return json.dumps(v, sort_keys=True, separators=(",", ":"))

    fields = []
    for k in sorted(summary):
        if k == "per_task":
            tasks = ",\n".join(f"  {json.dumps(t)}:{line(v)}" for t, v in sorted(summary[k].items()))
            fields.append(f' "per_task":{{\n{tasks}\n }}')
        else:
            fields.append(f" {json.dumps(k)}:{line(summary[k])}")
    return "{\n" + ",\n".join(fields) + "\n}\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", help="a test results.json")
    ap.add_argument("--out", required=True, help="the compact summary to write (e.g. docs/results/NAME.json)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        raise SystemExit(f"{out} exists; remove it first or choose another --out")
    text = to_text(compact(Path(args.results)))
    write_atomic(out, text)
    print(f"wrote {out} ({len(text) / 1024:.1f} kB)", file=sys.stderr)


if __name__ == "__main__":
    main()
