"""``eval``: closed-loop evaluation of a trained agent in the simulator (the paper's §4.1 and
Appendix C workflow).

The observe-act loop of one episode: render the four cameras -> observe as training did
(``peract_data.observation``) -> ``PerActPolicy`` (argmax of each Q, decoded to a pose, gripper,
collide) -> the same ``MotionExecutor``
that recorded the demos (OMPL when collisions are to be avoided, a straight line when ignored)
-> next observation. An episode ends when the task's success check passes or after
``episode_length`` actions (25, the paper's limit). No oracle state reaches the agent. As in the
reference, an action the arm cannot execute (no IK solution, no path) ends the episode.

Validation evaluates every checkpoint of a run (``RUN/eval/val/step-XXXXXXX.json``, skipping
those already evaluated with the same settings) and points ``RUN/best`` at the one with the
highest mean success over tasks; the test split is then run on ``RUN/best`` only.

The network runs on ``EvalConfig.device`` (auto = CUDA when torch sees a GPU); the simulator, the
rendering and the sparse voxels of each observation stay on the CPU, the dense grid is built on
the device. Results record wall times (per episode and in total) and hold paths relative to the
folder they are written to.

The episodes run on the ``backend``'s executor (``peract_data.parallel``: local worker processes or
Ray tasks, each with its own simulator and policy); the tables of ``results.md`` come from
``stages.report``.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from peract_data.actions import check_rotation_convention
from peract_data.dataset import check_contract
from peract_data.errors import ArtifactError, MotionError, option_int
from peract_data.language import encode_unique, get_encoder
from peract_data.observation import EPISODE_LENGTH
from peract_data.parallel import Executor, check_backend, open_executor, progress_bar
from peract_data.seeds import SPLIT_SEED_RANGES, VARIATION_MODES, balanced_variation, check_split
from peract_data.storage import (canonical_json, check_no_overlap, check_writable, locked_folder, make_dirs,
                                 write_atomic, write_error, write_json_atomic)
from peract_model.checkpoint import CHECKPOINT_JSON, WEIGHTS, read_checkpoint_meta, resolve_checkpoint, verify_checkpoint
from peract_model.device import resolve_device
from peract_model.registry import load_policy as load_method_policy, method_title
from stages.report import plot_validation, results_markdown, run_identity



@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation settings; the defaults are the paper's protocol."""

    split: str = "val"
    """Seed range of the episodes: val while choosing a checkpoint, test for the final number."""
    episodes: int = 25
    """Episodes per task (the paper: 25)."""
    tasks: tuple[str, ...] = ()
    """Tasks to evaluate; empty = every task of the checkpoint's data contract."""
    episode_length: int | None = None
    """Actions per episode before it counts as failed; unset = the checkpoint's (the paper: 25)."""
    seed: int = 0
    """Base seed inside the split's range: episode e of every task uses seed start + seed + e."""
    no_language: bool = False
    """Evaluate with the language features zeroed (the paper's "w/o Lang" ablation)."""
    workers: int = 1
    """Processes (spawn), each with its own simulator and copy of the model."""
    shard: tuple[int, int] = (0, 1)
    """i/n: evaluate only episode indices with index % n == i (to fan out over machines)."""
    variations: str = "seeded"
    """"seeded": each episode's variation from its seed (the paper); "balanced": each variation equally often."""
    device: str = "auto"
    """Where the network runs: auto (CUDA when torch sees a GPU, else the CPU), cpu, cuda or cuda:i."""
    backend: str = "local"
    """``local`` (worker processes on this machine) or ``ray``: ``workers`` Ray tasks on the cluster
    RAY_ADDRESS names. Same results."""
    task_module: tuple[str, ...] = ()
    """Your own task files (my_tasks.py) or module names, comma-separated; unset = those the checkpoint's data contract records (checked against their sha256)."""

    def validated(self) -> "EvalConfig":
        """``self``, after checking every number (one-line ArtifactError naming the option) before
        any episode runs or anything is written."""
        check_backend(self.backend)
        option_int(self.episodes, "--episodes", 1)
        option_int(self.workers, "--workers", 1)
        option_int(self.seed, "--seed", 0)
        if self.episode_length is not None:
            option_int(self.episode_length, "--episode-length", 1)
        if self.variations not in VARIATION_MODES:
            raise ArtifactError(f"--variations must be one of {', '.join(VARIATION_MODES)}, got {self.variations!r}")
        i, n = self.shard
        if not (n >= 1 and 0 <= i < n):
            raise ArtifactError(f"--shard must be i/n with 0 <= i < n, got {i}/{n}")
        episode_seeds(self, build=False)
        return self

    def identity(self) -> dict:
        """What changes the results (not the worker count or the backend, nor the device: the same up
        to rounding)."""
        d = asdict(self)
        d.pop("workers")
        d.pop("device")
        d.pop("backend")
        d.pop("task_module")   # the code is the data contract's (its sha256 checked)
        return d


