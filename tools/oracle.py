"""Oracle success rate and keyframe agreement per task (no rendering, so it is quick).

    python tools/oracle.py --tasks all --seeds 20
    python tools/oracle.py --tasks all --seeds 20 --first-seed 100

For each seed: record the oracle's demo (low-dimensional state only), run the keyframe heuristic
on it and compare with the oracle's waypoints (one to one, tool position within 1 cm).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from peract_data.errors import DemoFailure
from peract_data.keyframes import discover_keyframes
from peract_data.episodes import record_demo
from peract_data.tasks import TASKS


def keyframes_match(episode) -> bool:
    f = episode.frames
    kf = discover_keyframes(f["joint_velocities"], f["gripper_open"])
    wp = np.array([w.position for w in episode.waypoints])
    return len(kf) == len(wp) and bool(np.all(np.linalg.norm(f["gripper_pose"][kf, :3] - wp, axis=1) <= 0.01))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    names = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    print(f"{'task':32s} {'success':>9s} {'kf match':>9s} {'kf/ep':>6s} {'frames/ep':>9s} {'s/ep':>6s}")
    for name in names:
        ok = match = 0
        kfs, frames, failures = [], [], {}
        t0 = time.perf_counter()
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        for seed in seeds:
            try:
                ep = record_demo(name, seed, render=False)
            except DemoFailure as e:
                failures[e.reason] = failures.get(e.reason, 0) + 1
                if args.verbose:
                    print(f"  seed {seed}: {e.reason}: {e}")
                continue
            ok += 1
            m = keyframes_match(ep)
            match += m
            kfs.append(len(discover_keyframes(ep.frames["joint_velocities"], ep.frames["gripper_open"])))
            frames.append(ep.num_frames)
            if args.verbose and not m:
                print(f"  seed {seed}: keyframes {kfs[-1]} vs waypoints {len(ep.waypoints)}")
        dt = (time.perf_counter() - t0) / len(seeds)
        print(f"{name:32s} {ok:4d}/{len(seeds):<4d} {match:4d}/{ok:<4d} {np.mean(kfs) if kfs else 0:6.1f} "
              f"{np.mean(frames) if frames else 0:9.1f} {dt:6.2f}  {failures if failures else ''}")


if __name__ == "__main__":
    main()
