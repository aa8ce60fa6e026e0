"""Reporting of evaluation results (``results.json``): Table 1 of the paper (tasks as columns in the
paper's order, success % in cells, the paper's 10-demo row and the distance to it), the success per
variation and the ``results.md`` of a test run, and the validation curve (success against the
training step); used by ``eval``, the pipeline and ``tools/table1.py``.

A shared module of ``stages`` (like ``pipeline``, named as such in ``tests/test_pipeline.py``), not a
stage, and it imports none: not in the library, which never imports ``peract_model`` (the methods'
titles and Table 1 order, the training settings that identify a run).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from peract_data.storage import atomic_file, canonical_sha256

__all__ = ["results_table", "variation_table", "results_markdown", "run_identity",
           "mean_of_results", "paper_table", "validation_figure", "plot_validation"]

def results_table(results: dict, name: str = "PerAct (peract)", *more: tuple[str, dict], paper: bool = False) -> str:
    """Markdown table laid out like the paper's Table 1: tasks as columns in the paper's order, success
    % in cells; one row per (name, results), ``results`` first and then each of ``more`` (same tasks);
    ``paper`` adds the paper's 10-demo row and the distance of ``results`` to it."""
    return _table([(name, results), *more], distance_of=0 if paper else None)


def _table(rows: Sequence[tuple[str, dict]], distance_of: int | None) -> str:
    """Table 1's layout of ``rows``; ``distance_of``: the row whose distance to the paper's 10-demo row
    is added under that row (a task the paper does not report reads "-" and is left out of the means)."""
    from peract_data.tasks import paper_success_row  # noqa: PLC0415 - the task registry imports the simulator

    paper = paper_success_row()       # PerAct's success (%) per task in Table 1, 10 demos, in its column order
    order = list(paper)
    tasks = sorted(rows[0][1]["per_task"], key=lambda t: order.index(t) if t in order else len(order))
    lines = ["| Method | " + " | ".join(t.replace("_", " ") for t in tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
    for row_name, row in rows:
        lines.append(f"| {row_name} | " + " | ".join(f"{row['per_task'][t]['success_rate']:.0f}" for t in tasks)
                     + f" | {row['aggregated']['mean_success_rate']:.1f} |")
    if distance_of is not None:
        known = [t for t in tasks if t in paper]
        name, ours = rows[distance_of][0], {t: rows[distance_of][1]["per_task"][t]["success_rate"] for t in known}
        paper_mean = f"{np.mean([paper[t] for t in known]):.1f}" if known else "-"
        gap_mean = f"{np.mean([ours[t] - paper[t] for t in known]):+.1f}" if known else "-"
        lines.append("| paper, 10 demos | " + " | ".join(str(paper.get(t, "-")) for t in tasks)
                     + f" | {paper_mean} |")
        lines.append(f"| {name} − paper | " + " | ".join(f"{ours[t] - paper[t]:+.0f}" if t in ours else "-"
                                                       for t in tasks)
                     + f" | {gap_mean} |")
    return "\n".join(lines) + "\n"


def variation_table(results: dict) -> str:
    """Success (%) per variation of every task: one line a task, ``variation: rate (episodes)``."""
    lines = []
    for t, d in results["per_task"].items():
        per_variation = sorted(d.get("per_variation", {}).items(), key=lambda vx: int(vx[0]))   # JSON keys are strings
        cells = ", ".join(f"{v}: {x['success_rate']:.0f} ({x['episodes']})" for v, x in per_variation)
        lines.append(f"- {t}: {cells}")
    return "\n".join(lines) + "\n"


def run_identity(meta: dict) -> dict:
    """Which training run a results file evaluated (from its checkpoint's metadata): ``run_id``,
    ``seed``, ``iterations``, ``model`` (the method's preset) and ``config_id``, a hash of the training settings but the seed and
    those that only say where it ran (``peract_model.checkpoint.training_settings``), so that tables tell
    training seeds of one configuration from other configurations."""
    from peract_model.checkpoint import training_settings  # noqa: PLC0415 - imports torch: only when asked

    train = dict(meta.get("train_config", {}))
    settings = {k: v for k, v in training_settings(train, meta.get("model_config", {})).items() if k != "seed"}
    config_id = canonical_sha256(settings)[:12] if train else None
    return {"run_id": meta.get("run_id"), "seed": train.get("seed"), "iterations": train.get("iterations"),
            "model": train.get("model"), "config_id": config_id}


def mean_of_results(results: Sequence[dict]) -> dict:
    """Per-task and mean success rates averaged over ``results`` (several training seeds of one
    configuration, same tasks and test episodes), shaped as a results dict for :func:`_table`."""
    tasks = results[0]["per_task"]
    per_task = {t: {"success_rate": float(np.mean([r["per_task"][t]["success_rate"] for r in results]))} for t in tasks}
    mean = float(np.mean([r["aggregated"]["mean_success_rate"] for r in results]))
    return {**results[0], "per_task": per_task, "aggregated": {"mean_success_rate": mean}}


def paper_table(results: Sequence[dict], paper: bool = False) -> str:
    """One Table 1 of several ``results.json`` (same tasks), rows in the paper's order: Image-BC (CNN),
    Image-BC (ViT), C2F-ARM-BC, PerAct w/o Lang, PerAct; each named by its method. Several training
    seeds of one configuration (``run.config_id``) get a row a seed and one for their mean; several
    configurations of one method are told apart by their model presets, else their steps, else their
    config ids. ``paper`` adds the
    paper's 10-demo row and PerAct's distance to it (to the last PerAct configuration's seed mean; the
    last row's when there is no PerAct)."""
    from peract_model.registry import PAPER_ORDER, method_title  # noqa: PLC0415 - imports torch: only when asked

    def run(r):
        return r.get("run") or {}

    def model_of(r):
        return run(r).get("model") or "?"

    def rank(r):
        m = r.get("method", "peract")
        order = PAPER_ORDER.index(m) if m in PAPER_ORDER else len(PAPER_ORDER)
        return (order, not r["config"].get("no_language", False), run(r).get("iterations") or 0,
                str(run(r).get("config_id")), str(run(r).get("seed")))

    groups: dict[tuple, list[dict]] = {}
    for r in sorted(results, key=rank):
        groups.setdefault(rank(r)[:4], []).append(r)
    configs_of: dict[tuple, list[tuple]] = {}
    for key in groups:
        configs_of.setdefault(key[:2], []).append(key)
    named, peract = [], None
    for key, group in groups.items():
        title = method_title(group[0].get("method", "peract"), not key[1])
        siblings = configs_of[key[:2]]
        if len(siblings) > 1:
            models = {model_of(groups[k][0]) for k in siblings}
            steps = {k[2] for k in siblings}
            if len(models) == len(siblings):
                title += f" `{model_of(group[0])}`"
            else:
                title += f", {key[2]} steps" if len(steps) == len(siblings) else f", config {key[3]}"
        if len(group) > 1:
            named += [(f"{title}, seed {run(r).get('seed')}", r) for r in group]
            named.append((f"{title}, mean of {len(group)} seeds", mean_of_results(group)))
        else:
            named.append((title, group[0]))
        if group[0].get("method", "peract") == "peract" and key[1]:
            peract = len(named) - 1
    return _table(named, distance_of=(peract if peract is not None else len(named) - 1) if paper else None)


def results_markdown(results: dict, name: str) -> str:
    """The ``results.md`` of one evaluation: its Table 1 row (named ``name``) and the success per variation."""
    config = results["config"]
    return (f"# {config['split']} success (%), {config['episodes']} episodes per task, step {results['step']}\n\n"
            + results_table(results, name) + "\nPer variation (success %, episodes):\n\n" + variation_table(results))


def validation_figure(scores: dict[str, float], per_task: dict[str, dict[str, float]] | None = None,
                      best: str | None = None, title: str = ""):
    """Success (%) against the training step: the mean over tasks (bold) and one curve per task,
    the best checkpoint marked; returns the matplotlib figure."""
    import matplotlib  # noqa: PLC0415 - only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.ticker import MaxNLocator  # noqa: PLC0415

    names = sorted(scores, key=lambda k: int(k.split("-")[1]))
    steps = [int(k.split("-")[1]) for k in names]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    tasks = sorted({t for v in (per_task or {}).values() for t in v})
    for i, t in enumerate(tasks):
        ax.plot(steps, [per_task[n].get(t, np.nan) for n in names], marker=".", lw=1, alpha=0.8, color=f"C{i + 1}",
                label=t.replace("_", " "))
    ax.plot(steps, [scores[n] for n in names], marker="o", lw=2.5, color="C0", label="mean over tasks")
    if best in scores:
        b = int(best.split("-")[1])
        ax.axvline(b, color="0.5", ls="--", lw=1)
        ax.annotate(f"best: step {b}, {scores[best]:.0f} %", (b, scores[best]), textcoords="offset points",
                    xytext=(6, 6), fontsize=8)
    ax.set_xlabel("training step (checkpoint)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(title or "Validation success")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    return fig


def plot_validation(scores: dict[str, float], png: Path, *, per_task: dict[str, dict[str, float]] | None = None,
                    best: str | None = None, title: str = "") -> None:
    """Draw :func:`validation_figure` into ``png`` (replaced atomically)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 - only for the figure

    fig = validation_figure(scores, per_task, best, title)
    try:
        with atomic_file(png) as tmp:
            fig.savefig(tmp, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