@dataclass
class EpisodeResult:
    task: str
    episode: int
    seed: int
    variation: int
    goal: str
    success: bool
    steps: int
    failure_reason: str | None
    actions: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    """Wall time of the episode (scene reset to the last action), seconds."""


def episode_variation(config: EvalConfig, task: str, episode: int) -> int | None:
    """The variation of ``episode`` of ``task``: None = its seed's; with balanced variations the
    episodes deal them out in shuffled rounds (``peract_data.seeds.balanced_variation``)."""
    if config.variations == "seeded":
        return None
    from peract_data.tasks import TASKS  # noqa: PLC0415 - imports the simulator

    return balanced_variation(TASKS[task].num_variations, config.seed, task, episode)


def episode_seeds(config: EvalConfig, build: bool = True) -> list[int]:
    """The seed of every episode (checked against the split's range first, without building the list)."""
    check_split(config.split)
    start, stop = SPLIT_SEED_RANGES[config.split]
    if config.episodes < 1:
        raise ArtifactError(f"--episodes must be >= 1, got {config.episodes}")
    if config.seed < 0 or start + config.seed + config.episodes - 1 >= stop:
        raise ArtifactError(f"the {config.split} split has no seeds left for {config.episodes} episodes from base seed "
                            f"{config.seed} (range [{start}, {stop})); use a smaller --seed or fewer --episodes")
    return [start + config.seed + e for e in range(config.episodes)] if build else []


class EpisodeRecorder(Protocol):
    """Receives every step of one episode (``stages.view.EvalRecording.episode`` gives one)."""

    def __call__(self, *, step: int, images: dict, sparse, output: dict, goal: str) -> None: ...

    def end(self, result: dict) -> None: ...


class Recording(Protocol):
    """A recording of evaluation episodes (``stages.view.EvalRecording``): ``with
    recording.open(name, contract):`` gives one :class:`EpisodeRecorder` per ``episode(...)``, and
    ``summary()`` describes what was written."""

    def open(self, name: str, contract: dict) -> Any: ...

    def episode(self, task: str, episode: int, seed: int) -> EpisodeRecorder: ...

    def summary(self) -> dict: ...


def episode_length_of(config: EvalConfig, contract: dict) -> int:
    """Actions per episode: the config's, else the checkpoint's data contract's."""
    return int(config.episode_length or contract.get("episode_length", EPISODE_LENGTH))


def load_policy(checkpoint: str | os.PathLike, no_language: bool = False, device: str = "cpu"):
    """The checkpoint's policy (its method's: ``peract_model.registry``) on ``device`` (auto, cpu,
    cuda[:i]); on the CPU with one thread (one per evaluation worker)."""
    dev = resolve_device(device)
    if dev.type == "cpu":
        torch.set_num_threads(1)
    return load_method_policy(checkpoint, no_language=no_language, device=dev)


