"""Table 1 of the paper from test results: one row per method (and PerAct w/o Lang), in the paper's
order, with the paper's 10-demo row and PerAct's distance to it, from every ``results.json`` under
the folders given (a pipeline folder holds ``run/`` and ``run-<method>/``; each with ``eval/test``
and ``eval/test-nolang``). Several training seeds of one configuration get a row each and their mean.

    python tools/table1.py runs/pipeline
    python tools/table1.py runs/pipeline/run/eval/test/results.json runs/c2farm/eval/test/results.json
    python tools/table1.py runs/suite runs/suite-seed1          # two training seeds of the suite
    python tools/table1.py docs/results                         # the reported rows' compact summaries

A folder's ``*.json`` files that hold test results (the compact summaries of
``tools/compact_results.py``) count too.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from peract_model.checkpoint import read_checkpoint_meta
from stages.report import paper_table, run_identity


def find_test_results(paths: list[str]) -> list[dict]:
    """The test-split results.json files at or under ``paths``."""
    found = []
    for p in map(Path, paths):
        files = [p] if p.is_file() else sorted(p.glob("**/eval/test*/results.json")) + sorted(p.glob("*.json"))
        for f in files:
            r = json.loads(f.read_text())
            if not {"per_task", "config"} <= set(r):
                continue
            if "config_id" not in r.get("run", {}):   # written before results named their training configuration
                r["run"] = run_identity(read_checkpoint_meta(f.parent / r["checkpoint"]))   # read off the checkpoint
            found.append(r)
    return [r for r in found if r["config"].get("split") == "test"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", help="results.json files or folders holding them")
    args = ap.parse_args(argv)
    results = find_test_results(args.paths)
    if not results:
        raise SystemExit(f"no test results.json under {', '.join(args.paths)}; run peract eval --split test first")
    episodes = sorted({r["config"]["episodes"] for r in results})
    print(f"test success (%), {'/'.join(map(str, episodes))} episodes per task\n")
    print(paper_table(results, paper=True))


if __name__ == "__main__":
    main()
