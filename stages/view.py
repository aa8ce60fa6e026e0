"""``view``: a Rerun recording of one demo episode or one training sample (an ``.rrd`` file, a
spawned viewer, a running viewer, or several of them). ``view_artifact`` picks by manifest kind:
``demos`` -> :func:`view_demos`, ``voxels`` (``peract voxelize``) -> :func:`view_sample`.

Demos. On the ``frame`` timeline (``frame`` = index of the frame within the episode, 0 … T-1), every
recorded frame logs (entity paths in ``peract_data.visualize``):

* ``world/cameras/<name>``: ``Transform3D`` (camera-to-world, OpenCV axes) + ``Pinhole`` (K);
  logged again only when the pose changes (the wrist camera: every frame). ``.../rgb``: ``Image``;
  ``.../depth``: ``DepthImage`` in metres (far-plane pixels = 0, i.e. nothing seen).
* ``world/points``: the four cameras' ``depth_to_points`` fused, coloured by RGB, inside
  ``SCENE_BOUNDS``.
* ``world/gripper``: tool-point pose (``Transform3D`` + ``TransformAxes3D``);
  ``world/trajectory``: ``LineStrips3D`` of the tool positions up to this frame.
* ``robot/joints/<i>`` (i = 0…6) and ``robot/gripper_open``: ``Scalars``.
* with keyframes: ``events`` ``TextLog`` at each keyframe, ``world/keyframes/next``: the pose of the
  next keyframe (the action a PerAct sample of this frame would be trained to predict).

Static: ``world`` (z up), ``world/scene_bounds`` (wire box), ``goal`` (``TextDocument``),
``world/waypoints`` (the oracle's waypoints from ``meta/waypoints``), ``world/keyframes`` (keyframe
tool positions, with ``--keyframes``).

Voxels (one sample, on the ``sample`` timeline at the sample's index): ``world/voxels`` (occupied
voxels, ``Boxes3D`` coloured by their mean RGB), ``world/target/voxel`` (target voxel, wire box),
``world/target/pose`` (continuous target pose), ``world/target/discrete`` (the pose decoded from the
discrete action: voxel centre + rotation-bin centres); static ``world``, ``world/scene_bounds``,
``goal`` (task, goal, ids, target, proprio). ``augmented``: the training-time SE(3) augmentation
of ``VoxelShards.batch`` applied first.

With a checkpoint (``peract view --checkpoint CKPT SHARDS --sample i``), the model runs on the
sample (the same batch; with ``--augmented`` the augmented one) and, at the same time point:
``world/q_map`` (the ``top_k`` most probable voxels of the translation Q-map under the softmax over
all V³ voxels, solid boxes 0.6 of a cell coloured viridis from 0 to the highest probability, the
probabilities as an ``AnyValues`` column ``probability``), ``world/prediction/voxel`` (the argmax
voxel, cyan wire box) and ``world/prediction/pose`` (the predicted pose: voxel centre + bin-centre
rotation) beside ``world/target/…``; ``q/rotation/x|y|z`` (roll, pitch, yaw: one bar per bin),
``q/gripper`` (bars: closed, open), ``q/collide`` (bars: avoid, ignore collisions) as ``BarChart`` of
softmax probabilities; ``q/summary`` (``TextDocument``: prediction vs target). The checkpoint's data
contract must match the shards' (``check_contract``).

Evaluation (``peract eval --checkpoint CKPT --record out.rrd``, :class:`EvalRecording`): each
episode under ``episodes/<task>/<i>/`` (i = episode index within the task, as in results.json) on
the ``step`` timeline (action index 0 … steps-1); the ``eval_step`` timeline counts steps over the
whole recording. Per step: ``.../world/cameras/<name>`` (pose + pinhole) and ``.../rgb`` (the four
cameras the agent saw), ``.../world/voxels`` (the voxelized observation), ``.../world/q_map``,
``.../world/prediction/voxel|pose`` (the commanded action), ``.../world/actions`` (line through the
commanded positions so far), ``.../q/rotation/x|y|z``, ``.../q/gripper``, ``.../q/collide``,
``.../events`` (``TextLog``: the action; a motion error at its step; success / failure at the last
step). Static: ``.../world``, ``.../world/scene_bounds``, ``.../goal`` (goal, seed, variation, outcome).

The ``.rrd`` is written through ``peract_data.storage.atomic_file`` (a temporary sibling, renamed
when complete); nothing is written when an input is wrong. An existing file is refused unless ``overwrite``.
"""
from __future__ import annotations

import contextlib
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from peract_data.actions import ROTATION_BINS, ActionSpace, DiscreteAction, continuous
from peract_data.augmentation import AugmentConfig
from peract_data.dataset import VoxelShards, check_contract, voxels_contract
from peract_data.demo_store import DemoReader
from peract_data.errors import ArtifactError
from peract_data.keyframes import discover_keyframes, open_keyframes
from peract_data.scene import SCENE_BOUNDS
from peract_data.storage import atomic_file, check_no_overlap, read_manifest
from peract_data.voxels import CH_OCC, CH_RGB
from peract_model.checkpoint import read_checkpoint_meta, resolve_checkpoint
from peract_model.registry import load_policy

RERUN_PIN = "rerun-sdk==0.41.*"


