"""``frames``: the training samples of the baselines (Image-BC, C2F-ARM-BC) from the same demos and
keyframes artifacts as ``voxelize``.

    extract_frames("runs/demos", "runs/keyframes", "runs/frames", FramesConfig(cameras=("front",)))

For every sample of the keyframes artifact this stage stores what ``voxelize`` computes except the
voxel grid: the input frame's camera images (RGB, metric depth, K, T; once per distinct input
frame), the proprioception (``peract_data.observation``), and the target keyframe's continuous pose,
rotation bins, gripper and collide flags. Each baseline builds its input from the images when it
draws a batch (Image-BC: one camera's RGB and point map; C2F-ARM-BC: both voxel levels), so one
artifact serves every baseline and no grid size is baked in. Layout: docs/data-format.md.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from peract_data.actions import ROTATION_BINS, ROTATION_CONVENTION, ActionSpace, quaternion_to_rotation_bins
from peract_data.dataset import RaggedArrayWriter
from peract_data.demo_store import robot_visual_meshes_of, task_modules_of
from peract_data.errors import ArtifactError, option_int
from peract_data.frames import (FORMAT, IMAGE_SHARD, KIND, MASK_ARRAY, SAMPLE_COLUMNS, SCHEMA_VERSION, STORE,
                                 image_arrays)
from peract_data.geometry import quat_normalize
from peract_data.keyframes import open_samples
from peract_data.language import encode_unique, stage_encoder
from peract_data.observation import EPISODE_LENGTH, PROPRIO_FIELDS, proprio_vector
from peract_data.scene import SCENE_BOUNDS
from peract_data.storage import (atomic_artifact, check_output, code_version, create_array, make_manifest, open_group,
                                 verify_store, write_manifest)

COLOUR_SWAP_STREAM = 0xC0105
"""Seeds a demo's colour permutations apart from every other stream drawn from its seed."""

__all__ = ["FramesConfig", "extract_frames", "format_frames_summary"]



@dataclass(frozen=True)
class FramesConfig:
    """Settings of the ``frames`` stage (the baselines' training samples)."""

    cameras: tuple[str, ...] = ()
    """Cameras whose images are kept (empty = every camera of the demos; Image-BC reads one, C2F-ARM-BC all)."""
    language_encoder: str = "minilm"
    """Language encoder for the goals, as voxelize's (minilm, hash, hash:DIM, clip:PATH)."""
    episode_length: int = EPISODE_LENGTH
    """Action budget used to normalise the proprio time, as voxelize's."""
    masks: bool = False
    """Also keep each camera's segmentation mask (PyBullet body ids, ``peract_data.scene.TABLE_BODY``...):
    which points belong to which body, for augmentations that move or recolour one object."""
    colour_swaps: int = 0
    """Per demo of a task whose goal names colours (``Task.goal_colours``), this many replays under
    random permutations of its palette (``peract_data.sim.colour_swap``): their samples join the demo's,
    the same actions with other colours painted and named."""

    def validated(self) -> "FramesConfig":
        option_int(self.episode_length, "episode length", 2)
        option_int(self.colour_swaps, "--colour-swaps", 0)
        if not isinstance(self.language_encoder, str) or not self.language_encoder.strip():
            raise ArtifactError("--language-encoder must be a name (minilm, hash, hash:DIM or clip:PATH)")
        return FramesConfig(cameras=tuple(self.cameras), language_encoder=self.language_encoder.strip(),
                            episode_length=int(self.episode_length), masks=bool(self.masks),
                            colour_swaps=int(self.colour_swaps))