def run_episode(policy, task: str, episode: int, seed: int, config: EvalConfig,
                recorder: EpisodeRecorder | None = None) -> EpisodeResult:
    """One closed-loop episode of ``policy`` (any method's, ``peract_model.policy.GoalPolicy``, with
    its data contract); deterministic given the checkpoint, the seed and (balanced variations) the
    episode index."""
    from peract_data.episodes import seeded_episode  # noqa: PLC0415 - these three import the simulator
    from peract_data.sim.cameras import CameraRig  # noqa: PLC0415
    from peract_data.sim.world import HAND_LINK, sim_config_of  # noqa: PLC0415

    start = time.perf_counter()
    variation = episode_variation(config, task, episode)
    with seeded_episode(task, seed, sim_config_of(policy.contract), variation) as (t, variation, world, executor):
        goal = t.goal(variation)
        result = EpisodeResult(task, episode, seed, variation, goal, False, 0, None)
        cameras = CameraRig(world.client, image_size=world.config.image_size)
        for step in range(episode_length_of(config, policy.contract)):
            images = cameras.render(world.link_pose(HAND_LINK), with_mask=False)
            voxels, proprio, sparse = policy.observe(images, world.gripper_open, world.finger_positions(), step)
            out = policy.act_on_goal(voxels, proprio, goal)
            pos, quat = out["position"][0], out["quaternion"][0]
            g_open, ignore = bool(out["gripper_open"][0]), bool(out["ignore_collisions"][0])
            q, ti, rb = out.get("q_trans"), out.get("trans_index"), out.get("rot_bins")  # absent for regressors
            record = {"step": step, "position": [round(float(x), 4) for x in pos],
                      "quaternion": [round(float(x), 4) for x in quat], "gripper_open": g_open,
                      "ignore_collisions": ignore, "translation_index": None if ti is None else ti[0].tolist(),
                      "rotation_bins": None if rb is None else rb[0].tolist(),
                      "q_max": None if q is None else round(float(q[0].max()), 4), "motion_error": None}
            if recorder is not None:
                recorder(step=step, images=images, sparse=sparse, output=out, goal=goal)
            result.steps = step + 1
            try:
                executor.move_to(pos, quat, g_open, ignore)
            except MotionError as e:
                record["motion_error"] = e.reason
                result.actions.append(record)
                result.failure_reason = e.reason
                break
            result.actions.append(record)
            if t.success(world):
                result.success = True
                break
        else:
            result.failure_reason = "max_steps"
    result.wall_s = round(time.perf_counter() - start, 3)
    return result


# ------------------------------------------------------------------------------------------------
# Many episodes, on an executor
# ------------------------------------------------------------------------------------------------

_POLICY: dict = {}
"""The policy a worker process last loaded, by (checkpoint, no_language, device): kept across jobs."""


def _episode_job(job: dict) -> dict:
    """One episode of an evaluation map (``asdict(EpisodeResult)``), in a worker or in this process."""
    device = job["config"].get("device", "cpu")
    if job["config"].get("task_module"):   # a worker process: the user's tasks join its registry
        from peract_data.tasks import load_task_modules  # noqa: PLC0415 - imports the simulator

        load_task_modules(job["config"]["task_module"])
    key = f"{job['checkpoint']}\0{job['config']['no_language']}\0{device}"
    if key not in _POLICY:
        _POLICY.clear()
        _POLICY[key] = load_policy(job["checkpoint"], no_language=job["config"]["no_language"], device=device)
    cfg = EvalConfig(**{**job["config"], "tasks": tuple(job["config"]["tasks"]), "shard": tuple(job["config"]["shard"])})
    if "goal" in job:
        _POLICY[key].language(job["goal"], job["goal_features"])
    return asdict(run_episode(_POLICY[key], job["task"], job["episode"], job["seed"], cfg))


def encode_goals(jobs: list[dict], encoder_name: str) -> None:
    """Adds each job's goal and its language features (tokens, mask), encoded once here for all
    jobs, so that worker processes need not load the encoder."""
    from peract_data.episodes import make_task, variation_for_seed  # noqa: PLC0415 - imports the simulator

    if not jobs:
        return
    for j in jobs:
        task = make_task(j["task"])
        variation = j.get("variation")  # None: the seed's
        j["goal"] = task.goal(variation_for_seed(type(task), j["seed"])[0] if variation is None else variation)
    _, tokens, mask, _, index = encode_unique([j["goal"] for j in jobs], get_encoder(encoder_name))
    for j, i in zip(jobs, index):
        j["goal_features"] = (np.asarray(tokens[i:i + 1], np.float32), np.asarray(mask[i:i + 1], bool))