@dataclass(frozen=True)
class ViewConfig:
    episode: int = 0
    """Episode index: in the whole store, or among ``task``'s episodes when ``task`` is given."""
    task: str | None = None
    images: bool = True
    """Log the RGB and depth images of every camera (most of the file's size)."""
    points: bool = True
    """Log the fused point cloud."""
    point_stride: int = 1
    """Keep every n-th pixel per image axis in the point cloud (n² fewer points)."""
    point_radius: float = 0.004
    """Metres."""

    def validated(self) -> "ViewConfig":
        if self.point_stride < 1:
            raise ArtifactError(f"point stride must be >= 1, got {self.point_stride}")
        if self.point_radius <= 0:
            raise ArtifactError(f"point radius must be > 0, got {self.point_radius}")
        return self


def _require_rerun():
    try:
        import rerun  # noqa: F401, PLC0415
    except ImportError:
        raise ArtifactError(f"the viewer needs the Rerun SDK: pip install '{RERUN_PIN}'") from None
    from peract_data import visualize  # noqa: PLC0415 - imports rerun

    return visualize


def resolve_episode(reader: DemoReader, episode: int, task: str | None) -> int:
    """Global episode index of ``episode`` (counted within ``task`` when given); ArtifactError if
    the task is unknown or the index is out of range."""
    if task is not None:
        if task not in reader.tasks:
            raise ArtifactError(f"task {task!r} is not in {reader.path}; it holds {', '.join(reader.tasks)}")
        ids = [i for i, t in enumerate(reader.episode_tasks) if t == task]
        where = f"task {task!r} has {len(ids)} episode(s) in {reader.path}"
    else:
        ids = list(range(reader.num_episodes))
        where = f"{reader.path} holds {len(ids)} episode(s)"
    if not ids:
        raise ArtifactError(f"{where}; nothing to view")
    if not 0 <= episode < len(ids):
        raise ArtifactError(f"episode {episode} out of range: {where} (0 … {len(ids) - 1})")
    return ids[episode]


def default_rrd_path(demos: str | os.PathLike, reader: DemoReader, episode: int) -> Path:
    """``<artifact name>-<task>-ep<i>.rrd`` in the current directory (i = global episode index)."""
    name = Path(demos).resolve()
    if name.name.endswith(".zarr"):
        name = name.parent
    task = reader.episode_meta(episode)["task"]
    return Path(f"{name.name}-{task}-ep{episode}.rrd")


def _check_rrd_out(save: str | os.PathLike, overwrite: bool, inputs: dict | None = None) -> Path:
    """The .rrd path, checked before any work: a file name, not inside an input artifact
    (``inputs``: {what: path}), in a folder that exists and can be written."""
    out = Path(save)
    if out.suffix != ".rrd":
        raise ArtifactError(f"{out}: the recording file must end in .rrd")
    if out.is_dir():
        raise ArtifactError(f"{out} is a folder; give a file name ending in .rrd")
    if out.exists() and not overwrite:
        raise ArtifactError(f"{out} already exists; pass --overwrite to replace it")
    if not out.parent.exists():
        raise ArtifactError(f"{out.parent} does not exist; create it first")
    check_no_overlap(out, inputs or {}, option="--save")
    probe = out.with_name(f".{out.name}.probe-{os.getpid()}-{secrets.token_hex(4)}")
    try:  # a read-only filesystem would only fail once everything is logged
        probe.touch()
        probe.unlink()
    except OSError as e:
        raise ArtifactError(f"cannot write {out}: {e.strerror or e}; choose a writable folder for the .rrd") from None
    return out


def _open_keyframes(keyframes: str | os.PathLike, reader: DemoReader):

    kf = open_keyframes(keyframes)
    demos_id = reader.manifest["content_id"] if reader.manifest else None
    if demos_id is not None and kf.demos_content_id != demos_id:
        raise ArtifactError(f"{keyframes} was extracted from other demos (content id {kf.demos_content_id}, "
                            f"these are {demos_id}); run `peract keyframe` on these demos")
    if kf.num_episodes != reader.num_episodes:
        raise ArtifactError(f"{keyframes} has {kf.num_episodes} episodes, the demos {reader.num_episodes}; "
                            "run `peract keyframe` on these demos")
    return kf


def view_demos(demos: str | os.PathLike, *, save: str | os.PathLike | None = None, spawn: bool = False,
               connect: str | None = None, keyframes: str | os.PathLike | None = None,
               config: ViewConfig = ViewConfig(), overwrite: bool = False) -> dict:
    """Log one episode of a demos artifact to Rerun: to ``save`` (an .rrd path), a spawned viewer
    (``spawn``) and/or a running one (``connect``: ``host:port`` or a ``rerun+http://…/proxy`` URL).
    With none of the three, writes :func:`default_rrd_path`. Returns a summary dict."""
    config = config.validated()
    reader = DemoReader(demos)
    episode = resolve_episode(reader, config.episode, config.task)
    kf = _open_keyframes(keyframes, reader) if keyframes is not None else None
    if save is None and not spawn and not connect:
        save = default_rrd_path(demos, reader, episode)
    out = _check_rrd_out(save, overwrite, {"demos": demos, "keyframes": keyframes}) if save is not None else None
    viz = _require_rerun()

    meta = reader.episode_meta(episode)
    return _record(viz, lambda rec: _log_episode(rec, viz, reader, episode, meta, kf, config), out, spawn, connect)