def _episode_samples(reader, kf, e: int, rows: np.ndarray, episode_length: int) -> dict:
    """Sample columns (less frame_row and the per-episode ids) of episode ``e``'s keyframe samples."""
    low = reader.episode_frames(e, names=["gripper_open", "finger_positions", "gripper_pose", "ignore_collisions"])
    frames, targets = kf.samples["frame"][rows], kf.samples["target"][rows]
    n_frames = len(low["gripper_open"])
    if len(frames) and max(frames.max(), targets.max()) >= n_frames:
        raise ArtifactError(f"keyframes refer to frame {int(max(frames.max(), targets.max()))} of episode {e}, "
                            f"which has {n_frames} frames: rerun peract keyframe on these demos")
    keyframes = np.asarray(kf.keyframes(e), np.int64)
    space = ActionSpace(rotation_bins=ROTATION_BINS)
    n = len(rows)
    cols = {name: np.zeros((n,) + shape, dtype) for name, (dtype, shape) in SAMPLE_COLUMNS.items()}
    for s, (f, tgt) in enumerate(zip(frames.tolist(), targets.tolist())):
        step = int(np.searchsorted(keyframes, tgt))  # keyframes before the target = actions already taken
        pose = np.asarray(low["gripper_pose"][tgt], np.float64)
        quat = quat_normalize(pose[3:])
        quat = -quat if quat[3] < 0 else quat
        cols["proprio"][s] = proprio_vector(low["gripper_open"][f], low["finger_positions"][f], step, episode_length)
        cols["keyframe_step"][s] = step
        cols["rotation"][s] = quaternion_to_rotation_bins(quat, space)
        cols["gripper_open"][s] = int(low["gripper_open"][tgt])
        cols["ignore_collisions"][s] = int(low["ignore_collisions"][tgt])
        cols["target_pose"][s] = np.concatenate([pose[:3], quat])
    cols["frame"], cols["target_frame"] = frames, targets
    cols["kind"], cols["source"] = kf.samples["kind"][rows], rows
    return cols


def _colour_swap_plan(reader, demos_manifest: dict, episodes: list[int], swaps: int) -> dict[int, list[dict]]:
    """Episode -> its ``swaps`` colour permutations and their goals (tasks without ``goal_colours``
    get none), each drawn from the episode's seed; refuses demos it cannot replay."""
    if not swaps:
        return {}
    from peract_data.sim.colour_swap import colour_permutation, swap_goal_colours  # noqa: PLC0415 - the simulator
    from peract_data.tasks import TASKS  # noqa: PLC0415 - the simulator

    cfg = demos_manifest.get("config", {})
    if "sim" not in cfg:   # the generate stage records the simulator's settings for its own recorder alone
        raise ArtifactError(f"--colour-swaps replays the oracle, but these demos were not recorded by peract generate's "
                            f"simulator (recorder {cfg.get('recorder')!r}); regenerate them with the default recorder "
                            f"or drop --colour-swaps")
    plan: dict[int, list[dict]] = {}
    for e in episodes:
        meta = reader.episode_meta(e)
        palette = TASKS[meta["task"]].goal_colours if meta["task"] in TASKS else None
        if palette is None:
            continue
        perms = [colour_permutation(palette, meta["goal"], np.random.default_rng([meta["seed"], k, COLOUR_SWAP_STREAM]))
                 for k in range(swaps)]
        plan[e] = [{"colours": perm, "goal": swap_goal_colours(meta["goal"], perm)} for perm in perms]
    return plan


def _replayed_images(meta: dict, stored_joints: np.ndarray, sim, colours: dict, frames: np.ndarray,
                     names: list[str]) -> dict[str, np.ndarray]:
    """The images ``names`` at ``frames`` of the episode ``meta`` (``DemoReader.episode_meta``)
    replayed under ``sim`` with ``colours``; refuses a replay whose arm moved otherwise than the
    stored demo's ``stored_joints``."""
    from peract_data.episodes import record_demo  # noqa: PLC0415 - the simulator

    e = meta["episode"]
    ep = record_demo(meta["task"], meta["seed"], sim.image_size, sim_config=sim, variation=meta["variation"],
                     colours=colours, render_only=frames.tolist())
    if not np.array_equal(ep.frames["joint_positions"], stored_joints):
        raise ArtifactError(f"episode {e} ({meta['task']} seed {meta['seed']}) replays differently from its stored "
                            "demo (another simulator build or task code?); regenerate the demos or drop --colour-swaps")
    return {name: ep.frames[name][frames] for name in names}


