"""Colour grounding of acted episodes, per task: how often the first coloured object an agent's
actions reach has the colour its goal names first (a script, not a timed test).

    python tools/grounding.py runs/suite-5k/run/eval/test/results.json --demos runs/suite/demos

For each episode of a task whose scene holds bodies named by colour (buttons, blocks, cups, jars,
holders, spokes, targets), the scene is rebuilt from the episode's seed and variation and settled
as evaluation starts it; the first action whose tool point comes within ``--radius`` (in x, y) of
such a body picks that body's colour. Beside the agent's rate it prints the oracle's, the same
measure on the training demos' waypoints (``--demos``; a task whose oracle rate is below 1 reaches
another colour first by design, e.g. stack cups' other cups), and chance (one over the coloured
bodies of the scene).
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from peract_data.demo_store import DemoReader
from peract_data.episodes import seeded_episode
from peract_data.sim.world import SimConfig
from peract_data.tasks.base import COLOR_NAMES
from peract_data.tasks.slide_block_to_color_target import TARGET_COLORS

COLOUR_WORDS = (*COLOR_NAMES, *(c for c in TARGET_COLORS if c not in COLOR_NAMES))


def body_colour(name: str) -> str | None:
    """The colour word a body's name carries (``button_red``, ``red_block_0``), or None."""
    words = name.split("_")
    return next((c for c in COLOUR_WORDS if c in words), None)


def named_colour(goal: str) -> str | None:
    """The first colour word of a goal, or None."""
    words = goal.replace(",", " ").split()
    return next((w for w in words if w in COLOUR_WORDS), None)


def coloured_bodies(task: str, seed: int, variation: int) -> dict[str, tuple[str, np.ndarray]]:
    """Every body of the episode's settled start scene whose name carries a colour: name -> (colour, xy)."""
    with seeded_episode(task, seed, SimConfig(), variation) as (_, _, world, _):
        return {n: (c, world.body_pose(n)[0][:2].copy()) for n in world.bodies if (c := body_colour(n))}


def first_reached(positions, bodies: dict, radius: float) -> str | None:
    """The colour of the first coloured body that a position of ``positions`` comes within ``radius`` of."""
    for pos in positions:
        near = [(np.linalg.norm(np.asarray(pos[:2]) - xy), c) for c, xy in bodies.values()]
        d, colour = min(near)
        if d <= radius:
            return colour
    return None


def measure(episodes, radius: float) -> dict[str, dict]:
    """``episodes``: (task, seed, variation, goal, positions); per task the counts of the measure."""
    out: dict[str, dict] = defaultdict(lambda: {"episodes": 0, "named": 0, "other": 0, "none": 0, "chance": []})
    for task, seed, variation, goal, positions in episodes:
        colour = named_colour(goal)
        if colour is None:   # no colour named: no scene to rebuild
            continue
        bodies = coloured_bodies(task, seed, variation)
        if not bodies:
            continue
        row = out[task]
        reached = first_reached(positions, bodies, radius)
        row["episodes"] += 1
        row["named" if reached == colour else "none" if reached is None else "other"] += 1
        row["chance"].append(1.0 / len({c for c, _ in bodies.values()}))
    return dict(out)


def agent_episodes(results: Path):
    r = json.loads(results.read_text())
    for e in r["per_episode"]:
        yield e["task"], e["seed"], e["variation"], e["goal"], [a["position"] for a in e["actions"]]


def oracle_episodes(demos: Path, tasks: set[str]):
    reader = DemoReader(demos)
    for i in range(reader.num_episodes):
        m = reader.episode_meta(i)
        if m["task"] in tasks:
            yield m["task"], m["seed"], m["variation"], m["goal"], reader.waypoint_array(i)[:, :3]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", type=Path, help="results.json files of peract eval")
    ap.add_argument("--demos", type=Path, help="a demos artifact: the oracle's rate on its waypoints")
    ap.add_argument("--radius", type=float, default=0.05, help="metres, in x and y")
    args = ap.parse_args()
    agents = {str(p): measure(agent_episodes(p), args.radius) for p in args.results}
    tasks = sorted({t for m in agents.values() for t in m})
    oracle = measure(oracle_episodes(args.demos, set(tasks)), args.radius) if args.demos else {}
    head = ["task", "chance", "oracle"] + [f"named / other / none: {Path(p).parent}" for p in agents]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for t in tasks:
        first = next(m[t] for m in agents.values() if t in m)
        o = oracle.get(t)
        cells = [t, f"{np.mean(first['chance']):.2f}", f"{o['named'] / o['episodes']:.2f}" if o else "—"]
        for m in agents.values():
            row = m.get(t)
            cells.append(f"{row['named'] / row['episodes']:.2f} / {row['other'] / row['episodes']:.2f} / "
                         f"{row['none'] / row['episodes']:.2f} (n={row['episodes']})" if row else "—")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