def _record(viz, log, out: Path | None, spawn: bool, connect: str | None) -> dict:
    """Run ``log(rec)`` on a new recording sent to the sinks; the .rrd is written to a temporary
    sibling and renamed onto ``out`` only when complete. Rerun errors (an unreachable viewer, a
    viewer that cannot start) become one-line ArtifactErrors; nothing is left behind on failure."""
    with atomic_file(out) if out is not None else contextlib.nullcontext() as tmp:
        rec = viz.new_recording("peract")
        try:
            viz.attach_sinks(rec, save=tmp, spawn=spawn, connect=connect)
            summary = log(rec)
            rec.flush()
        except (RuntimeError, OSError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            if not spawn and not connect:  # only the file: no viewer to start
                raise ArtifactError(f"could not write the recording {out} ({msg}); choose a writable --save") from None
            where = f"the Rerun viewer at {viz.grpc_url(connect)}" if connect else "the spawned Rerun viewer"
            raise ArtifactError(f"could not send the recording to {where} ({msg}); "
                                "start a viewer (`rerun`) first, or drop --spawn/--connect to write an .rrd file") from None
        finally:
            rec.disconnect()  # closes the file sink (writes the footer)
    summary.update(save=str(out) if out is not None else None,
                   bytes=out.stat().st_size if out is not None else None, spawn=spawn, connect=connect)
    return summary


def _log_episode(rec, viz, reader: DemoReader, episode: int, meta: dict, kf, config: ViewConfig) -> dict:
    import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

    from peract_data.sim.cameras import DEFAULT_CAMERAS  # noqa: PLC0415 - imports the simulator

    far = {s.name: s.far for s in DEFAULT_CAMERAS}
    cams = reader.cameras
    names = ["joint_positions", "gripper_open", "gripper_pose"]
    for c in cams:
        names += [f"{c}_intrinsics", f"{c}_extrinsics"]
        if config.images or config.points:
            names += [f"{c}_rgb", f"{c}_depth"]
    fr = reader.episode_frames(episode, names)
    n = len(fr["gripper_pose"])
    size = reader.image_size
    pose = fr["gripper_pose"]
    waypoints = reader.waypoint_array(episode)
    kf_frames = np.asarray(kf.keyframes(episode), np.int64) if kf is not None else None

    rec.send_recording_name(f"{meta['task']} episode {episode}")
    viz.log_world(rec, SCENE_BOUNDS)
    rec.log(viz.GOAL, rr.TextDocument(
        f"# {meta['goal']}\n\ntask `{meta['task']}`, variation {meta['variation']}, episode {episode} "
        f"(index {meta['episode_index']} within its task), seed {meta['seed']}, {n} frames",
        media_type=rr.MediaType.MARKDOWN), static=True)
    if len(waypoints):
        labels = [f"wp{j} {'open' if w[7] > 0.5 else 'close'}{' line' if w[8] > 0.5 else ''}"
                  for j, w in enumerate(waypoints)]
        viz.log_markers(rec, viz.WAYPOINTS, waypoints[:, :3], labels, color=(0, 200, 255), radius=0.006)
    if kf_frames is not None and len(kf_frames):
        viz.log_markers(rec, viz.KEYFRAMES, pose[kf_frames, :3],
                        [f"kf{j} (frame {f})" for j, f in enumerate(kf_frames)], color=(255, 0, 255), radius=0.009)

    points_per_frame = []
    for i in range(n):
        rec.set_time("frame", sequence=i)
        if i == 0:
            rec.log(viz.EVENTS, rr.TextLog(f"goal: {meta['goal']}", level="INFO"))
        for c in cams:
            K, T = fr[f"{c}_intrinsics"][i], fr[f"{c}_extrinsics"][i]
            moved = i == 0 or not (np.array_equal(K, fr[f"{c}_intrinsics"][i - 1])
                                   and np.array_equal(T, fr[f"{c}_extrinsics"][i - 1]))
            viz.log_camera(rec, f"{viz.CAMERAS}/{c}", K, T, (size, size),
                           rgb=fr[f"{c}_rgb"][i] if config.images else None,
                           depth=fr[f"{c}_depth"][i] if config.images else None, far=far.get(c), pose=moved)
        if config.points:
            pts, cols = viz.fused_points([fr[f"{c}_depth"][i] for c in cams], [fr[f"{c}_intrinsics"][i] for c in cams],
                                         [fr[f"{c}_extrinsics"][i] for c in cams], [fr[f"{c}_rgb"][i] for c in cams],
                                         SCENE_BOUNDS, config.point_stride)
            viz.log_points(rec, viz.POINTS, pts, cols, config.point_radius)
            points_per_frame.append(len(pts))
        viz.log_pose(rec, viz.GRIPPER, pose[i])
        viz.log_trajectory(rec, viz.TRAJECTORY, pose[:i + 1, :3])
        viz.log_scalars(rec, viz.JOINTS, fr["joint_positions"][i])
        rec.log(viz.GRIPPER_OPEN, rr.Scalars(float(fr["gripper_open"][i])))
        if kf_frames is not None:
            hit = np.flatnonzero(kf_frames == i)
            if len(hit):
                rec.log(viz.EVENTS, rr.TextLog(f"keyframe kf{int(hit[0])} ({int(hit[0]) + 1} of {len(kf_frames)}) at frame {i}",
                                               level="INFO"))
            nxt = kf_frames[kf_frames > i]
            if len(nxt):
                viz.log_pose(rec, viz.NEXT_KEYFRAME, pose[nxt[0]], axis_length=0.08)
            elif i == 0 or i in kf_frames:  # no keyframe left: clear once
                rec.log(viz.NEXT_KEYFRAME, rr.Clear(recursive=False))
    return {"episode": episode, "task": meta["task"], "goal": meta["goal"], "frames": n,
            "cameras": list(cams), "image_size": size, "waypoints": int(len(waypoints)),
            "keyframes": kf_frames.tolist() if kf_frames is not None else None,
            "points_per_frame": int(np.mean(points_per_frame)) if points_per_frame else 0}


# ---------------------------------------------------------------------------------------------
# One training sample of a voxels artifact (stages.voxelize)
# ---------------------------------------------------------------------------------------------

def artifact_kind(path: str | os.PathLike) -> str:
    """The manifest kind of ``path`` (``demos`` for a bare demos.zarr store); ArtifactError if
    ``path`` is missing or not an artifact."""

    p = Path(path)
    if p.name.endswith(".zarr") and (p / "zarr.json").exists():
        return "demos"
    return read_manifest(p)["kind"]


def _check_top_k(top_k: int, option: str = "--top-k") -> int:
    if int(top_k) < 1:
        raise ArtifactError(f"{option} must be >= 1, got {top_k}")
    return int(top_k)


def load_checkpoint_for(checkpoint: str | os.PathLike, shards, what: str):
    """(PerActPolicy, checkpoint meta) of ``checkpoint``, after checking that its data contract
    matches the voxels artifact ``shards`` (a ``VoxelShards``): voxel size, scene bounds, language
    encoder, … (``check_contract``; one-line ArtifactError naming every mismatching field)."""
    ckpt = resolve_checkpoint(checkpoint)
    meta = read_checkpoint_meta(ckpt)
    check_contract(meta["data_contract"], voxels_contract(shards), what)
    policy = load_policy(ckpt, method="peract")
    return policy, {**policy.meta, "path": str(ckpt)}


def view_sample(shards: str | os.PathLike, sample: int = 0, *, augmented: bool = False, seed: int = 0,
                checkpoint: str | os.PathLike | None = None, top_k: int = 1000,
                save: str | os.PathLike | None = None, spawn: bool = False, connect: str | None = None,
                overwrite: bool = False) -> dict:
    """Log one sample of a voxels artifact: its occupied voxels (``Boxes3D`` coloured by RGB), the
    target voxel, the target gripper pose and the pose decoded from the discrete action, on the
    ``sample`` timeline. ``augmented``: apply the training-time SE(3) augmentation first
    (``VoxelShards.batch(augment=AugmentConfig(), rng=default_rng(seed))``), to check that points and
    target move together. Sinks as in :func:`view_demos` (default file: ``<name>-sample<i>.rrd``,
    ``<name>-sample<i>-<checkpoint step>.rrd`` with a checkpoint).

    ``checkpoint``: also run that model on the sample and log its outputs (see the module
    docstring): the ``top_k`` most probable voxels of the translation Q-map, the predicted action
    next to the target, and the rotation / gripper / collide distributions. A checkpoint whose data
    contract does not match the shards is refused before anything is written."""

    ds = VoxelShards(shards)
    n = len(ds)
    if not n:
        raise ArtifactError(f"{shards} holds no samples; nothing to view")
    if not 0 <= sample < n:
        raise ArtifactError(f"sample {sample} out of range: {shards} holds {n} samples (0 … {n - 1})")
    top_k = _check_top_k(top_k)
    model = None
    if checkpoint is not None:
        model = load_checkpoint_for(checkpoint, ds, f"shards {shards}")
    if save is None and not spawn and not connect:
        step = f"-step{model[1]['step']}" if model is not None else ""
        save = Path(f"{Path(shards).resolve().name}-sample{sample}{'-aug' if augmented else ''}{step}.rrd")
    out = _check_rrd_out(save, overwrite, {"shards": shards}) if save is not None else None
    viz = _require_rerun()

    return _record(viz, lambda rec: _log_sample(rec, viz, ds, sample, augmented, seed, model, top_k), out, spawn,
                   connect)


def _log_sample(rec, viz, ds, sample: int, augmented: bool, seed: int, model=None, top_k: int = 1000) -> dict:
    import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made


    if augmented:
        b = ds.batch([sample], augment=AugmentConfig(), rng=np.random.default_rng(seed))
    else:
        b = ds.batch([sample])
    V, bounds = ds.voxel_size, ds.bounds
    grid = b["voxels"][0].numpy()
    occ = np.argwhere(grid[CH_OCC] > 0.5)
    rgb = np.clip(np.round((grid[CH_RGB][:, occ[:, 0], occ[:, 1], occ[:, 2]].T + 1.0) * 127.5), 0, 255).astype(np.uint8)
    t = b["translation"][0].numpy()
    r = b["rotation"][0].numpy()
    pose = b["target_pose"][0].numpy()
    g_open, ignore = int(b["gripper_open"][0]), int(b["ignore_collisions"][0])
    space = ActionSpace(bounds=tuple(bounds), voxel_size=V, rotation_bins=int(ds.attrs.get("rotation_bins", ROTATION_BINS)))
    d_pos, d_quat = continuous(DiscreteAction(tuple(int(x) for x in t), tuple(int(x) for x in r), g_open, ignore), space)
    ids = {k: int(b[k][0]) for k in ("task", "variation", "episode", "frame", "target_frame", "kind", "copy")}
    task, goal = ds.tasks[ids["task"]], ds.goals[int(b["lang_index"][0])]

    rec.send_recording_name(f"{task} sample {sample}{' augmented' if augmented else ''}")
    viz.log_world(rec, bounds)
    proprio = ", ".join(f"{x:.3f}" for x in b["proprio"][0].tolist())
    rec.log(viz.GOAL, rr.TextDocument(
        f"# {goal}\n\nsample {sample} of `{ds.path.name}`{' (augmented on the fly, seed ' + str(seed) + ')' if augmented else ''}: "
        f"task `{task}`, variation {ids['variation']}, episode {ids['episode']}, frame {ids['frame']} -> "
        f"keyframe {ids['target_frame']} ({'demo augmentation' if ids['kind'] else 'keyframe pair'}, copy {ids['copy']})\n\n"
        f"target: voxel {t.tolist()}, rotation bins {r.tolist()}, gripper {'open' if g_open else 'closed'}, "
        f"{'ignore collisions' if ignore else 'avoid collisions'}; proprio [{proprio}]; "
        f"{len(occ)} occupied voxels of {V}^3",
        media_type=rr.MediaType.MARKDOWN), static=True)
    rec.set_time("sample", sequence=sample)
    # With augmentation, the original goes to the usual entities and the augmented copy beside it
    # under augmented/ (same layout), so the two can be compared in one view.
    voxels_entity, target_entity = (viz.AUGMENTED_VOXELS, viz.AUGMENTED_TARGET) if augmented else (viz.VOXELS, viz.TARGET)
    viz.log_voxels(rec, voxels_entity, occ, rgb, V, bounds)
    viz.log_voxel_box(rec, f"{target_entity}/voxel", t, V, bounds, color=(255, 0, 0), label=f"target {t.tolist()}")
    viz.log_pose(rec, f"{target_entity}/pose", pose, axis_length=0.1)
    viz.log_pose(rec, f"{target_entity}/discrete", np.concatenate([d_pos, d_quat]), axis_length=0.06)
    if augmented:
        b0 = ds.batch([sample])
        g0 = b0["voxels"][0].numpy()
        occ0 = np.argwhere(g0[CH_OCC] > 0.5)
        rgb0 = np.clip(np.round((g0[CH_RGB][:, occ0[:, 0], occ0[:, 1], occ0[:, 2]].T + 1.0) * 127.5), 0, 255).astype(np.uint8)
        t0 = b0["translation"][0].numpy()
        viz.log_voxels(rec, viz.VOXELS, occ0, rgb0, V, bounds)
        viz.log_voxel_box(rec, f"{viz.TARGET}/voxel", t0, V, bounds, color=(255, 0, 0), label=f"target {t0.tolist()}")
        viz.log_pose(rec, f"{viz.TARGET}/pose", b0["target_pose"][0].numpy(), axis_length=0.1)
    summary = {**ids, "sample": sample, "task": task, "goal": goal, "augmented": augmented, "voxel_size": V,
               "occupied": int(len(occ)), "translation": t.tolist(), "rotation": r.tolist(),
               "target_pose": pose.tolist()}
    if model is not None:
        summary["prediction"] = _log_prediction(rec, viz, model, b, bounds, top_k,
                                                (t, r, g_open, ignore))
    return summary


def _log_prediction(rec, viz, model, b: dict, bounds, top_k: int, target) -> dict:
    """Run the checkpoint on the (one-sample) batch ``b`` and log its outputs at the current time."""
    import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

    agent, meta = model
    lang, mask = b["lang_tokens"], b["lang_mask"]
    if meta.get("train_config", {}).get("no_language"):  # the inputs it was trained on
        lang, mask = torch.zeros_like(lang), torch.zeros_like(mask)
        mask[:, 0] = True
    out = agent.act_continuous(b["voxels"], b["proprio"], lang, mask, bounds=bounds)
    pred = log_model_output(rec, viz, "", out, bounds, top_k)
    t, r, g_open, ignore = target
    ti, rb = np.asarray(pred["translation"]), np.asarray(pred["rotation"])
    pred.update(checkpoint=meta["path"], step=int(meta["step"]),
                voxel_error=float(np.linalg.norm(ti - t)),
                rotation_bin_error=[int(min(abs(a - c), len(d) - abs(a - c)))
                                    for a, c, d in zip(rb.tolist(), r.tolist(), pred["probabilities"]["rotation"])],
                gripper_correct=pred["gripper_open"] == g_open, collide_correct=pred["ignore_collisions"] == ignore)
    p = pred["probabilities"]
    rec.log(f"{viz.Q}/summary", rr.TextDocument(
        f"checkpoint `{meta['path']}` (step {meta['step']})\n\n"
        f"| | prediction | target |\n|---|---|---|\n"
        f"| voxel | {pred['translation']} (p = {pred['q_map']['max_probability']:.4f}) | {t.tolist()} |\n"
        f"| rotation bins | {pred['rotation']} | {r.tolist()} |\n"
        f"| gripper | {'open' if pred['gripper_open'] else 'closed'} (p = {max(p['gripper']):.3f}) | "
        f"{'open' if g_open else 'closed'} |\n"
        f"| collisions | {'ignore' if pred['ignore_collisions'] else 'avoid'} (p = {max(p['collide']):.3f}) | "
        f"{'ignore' if ignore else 'avoid'} |\n\n"
        f"voxel distance {pred['voxel_error']:.2f}; top {pred['q_map']['voxels']} voxels of the Q-map shown, "
        f"holding {100 * pred['q_map']['mass']:.1f} % of its probability",
        media_type=rr.MediaType.MARKDOWN))
    return pred


def log_model_output(rec, viz, prefix: str, out: dict, bounds, top_k: int, label: str = "prediction") -> dict:
    """Log one ``PerActPolicy.act_continuous`` output (batch element 0) at the current time, under
    ``prefix`` ("" or e.g. ``episodes/<task>/<i>/``): ``world/q_map`` (top-k voxels),
    ``world/prediction/voxel`` + ``/pose`` and ``q/rotation/x|y|z``, ``q/gripper``, ``q/collide``
    (those whose logits ``out`` holds). Returns the action and the logged probabilities."""
    q = out["q_trans"][0]
    q = q.detach().cpu().numpy() if hasattr(q, "detach") else np.asarray(q)
    V = int(q.shape[-1])
    ti = np.asarray(out["trans_index"][0]).astype(np.int64)
    pose = np.concatenate([np.asarray(out["position"][0], np.float64), np.asarray(out["quaternion"][0], np.float64)])
    qmap = viz.log_q_map(rec, f"{prefix}{viz.Q_MAP}", q, bounds, top_k)
    viz.log_voxel_box(rec, f"{prefix}{viz.PREDICTION}/voxel", ti, V, bounds, color=(0, 255, 255),
                      label=f"{label} {ti.tolist()}")
    viz.log_pose(rec, f"{prefix}{viz.PREDICTION}/pose", pose, axis_length=0.1)

    def logits(key):
        v = out.get(key)
        return None if v is None else (v[0].detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v[0]))

    probs = viz.log_action_distributions(rec, f"{prefix}{viz.Q}", logits("rot_logits"), logits("grip_logits"),
                                         logits("collide_logits"))
    return {"translation": ti.tolist(), "rotation": np.asarray(out["rot_bins"][0]).astype(np.int64).tolist(),
            "gripper_open": int(out["gripper_open"][0]), "ignore_collisions": int(out["ignore_collisions"][0]),
            "pose": pose.tolist(), "q_map": qmap, "probabilities": probs}