def _checked_checkpoint(checkpoint: str | os.PathLike, config: EvalConfig,
                        recording: Recording | None) -> tuple[Path, dict, tuple[str, ...], tuple[str, ...]]:
    """(the verified checkpoint, its metadata, the tasks to evaluate, the user's task modules loaded
    for them), after every check that can fail before an episode runs (one-line ArtifactErrors)."""
    from peract_data.tasks import TASKS, load_recorded_task_modules  # noqa: PLC0415 - imports the simulator

    ckpt = verify_checkpoint(checkpoint)  # links, lineage, sha256 of the files: before any episode
    meta = read_checkpoint_meta(ckpt)
    contract = meta["data_contract"]
    modules = load_recorded_task_modules(contract.get("task_modules"), config.task_module, f"checkpoint {ckpt}")
    check_rotation_convention(contract.get("rotation_convention"), f"checkpoint {ckpt}",
                              "retrain it on voxels from this peract")
    tasks = tuple(config.tasks) or tuple(contract["tasks"])
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ArtifactError(f"unknown tasks {unknown}; the suite has: {', '.join(TASKS)} (a task of your own: "
                            "--task-module my_tasks.py)")
    check_contract(contract, {**contract, "tasks": list(tasks)}, "the evaluation's task list")
    method = meta.get("train_config", {}).get("method", "peract")
    if recording is not None and method != "peract":
        raise ArtifactError(f"--record logs PerAct's voxels and Q-maps; evaluate this {method} checkpoint without it")
    if recording is not None and config.workers > 1:
        raise ArtifactError(f"--record runs the episodes in this process: use --workers 1 (got --workers {config.workers})")
    if recording is not None and config.backend != "local":
        raise ArtifactError("--record runs the episodes in this process: use --backend local")
    return ckpt, meta, tasks, modules


def evaluate_checkpoint(checkpoint: str | os.PathLike, config: EvalConfig, *, progress: bool = True,
                        recording: Recording | None = None, executor: Executor | None = None) -> dict:
    """Evaluate one checkpoint on ``config.episodes`` episodes per task; returns the results dict.

    ``recording``: also log every step of every episode to it (``stages.view.EvalRecording``);
    the episodes then run in this process, so it needs ``config.workers == 1``, and the results
    are the same as without it. ``executor``: run the episodes there (workers kept across calls)
    instead of on a new one of ``config.backend`` with ``config.workers``; the results are the same."""
    config = config.validated()
    ckpt, meta, tasks, modules = _checked_checkpoint(checkpoint, config, recording)
    i, n = config.shard
    seeds = episode_seeds(config)
    device = resolve_device(config.device)   # a one-line error before any worker starts
    # The backend only says where the episodes run: results.json is the same either way.
    cfg_dict = {k: v for k, v in asdict(config).items() if k not in ("backend", "task_module")}
    cfg_dict.update({"tasks": list(tasks), "shard": list(config.shard), "device": str(device)})
    if modules:   # worker processes load them too
        cfg_dict["task_module"] = list(modules)
    jobs = [{"checkpoint": str(ckpt), "config": cfg_dict, "task": t, "episode": e, "seed": s,
             "variation": episode_variation(config, t, e)} for t in tasks for e, s in enumerate(seeds) if e % n == i]
    desc = f"eval {ckpt.name} {config.split}"
    header = {"checkpoint": str(ckpt), "step": meta["step"], "method": meta.get("train_config", {}).get("method", "peract"),
              "config": cfg_dict, "data_contract": meta["data_contract"], "run": run_identity(meta)}
    start = time.perf_counter()
    if recording is not None:
        episodes = _map_recorded(jobs, ckpt, dataclasses.replace(config, device=str(device)), recording, desc,
                                 progress)
        return {**summarize(episodes, tasks, {**header, "wall_s": round(time.perf_counter() - start, 3)}),
                "recording": recording.summary()}
    with _held(executor, config) as executor:
        if not executor.runs_in_this_process(len(jobs)):  # workers get the goals' features, not the encoder
            encode_goals(jobs, meta["data_contract"]["language_encoder"])
        episodes = list(executor.map(_episode_job, jobs, inputs={"checkpoint": (CHECKPOINT_JSON, WEIGHTS)},
                                     progress=desc if progress else None))
    return summarize(episodes, tasks, {**header, "wall_s": round(time.perf_counter() - start, 3)})


def _held(executor: Executor | None, config: EvalConfig) -> contextlib.AbstractContextManager[Executor]:
    """``executor`` (left open), else a new one of ``config``'s backend and workers."""
    return contextlib.nullcontext(executor) if executor is not None else open_executor(config.backend, config.workers)


def _map_recorded(jobs: list[dict], ckpt: Path, config: EvalConfig, recording: Recording, desc: str,
                  progress: bool) -> list[dict]:
    """The episodes one after another in this process, each step logged to ``recording``."""
    policy = load_policy(ckpt, no_language=config.no_language, device=config.device)
    out = []
    with recording.open(desc, policy.contract), progress_bar(desc if progress else None, len(jobs)) as bar:
        for j in jobs:
            ep = recording.episode(j["task"], j["episode"], j["seed"])
            res = asdict(run_episode(policy, j["task"], j["episode"], j["seed"], config, recorder=ep))
            ep.end(res)
            out.append(res)
            bar.update(1)
    return out