def extract_frames(demos: str | os.PathLike, keyframes: str | os.PathLike, out: str | os.PathLike,
                   config: FramesConfig = FramesConfig(), *, overwrite: bool = False) -> dict:
    """Write the frames artifact of every sample of ``keyframes`` (extracted from ``demos``) to
    ``out``; returns its manifest. Every check happens before anything is written."""
    config = config.validated()
    demos_manifest, kf_manifest, reader, kf = open_samples(demos, keyframes, out)
    cameras = config.cameras or tuple(reader.cameras)
    unknown = [c for c in cameras if c not in reader.cameras]
    if unknown:
        raise ArtifactError(f"--cameras {','.join(unknown)}: the demos have {', '.join(reader.cameras)}")
    if config.masks and any(f"{c}_{MASK_ARRAY}" not in reader.specs for c in cameras):
        raise ArtifactError(f"--masks: the demos {demos} hold no segmentation masks; generate them with masks "
                            f"(peract generate records them) or drop --masks")
    out_path = check_output(out, overwrite=overwrite)
    ep = np.asarray(kf.samples["episode"], np.int64)
    swaps = _colour_swap_plan(reader, demos_manifest, np.unique(ep).tolist(), config.colour_swaps)
    swapped = [s for e in sorted(swaps) for s in swaps[e]]
    encoder = stage_encoder(config.language_encoder)
    goals, tokens, mask, pooled, goal_index = encode_unique(list(reader.goals) + [s["goal"] for s in swapped], encoder)
    for swap, index in zip(swapped, goal_index[len(reader.goals):].tolist()):
        swap["lang_index"] = index
    goal_index = goal_index[:len(reader.goals)]
    if swaps:
        from peract_data.sim.world import SimConfig  # noqa: PLC0415 - the simulator

        sim = SimConfig(**demos_manifest["config"]["sim"])
    robot_meshes = robot_visual_meshes_of(demos_manifest)
    settings = asdict(config)
    if not config.masks:   # only then: frames without masks keep their config (and content id)
        del settings["masks"]
    if not config.colour_swaps:   # likewise
        del settings["colour_swaps"]
    resolved = {**settings, "cameras": list(cameras), "scene_bounds": list(SCENE_BOUNDS),
                "robot_visual_meshes": robot_meshes, "rotation_bins": ROTATION_BINS,
                "rotation_convention": ROTATION_CONVENTION, "language_dim": int(encoder.dim),
                "proprio": list(PROPRIO_FIELDS)}
    task_modules = task_modules_of(demos_manifest)
    if task_modules:   # only then: the suite's own data keeps its config (and content id)
        resolved["task_modules"] = task_modules
    inputs = {"demos": demos_manifest["content_id"], "keyframes": kf_manifest["content_id"]}
    H = reader.image_size
    specs = {"rgb": ("uint8", (H, H, 3)), "depth": ("float32", (H, H)), "intrinsics": ("float64", (3, 3)),
             "extrinsics": ("float64", (4, 4)), MASK_ARRAY: ("int16", (H, H))}

    with atomic_artifact(out_path, overwrite=overwrite) as tmp:
        g = open_group(Path(tmp) / STORE, "w-")
        ig = g.create_group("images")
        writers = {f"{c}_{n}": RaggedArrayWriter(ig, f"{c}_{n}", specs[n][0], specs[n][1], 1, IMAGE_SHARD)
                   for c in cameras for n in image_arrays(config.masks)}
        parts: dict[str, list] = {name: [] for name in SAMPLE_COLUMNS}
        n_rows = 0
        for e in np.unique(ep).tolist():
            rows = np.flatnonzero(ep == e)
            cols = _episode_samples(reader, kf, e, rows, config.episode_length)
            unique, inverse = np.unique(cols["frame"], return_inverse=True)
            images = reader.read_frames(int(reader.episode_starts[e]) + unique, names=list(writers))
            for name, w in writers.items():
                w.append(images[name])
            cols["frame_row"] = n_rows + inverse.astype(np.int64)
            n_rows += len(unique)
            cols["task"][:] = reader.meta["task_index"][e]
            cols["variation"][:] = reader.meta["variation"][e]
            cols["lang_index"][:] = goal_index[e]
            cols["episode"][:] = e
            for name in SAMPLE_COLUMNS:
                parts[name].append(cols[name])
            if e in swaps:
                meta = reader.episode_meta(e)
                stored_joints = reader.episode_frames(e, names=["joint_positions"])["joint_positions"]
            for swap in swaps.get(e, []):
                images = _replayed_images(meta, stored_joints, sim, swap["colours"], unique, list(writers))
                for name, w in writers.items():
                    w.append(images[name])
                rows_of_swap = {name: col.copy() for name, col in cols.items()}
                rows_of_swap["frame_row"] = n_rows + inverse.astype(np.int64)
                rows_of_swap["lang_index"][:] = swap["lang_index"]
                n_rows += len(unique)
                for name in SAMPLE_COLUMNS:
                    parts[name].append(rows_of_swap[name])
        for w in writers.values():
            w.close()
        S = int(sum(len(p) for p in parts["frame_row"]))
        sg = g.create_group("samples")
        columns = {}
        for name, (dtype, shape) in SAMPLE_COLUMNS.items():
            arr = np.concatenate(parts[name]).astype(dtype, copy=False)
            columns[name] = arr
            create_array(sg, name, shape=arr.shape, dtype=arr.dtype, chunks=(max(1, S),) + shape)[...] = arr
        lg = g.create_group("language")
        for name, arr in (("tokens", tokens.astype(np.float32)), ("mask", mask.astype(bool)),
                          ("pooled", pooled.astype(np.float32))):
            create_array(lg, name, shape=arr.shape, dtype=arr.dtype, chunks=(max(len(goals), 1),) + arr.shape[1:])[...] = arr
        g.update_attributes({
            "format": FORMAT, "schema_version": SCHEMA_VERSION, "scene_bounds": list(SCENE_BOUNDS),
            "tasks": list(reader.tasks), "cameras": list(cameras), "image_size": int(H),
            "robot_visual_meshes": robot_meshes, "goals": list(goals), "language_encoder": encoder.name,
            "language_dim": int(encoder.dim), "max_tokens": int(encoder.max_tokens), "rotation_bins": ROTATION_BINS,
            "rotation_convention": ROTATION_CONVENTION, "proprio": list(PROPRIO_FIELDS),
            "episode_length": config.episode_length, "num_samples": S, "num_frames": n_rows,
            **({"masks": True} if config.masks else {}),
            **({"task_modules": task_modules} if task_modules else {}),
        })
        verify_store(Path(tmp) / STORE)
        per_task = {t: {"samples": int((columns["task"] == i).sum()),
                        "episodes": int(len(np.unique(columns["episode"][columns["task"] == i])))}
                    for i, t in enumerate(reader.tasks)}
        summary = {"samples": S, "frames": n_rows, "cameras": list(cameras), "image_size": int(H), "tasks": per_task}
        if config.colour_swaps:
            summary["colour_swapped_episodes"] = len(swaps)
        manifest = make_manifest(KIND, resolved, schema_version=SCHEMA_VERSION, inputs=inputs, summary=summary,
                                 version=code_version(), store=Path(tmp) / STORE)
        write_manifest(tmp, manifest)
    return manifest


def format_frames_summary(manifest: dict, out: str | os.PathLike | None = None) -> str:
    s = manifest["summary"]
    head = f"wrote {s['samples']} samples ({s['frames']} distinct input frames)" + (f" to {out}" if out else "")
    lines = [f"{head}, cameras {', '.join(s['cameras'])} at {s['image_size']} px, content id {manifest['content_id']}"]
    lines += [f"  {t}: {d['samples']} samples from {d['episodes']} episodes" for t, d in s["tasks"].items()]
    return "\n".join(lines)