def view_demo_prediction(demos: str | os.PathLike, checkpoint: str | os.PathLike, *, frame: int = 0,
                         config: ViewConfig = ViewConfig(), top_k: int = 1000, save: str | os.PathLike | None = None,
                         spawn: bool = False, connect: str | None = None, overwrite: bool = False) -> dict:
    """Run a checkpoint on one recorded frame of a demo, as the evaluation loop would see it (the
    four cameras voxelized with the same code, proprioception with the keyframe step reached at
    that frame), and log the voxels, the Q-map top-k, the predicted action, and the expert's next
    keyframe pose as the target (``world/target/pose``)."""
    from peract_data.sim.cameras import CameraImage  # noqa: PLC0415 - imports the simulator


    config = config.validated()
    reader = DemoReader(demos)
    episode = resolve_episode(reader, config.episode, config.task)
    meta = reader.episode_meta(episode)
    n = int(reader.episode_lengths[episode])
    if not 0 <= frame < n:
        raise ArtifactError(f"frame {frame} out of range: episode {episode} has {n} frames (0 … {n - 1}); fix --frame")
    top_k = _check_top_k(top_k)
    torch.set_num_threads(1)  # as evaluation acts
    policy = load_policy(checkpoint, method="peract")
    check_contract(policy.contract, {"cameras": list(reader.cameras), "image_size": int(reader.image_size),
                                     "tasks": [meta["task"]]}, f"demos {demos}")
    if save is None and not spawn and not connect:
        save = Path(f"{Path(demos).resolve().name}-ep{episode}-frame{frame}-step{policy.meta['step']}.rrd")
    out = _check_rrd_out(save, overwrite, {"demos": demos}) if save is not None else None
    viz = _require_rerun()
    names = [f"{c}_{k}" for c in reader.cameras for k in ("rgb", "depth", "intrinsics", "extrinsics", "mask")]
    f = reader.episode_frames(episode, names + ["joint_velocities", "gripper_open", "finger_positions", "gripper_pose"])
    keyframes = np.asarray(discover_keyframes(f["joint_velocities"], f["gripper_open"]))
    images = {c: CameraImage(f[f"{c}_rgb"][frame], f[f"{c}_depth"][frame], f[f"{c}_mask"][frame],
                             f[f"{c}_intrinsics"][frame], f[f"{c}_extrinsics"][frame]) for c in reader.cameras}
    step = int(np.searchsorted(keyframes, frame, side="right"))  # keyframes already reached = actions taken
    voxels, proprio, sparse = policy.observe(images, bool(f["gripper_open"][frame]), f["finger_positions"][frame], step)
    output = policy.act_on_goal(voxels, proprio, meta["goal"])
    nxt = keyframes[keyframes > frame]
    bounds, V = tuple(policy.contract["scene_bounds"]), int(policy.contract["voxel_size"])

    def log(rec):
        import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

        viz.log_world(rec, bounds)
        rec.log(viz.GOAL, rr.TextDocument(f"# {meta['goal']}\n\nepisode {episode}, frame {frame}, keyframe step {step}, "
                                          f"checkpoint `{policy.meta['step']}`", media_type=rr.MediaType.MARKDOWN),
                static=True)
        rec.set_time("frame", sequence=frame)
        viz.log_voxels(rec, viz.VOXELS, sparse.indices, sparse.rgb, V, bounds)
        pred = log_model_output(rec, viz, "", output, bounds, top_k)
        if len(nxt):
            viz.log_pose(rec, f"{viz.TARGET}/pose", f["gripper_pose"][int(nxt[0])], axis_length=0.1)
        return {"episode": episode, "frame": frame, "task": meta["task"], "goal": meta["goal"], "step": step,
                "occupied": int(len(sparse.indices)), "prediction": pred,
                "target_keyframe": int(nxt[0]) if len(nxt) else None}

    return _record(viz, log, out, spawn, connect)