def summarize(episodes: list[dict], tasks: Sequence[str], header: dict) -> dict:
    per_task = {}
    for t in tasks:
        eps = [e for e in episodes if e["task"] == t]
        reasons: dict[str, int] = {}
        for e in eps:
            if not e["success"]:
                reasons[e["failure_reason"] or "unknown"] = reasons.get(e["failure_reason"] or "unknown", 0) + 1
        succ = sum(e["success"] for e in eps)
        per_variation = {}
        for v in sorted({e["variation"] for e in eps}):
            ve = [e for e in eps if e["variation"] == v]
            per_variation[str(v)] = {"successes": sum(e["success"] for e in ve), "episodes": len(ve),
                                     "success_rate": round(100.0 * sum(e["success"] for e in ve) / len(ve), 2)}
        per_task[t] = {"successes": succ, "episodes": len(eps),
                       "success_rate": round(100.0 * succ / len(eps), 2) if eps else 0.0,
                       "mean_steps": round(float(np.mean([e["steps"] for e in eps])), 2) if eps else 0.0,
                       "mean_wall_s": round(float(np.mean([e.get("wall_s", 0.0) for e in eps])), 3) if eps else 0.0,
                       "failure_reasons": reasons, "per_variation": per_variation}
    rates = [v["success_rate"] for v in per_task.values()]
    return {**header, "per_task": per_task,
            "aggregated": {"mean_success_rate": round(float(np.mean(rates)), 2) if rates else 0.0,
                           "episodes": len(episodes),
                           "episode_wall_s": round(float(sum(e.get("wall_s", 0.0) for e in episodes)), 3)},
            "per_episode": episodes}


def relative_paths(results: dict, folder: str | os.PathLike) -> dict:
    """``results`` with its paths (the checkpoint, the recording) relative to ``folder``, where it is written."""
    out = dict(results)
    out["checkpoint"] = os.path.relpath(os.path.abspath(results["checkpoint"]), os.path.abspath(folder))
    if results.get("recording"):
        rec = dict(results["recording"])
        rec["path"] = os.path.relpath(os.path.abspath(rec["path"]), os.path.abspath(folder))
        out["recording"] = rec
    return out


# ------------------------------------------------------------------------------------------------
# The paper's workflow: validate every checkpoint, test the best
# ------------------------------------------------------------------------------------------------

def validate_run(run: str | os.PathLike, config: EvalConfig, *, progress: bool = True,
                 executor: Executor | None = None) -> dict:
    """Evaluate every checkpoint of ``run`` on ``config.split`` (on ``executor`` when given, else on
    one of ``config``'s backend for all of them); mark the best as ``RUN/best``. Returns {step: mean success}.
    A failure (a full disk) leaves no folder that holds no result."""
    config = config.validated()
    run = Path(run)
    steps = _complete_checkpoints(run)
    out_dir = run / "eval" / config.split
    created = _first_missing(out_dir)
    make_dirs(out_dir, for_out=out_dir)
    locked = False
    try:
        with locked_folder(out_dir):
            locked = True
            scores, per_task = _validate_checkpoints(steps, out_dir, config, progress, executor)
    except BaseException as e:
        if created is not None and locked and not any(out_dir.glob("step-*.json")):
            _remove_new(out_dir, created)
        if isinstance(e, OSError):
            raise write_error(e, out_dir) from None
        raise
    # Highest mean success; among equals the later (longer-trained) checkpoint.
    best = max(scores, key=lambda name: (scores[name], name))
    try:
        link_tmp = run / f".best.tmp-{os.getpid()}"
        if link_tmp.is_symlink() or link_tmp.exists():
            link_tmp.unlink()
        os.symlink(os.path.join("checkpoints", best), link_tmp)
        os.replace(link_tmp, run / "best")
        plot_validation(scores, out_dir / "success_vs_step.png",
                        per_task=per_task, best=best,
                        title=f"{run.resolve().name}: {config.split} success, {config.episodes} episode(s) per task")
    except OSError as e:
        raise write_error(e, run) from None
    return scores


