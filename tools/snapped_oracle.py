"""What the discrete action space itself allows: the oracle's keyframe actions (found by the keyframe
heuristic, as training sees them) snapped to voxel centres and rotation-bin centres, executed closed
loop in a fresh episode of the same seed. A policy that predicts every keyframe's voxel and bins
exactly succeeds this often (a script, not a timed test).

    python tools/snapped_oracle.py --tasks open_drawer,push_buttons,slide_block_to_color_target --voxel-size 40
    python tools/snapped_oracle.py --tasks open_drawer --voxel-size 0      # 0 = unsnapped, the reference
"""
from __future__ import annotations

import argparse

from peract_data.actions import ActionSpace, continuous, discretize
from peract_data.errors import DemoFailure, MotionError
from peract_data.keyframes import discover_keyframes
from peract_data.episodes import record_demo, seeded_episode
from peract_data.sim.world import SimConfig
from peract_data.tasks import TASKS


def keyframe_actions(task: str, seed: int, voxel_size: int) -> list[tuple]:
    ep = record_demo(task, seed, render=False)
    f = ep.frames
    space = ActionSpace(voxel_size=voxel_size) if voxel_size else None
    actions = []
    for k in discover_keyframes(f["joint_velocities"], f["gripper_open"]):
        pose, grip, ignore = f["gripper_pose"][k], f["gripper_open"][k], f["ignore_collisions"][k]
        if space is None:
            actions.append((pose[:3], pose[3:], bool(grip >= 0.5), bool(ignore >= 0.5)))
            continue
        a = discretize(pose[:3], pose[3:], grip, ignore, space)
        pos, quat = continuous(a, space)
        actions.append((pos, quat, bool(a.gripper_open), bool(a.ignore_collisions)))
    return actions


def replay(task: str, seed: int, actions: list[tuple]) -> str:
    """'success', 'not_done' (all actions ran, success check false) or the motion failure's reason."""
    with seeded_episode(task, seed, SimConfig()) as (t, _, world, executor):
        for pos, quat, grip, ignore in actions:
            try:
                executor.move_to(pos, quat, grip, ignore)
            except MotionError as e:
                return e.reason
            if t.success(world):
                return "success"
        return "not_done"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="open_drawer,push_buttons,slide_block_to_color_target", help="comma list or all")
    ap.add_argument("--voxel-size", type=int, default=40, help="grid of the snapping (0 = keep the oracle's poses)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=1000)
    args = ap.parse_args()
    names = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    for name in names:
        outcomes: dict[str, int] = {}
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            try:
                outcome = replay(name, seed, keyframe_actions(name, seed, args.voxel_size))
            except DemoFailure:
                outcome = "oracle_failed"
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
        print(f"{name:32s} voxel size {args.voxel_size or 'none':>4}: success {outcomes.get('success', 0)}/{args.seeds}  "
              f"{ {k: v for k, v in outcomes.items() if k != 'success'} or ''}", flush=True)


if __name__ == "__main__":
    main()