def view_artifact(path: str | os.PathLike, *, sample: int | None = None, frame: int | None = None,
                  augmented: bool = False, seed: int = 0,
                  keyframes: str | os.PathLike | None = None, config: ViewConfig = ViewConfig(),
                  checkpoint: str | os.PathLike | None = None, top_k: int = 1000, **sinks) -> dict:
    """``peract view``: a demos artifact -> :func:`view_demos` (with ``checkpoint``:
    :func:`view_demo_prediction` on ``frame``), a voxels artifact -> :func:`view_sample` of ``sample``."""
    kind = artifact_kind(path)
    if kind == "demos":
        if sample is not None:
            raise ArtifactError(f"{path} is a demos artifact: --sample picks a sample of a voxels artifact "
                                "(`peract voxelize`); pick a demo with --episode and, with --checkpoint, a frame with --frame")
        if checkpoint is not None:
            return view_demo_prediction(path, checkpoint, frame=0 if frame is None else frame, config=config,
                                        top_k=top_k, **sinks)
        if frame is not None or augmented:
            raise ArtifactError(f"{path} is a demos artifact: --frame goes with --checkpoint, --augmented applies to a "
                                "voxels artifact (`peract voxelize`); use --episode")
        return view_demos(path, keyframes=keyframes, config=config, **sinks)
    if kind == "voxels":
        if frame is not None:
            raise ArtifactError(f"{path} is a voxels artifact: --frame applies to demos with --checkpoint; use --sample")
        if keyframes is not None or config.episode != 0 or config.task is not None:
            raise ArtifactError(f"{path} is a voxels artifact: --episode/--task/--keyframes apply to demos; use --sample")
        return view_sample(path, 0 if sample is None else sample, augmented=augmented, seed=seed,
                           checkpoint=checkpoint, top_k=top_k, **sinks)
    raise ArtifactError(f"{path} is a {kind!r} artifact; `peract view` shows demos and voxels artifacts")