def _validate_checkpoints(steps: list[Path], out_dir: Path, config: EvalConfig, progress: bool,
                          executor: Executor | None) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """({checkpoint name: mean success}, {checkpoint name: {task: success}}) of ``steps``, each
    evaluated unless ``out_dir`` already holds its results for the same settings."""
    scores, per_task = {}, {}
    identity = canonical_json(config.identity())
    with _held(executor, config) as executor:
        for ckpt in steps:
            path = out_dir / f"{ckpt.name}.json"
            res = json.loads(path.read_text()) if path.exists() else None
            if res is None or res.get("identity") != identity:
                res = relative_paths(evaluate_checkpoint(ckpt, config, progress=progress, executor=executor), out_dir)
                res["identity"] = identity
                write_json_atomic(path, res)
            scores[ckpt.name] = res["aggregated"]["mean_success_rate"]
            per_task[ckpt.name] = {t: v["success_rate"] for t, v in res["per_task"].items()}
    return scores, per_task


def _complete_checkpoints(run: Path) -> list[Path]:
    """``run``'s complete checkpoints in step order, each verified; ArtifactError when there are none."""

    ckpt_root = run / "checkpoints"
    if not ckpt_root.is_dir():
        raise ArtifactError(f"no run at {run}: expected {ckpt_root}; train first or fix --run")
    steps = sorted(p for p in ckpt_root.glob("step-*") if (p / "checkpoint.json").is_file())
    if not steps:
        raise ArtifactError(f"{ckpt_root} holds no complete checkpoint; train first")
    for ckpt in steps:
        verify_checkpoint(ckpt)
    return steps


def evaluate_test_split(checkpoint: str | os.PathLike, config: EvalConfig, out: str | os.PathLike, *,
                        progress: bool = True, name: str | None = None, recording: Recording | None = None,
                        executor: Executor | None = None, overwrite: bool = False) -> dict:
    """Evaluate one checkpoint (usually RUN/best) and write results.json + results.md into ``out``
    (its paths relative to ``out``; its row named ``name``, by default the method's:
    peract_model.registry.method_title); an ``out`` that already holds results is refused
    unless ``overwrite``. ``recording``: also log every step (see :func:`evaluate_checkpoint`).
    ``out`` is checked (a folder, not overlapping the checkpoint, writable) before any episode runs."""

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"--out {out} is a file, not a folder; choose another --out")
    _refuse_results(out, overwrite)
    config = config.validated()
    check_no_overlap(out, {"checkpoint": resolve_checkpoint(checkpoint)})
    check_writable(out)
    created = _first_missing(out)
    make_dirs(out, for_out=out)
    locked = False
    try:
        with locked_folder(out):  # held over the episodes: a second eval into ``out`` is refused, not overwritten
            locked = True
            _refuse_results(out, overwrite)
            res = relative_paths(evaluate_checkpoint(checkpoint, config, progress=progress, recording=recording,
                                                     executor=executor), out)
            name = name or method_title(res.get("method", "peract"), config.no_language)
            write_json_atomic(out / "results.json", res)
            write_atomic(out / "results.md", results_markdown(res, name))
    except BaseException as e:
        if created is not None and locked and not (out / "results.json").exists():
            _remove_new(out, created)
        if isinstance(e, OSError):
            raise write_error(e, out) from None
        raise
    return res


def _first_missing(folder: Path) -> Path | None:
    """The outermost of ``folder`` and its parents that does not exist yet (None: it exists)."""
    missing = None
    for p in (folder, *folder.parents):
        if p.exists():
            break
        missing = p
    return missing


def _remove_new(folder: Path, created: Path) -> None:
    """Remove ``folder`` (made by this call, holding no results) and its parents up to ``created``
    while they are empty: another writer's folder beside it stays."""
    shutil.rmtree(folder, ignore_errors=True)
    for p in folder.parents:
        if p == created.parent:
            break
        try:
            p.rmdir()
        except OSError:
            break


def _refuse_results(out: Path, overwrite: bool) -> None:
    if (out / "results.json").exists() and not overwrite:
        raise ArtifactError(f"{out} already holds results.json; pass --overwrite to replace it or choose another --out")


def run_dir_of(checkpoint: str | os.PathLike) -> Path:
    """RUN from RUN, RUN/best, RUN/checkpoints/last or RUN/checkpoints/step-X."""
    p = Path(checkpoint)
    if p.name == "best":
        return p.parent
    if p.parent.name == "checkpoints" and not (p / "checkpoints").is_dir():
        return p.parent.parent
    return p


__all__ = ["EvalConfig", "EpisodeResult", "load_policy", "run_episode", "Recording", "EpisodeRecorder",
           "evaluate_checkpoint", "validate_run", "evaluate_test_split", "summarize"]