def format_view_summary(summary: dict) -> str:
    if "sample" in summary:
        lines = [f"sample {summary['sample']} ({summary['task']}: {summary['goal']!r}, episode {summary['episode']} "
                 f"frame {summary['frame']} -> keyframe {summary['target_frame']}"
                 f"{', augmented' if summary['augmented'] else ''}): {summary['occupied']} occupied voxels of "
                 f"{summary['voxel_size']}^3, target voxel {summary['translation']}"]
        if summary.get("prediction"):
            p = summary["prediction"]
            lines.append(f"checkpoint step {p['step']}: predicted voxel {p['translation']} "
                         f"(p = {p['q_map']['max_probability']:.4f}, {p['voxel_error']:.2f} voxels from the target), "
                         f"rotation bins {p['rotation']}, gripper {'open' if p['gripper_open'] else 'closed'}, "
                         f"{'ignore' if p['ignore_collisions'] else 'avoid'} collisions; Q-map top "
                         f"{p['q_map']['voxels']} voxels hold {100 * p['q_map']['mass']:.1f} %")
    elif "target_keyframe" in summary:
        p = summary["prediction"]
        lines = [f"episode {summary['episode']} frame {summary['frame']} ({summary['task']}: {summary['goal']!r}, "
                 f"keyframe step {summary['step']}): predicted voxel {p['translation']} "
                 f"(p = {p['q_map']['max_probability']:.4f}), rotation bins {p['rotation']}, "
                 f"gripper {'open' if p['gripper_open'] else 'closed'}; next expert keyframe: frame {summary['target_keyframe']}"]
    else:
        lines = [f"episode {summary['episode']} ({summary['task']}: {summary['goal']!r}), {summary['frames']} frames"]
    if summary.get("save"):
        lines.append(f"wrote {summary['save']} ({summary['bytes'] / 1e6:.1f} MB); open it with: rerun {summary['save']}")
    if summary.get("spawn"):
        lines.append("streamed to a spawned Rerun viewer")
    if summary.get("connect"):
        lines.append(f"streamed to the Rerun viewer at {summary['connect']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Closed-loop evaluation (``peract eval --record``): implements stages.evaluate's Recording
# ---------------------------------------------------------------------------------------------

EPISODES = "episodes"      # episodes/<task>/<i>: one evaluation episode
ACTIONS = "world/actions"  # under an episode prefix: LineStrips3D of the commanded positions so far


def episode_prefix(task: str, episode: int) -> str:
    """Entity prefix of one evaluation episode: ``episodes/<task>/<episode index within the task>``."""
    return f"{EPISODES}/{task}/{int(episode)}"


class EvalRecording:
    """A Rerun recording of closed-loop evaluation episodes, written to ``out`` (.rrd; replaced
    when complete; removed if the evaluation fails): ``with recording.open(name, contract):``,
    then ``episode(...)`` gives the ``recorder`` callback of one ``run_episode`` and
    ``end(result)`` logs its outcome; ``summary()`` describes the file.

    Every episode lives under :func:`episode_prefix` (``episodes/<task>/<i>/``) on the ``step``
    timeline (its action index, 0 … steps-1); ``eval_step`` counts steps over the whole recording,
    in the order the episodes ran. See the module docstring for the entities."""

    def __init__(self, out: str | os.PathLike, contract: dict | None = None, *, top_k: int = 1000,
                 name: str = "peract eval"):
        self.out = _check_rrd_out(out, overwrite=True)
        self.contract = contract
        self.top_k = _check_top_k(top_k, "--record-top-k")
        self.name = name
        self.viz = _require_rerun()
        self.rec = None
        self._file = None
        self.eval_step = 0
        self.episodes = 0

    def open(self, name: str, contract: dict) -> "EvalRecording":
        """This recording, named ``name``, for a checkpoint of data contract ``contract``."""
        self.name, self.contract = name, contract
        return self

    def summary(self) -> dict:
        return {"path": str(self.out), "bytes": self.bytes, "episodes": self.episodes, "steps": self.eval_step}

    def __enter__(self) -> "EvalRecording":
        self._file = self._writing()
        return self._file.__enter__()

    def __exit__(self, exc_type, exc, tb) -> bool:
        return self._file.__exit__(exc_type, exc, tb)

    @contextlib.contextmanager
    def _writing(self) -> Iterator["EvalRecording"]:
        """The recording's file sink for the ``with`` block: ``out`` replaced when it succeeds."""
        with atomic_file(self.out) as tmp:
            self.rec = self.viz.new_recording("peract")
            try:
                try:
                    self.viz.attach_sinks(self.rec, save=tmp)
                except (RuntimeError, OSError) as e:
                    raise ArtifactError(f"could not write the recording {self.out} "
                                        f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
                self.rec.send_recording_name(self.name)
                yield self
                self.rec.flush()
            finally:
                self.rec.disconnect()  # closes the file sink (writes the footer)

    @property
    def bytes(self) -> int | None:
        return self.out.stat().st_size if self.out.exists() else None

    def episode(self, task: str, episode: int, seed: int) -> "EpisodeRecorder":
        self.episodes += 1
        return EpisodeRecorder(self, task, episode, seed)


class EpisodeRecorder:
    """The ``recorder`` of one ``stages.evaluate.run_episode`` call (``step=, images=, sparse=,
    output=, goal=``), and ``end(result)`` once it returns."""

    def __init__(self, recording: EvalRecording, task: str, episode: int, seed: int):
        self.r = recording
        self.task, self.episode, self.seed = task, int(episode), int(seed)
        self.prefix = episode_prefix(task, episode)
        self.positions: list = []
        self.started = False

    def _begin(self, goal: str) -> None:
        import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

        viz, rec, p = self.r.viz, self.r.rec, self.prefix
        bounds = self.r.contract["scene_bounds"]
        rec.log(f"{p}/{viz.WORLD}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        b = np.asarray(bounds, np.float64).reshape(6)
        rec.log(f"{p}/{viz.SCENE_BOX}", rr.Boxes3D(mins=[b[:3]], sizes=[b[3:] - b[:3]], colors=[(160, 160, 160)],
                                                   radii=0.002, labels=["scene bounds"]), static=True)
        rec.log(f"{p}/{viz.GOAL}", rr.TextDocument(
            f"# {goal}\n\ntask `{self.task}`, episode {self.episode}, seed {self.seed} (running)",
            media_type=rr.MediaType.MARKDOWN), static=True)
        self.started = True

    def _time(self, step: int) -> None:
        self.r.rec.set_time("step", sequence=int(step))

    def __call__(self, *, step: int, images: dict, sparse, output: dict, goal: str) -> None:
        import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

        viz, rec, p = self.r.viz, self.r.rec, self.prefix
        if not self.started:
            self._begin(goal)
        c = self.r.contract
        bounds, V = c["scene_bounds"], int(c["voxel_size"])
        self._time(step)
        rec.set_time("eval_step", sequence=self.r.eval_step)
        self.r.eval_step += 1
        for name, img in images.items():
            h, w = img.rgb.shape[:2]
            viz.log_camera(rec, f"{p}/{viz.CAMERAS}/{name}", img.intrinsics, img.extrinsics, (w, h), rgb=img.rgb)
        if sparse is not None:
            viz.log_voxels(rec, f"{p}/{viz.VOXELS}", np.asarray(sparse.indices), np.asarray(sparse.rgb, np.uint8),
                           V, bounds)
        pred = log_model_output(rec, viz, f"{p}/", output, bounds, self.r.top_k, label=f"step {step}")
        self.positions.append(pred["pose"][:3])
        viz.log_trajectory(rec, f"{p}/{ACTIONS}", np.asarray(self.positions), color=(0, 255, 255))
        pos = ", ".join(f"{x:.3f}" for x in pred["pose"][:3])
        quat = ", ".join(f"{x:.3f}" for x in pred["pose"][3:])
        rec.log(f"{p}/{viz.EVENTS}", rr.TextLog(
            f"step {step}: move to ({pos}) quat xyzw ({quat}); voxel {pred['translation']} "
            f"p={pred['q_map']['max_probability']:.4f}, rotation bins {pred['rotation']}, "
            f"gripper {'open' if pred['gripper_open'] else 'closed'}, "
            f"{'ignore' if pred['ignore_collisions'] else 'avoid'} collisions", level="INFO"))

    def end(self, result: dict) -> None:
        """Log the outcome of the episode (``asdict(EpisodeResult)``): a TextLog for every motion
        error at its step and one for success / failure at the last step; the goal document
        gets the result."""
        import rerun as rr  # noqa: PLC0415 - rerun only where a recording is made

        viz, rec, p = self.r.viz, self.r.rec, self.prefix
        if not self.started:
            self._begin(result["goal"])
        for a in result["actions"]:
            if a.get("motion_error"):
                self._time(a["step"])
                rec.log(f"{p}/{viz.EVENTS}", rr.TextLog(f"step {a['step']}: motion failed: {a['motion_error']}",
                                                        level="ERROR"))
        last = max(result["steps"] - 1, 0)
        self._time(last)
        verdict = (f"success after {result['steps']} step(s)" if result["success"] else
                   f"failed ({result['failure_reason']}) after {result['steps']} step(s)")
        rec.log(f"{p}/{viz.EVENTS}", rr.TextLog(verdict, level="INFO" if result["success"] else "WARN"))
        rec.log(f"{p}/{viz.GOAL}", rr.TextDocument(
            f"# {result['goal']}\n\ntask `{self.task}`, episode {self.episode}, seed {self.seed}, variation "
            f"{result['variation']}: **{verdict}**", media_type=rr.MediaType.MARKDOWN), static=True)

