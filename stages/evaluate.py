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
"""
from __future__ import annotations

import contextlib
import json
import os
import time
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import numpy as np

from peract_data.errors import ArtifactError, MotionError, option_int
from peract_data.observation import EPISODE_LENGTH
from peract_data.parallel import SpawnPool, imap_spawn
from peract_data.ray_backend import check_backend
from peract_data.seeds import SPLIT_SEED_RANGES, VARIATION_MODES, balanced_variation, check_split
from peract_data.storage import canonical_json, canonical_sha256, check_no_overlap, make_dirs, write_error, write_json_atomic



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
    """``local`` (worker processes on this machine) or ``ray``: ``workers`` Ray tasks, task k running
    the episode indices ``index % workers == k``, on the cluster RAY_ADDRESS names. Same results."""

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
    from peract_data.tasks import TASKS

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
    """The checkpoint's policy (its method's: ``peract_model.methods``) on ``device`` (auto, cpu,
    cuda[:i]); on the CPU with one thread (one per evaluation worker)."""
    import torch

    from peract_model.checkpoint import load_model
    from peract_model.device import resolve_device
    from peract_model.methods import get_method

    dev = resolve_device(device)
    if dev.type == "cpu":
        torch.set_num_threads(1)
    model, meta = load_model(checkpoint, dev)
    policy = get_method(meta.get("train_config", {}).get("method", "peract")).policy(model, meta, no_language)
    policy.meta = meta
    return policy


def run_episode(policy, task: str, episode: int, seed: int, config: EvalConfig,
                recorder: EpisodeRecorder | None = None) -> EpisodeResult:
    """One closed-loop episode of ``policy`` (any method's, ``peract_model.policy.GoalPolicy``, with
    its data contract); deterministic given the checkpoint, the seed and (balanced variations) the
    episode index."""
    from peract_data.sim.cameras import CameraRig
    from peract_data.episodes import seeded_episode
    from peract_data.sim.world import HAND_LINK, sim_config_of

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
# Many episodes, in worker processes
# ------------------------------------------------------------------------------------------------

_POLICY: dict = {}


def _episode_job(job: dict) -> dict:
    device = job["config"].get("device", "cpu")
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
    from peract_data.language import encode_unique, get_encoder
    from peract_data.episodes import make_task, variation_for_seed

    if not jobs:
        return
    for j in jobs:
        task = make_task(j["task"])
        variation = j.get("variation")  # None: the seed's
        j["goal"] = task.goal(variation_for_seed(type(task), j["seed"])[0] if variation is None else variation)
    _, tokens, mask, _, index = encode_unique([j["goal"] for j in jobs], get_encoder(encoder_name))
    for j, i in zip(jobs, index):
        j["goal_features"] = (np.asarray(tokens[i:i + 1], np.float32), np.asarray(mask[i:i + 1], bool))


def evaluate_checkpoint(checkpoint: str | os.PathLike, config: EvalConfig, *, progress: bool = True,
                        recording: Recording | None = None, pool: SpawnPool | None = None) -> dict:
    """Evaluate one checkpoint on ``config.episodes`` episodes per task; returns the results dict.

    ``recording``: also log every step of every episode to it (``stages.view.EvalRecording``);
    the episodes then run in this process, so it needs ``config.workers == 1``, and the results
    are the same as without it. ``pool``: run the episodes in these worker processes (kept across
    calls) instead of starting ``config.workers`` new ones; the results are the same."""
    from peract_data.tasks import TASKS
    from peract_data.actions import check_rotation_convention
    from peract_model.checkpoint import check_contract, read_checkpoint_meta, verify_checkpoint
    from peract_model.device import resolve_device

    config = config.validated()
    ckpt = verify_checkpoint(checkpoint)  # links, lineage, sha256 of the files: before any episode
    meta = read_checkpoint_meta(ckpt)
    contract = meta["data_contract"]
    check_rotation_convention(contract.get("rotation_convention"), f"checkpoint {ckpt}",
                              "retrain it on voxels from this peract")
    tasks = tuple(config.tasks) or tuple(contract["tasks"])
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ArtifactError(f"unknown tasks {unknown}; the suite has: {', '.join(TASKS)}")
    check_contract(contract, {**contract, "tasks": list(tasks)}, "the evaluation's task list")
    i, n = config.shard
    method = meta.get("train_config", {}).get("method", "peract")
    if recording is not None and method != "peract":
        raise ArtifactError(f"--record logs PerAct's voxels and Q-maps; evaluate this {method} checkpoint without it")
    if recording is not None and config.workers > 1:
        raise ArtifactError(f"--record runs the episodes in this process: use --workers 1 (got --workers {config.workers})")
    if recording is not None and config.backend != "local":
        raise ArtifactError("--record runs the episodes in this process: use --backend local")
    seeds = episode_seeds(config)
    device = resolve_device(config.device)   # a one-line error before any worker starts
    # The backend only says where the episodes run: results.json is the same either way.
    cfg_dict = {k: v for k, v in asdict(config).items() if k != "backend"}
    cfg_dict.update({"tasks": list(tasks), "shard": list(config.shard), "device": str(device)})
    jobs = [{"checkpoint": str(ckpt), "config": cfg_dict, "task": t, "episode": e, "seed": s,
             "variation": episode_variation(config, t, e)} for t in tasks for e, s in enumerate(seeds) if e % n == i]
    desc = f"eval {ckpt.name} {config.split}"
    header = {"checkpoint": str(ckpt), "step": meta["step"], "method": method, "config": cfg_dict,
              "data_contract": contract, "run": run_identity(meta)}
    start = time.perf_counter()
    if recording is None:
        if config.workers > 1 or config.backend == "ray":
            encode_goals(jobs, contract["language_encoder"])
        if config.backend == "ray":
            episodes = _map_ray(jobs, ckpt, config.workers, progress, desc)
        else:
            episodes = _map(jobs, config.workers, progress, desc=desc, pool=pool)
        return summarize(episodes, tasks, {**header, "wall_s": round(time.perf_counter() - start, 3)})
    results = _map_recorded(jobs, ckpt, dataclasses.replace(config, device=str(device)), recording, progress, desc)
    return {**summarize(results, tasks, {**header, "wall_s": round(time.perf_counter() - start, 3)}),
            "recording": recording.summary()}


def _map_recorded(jobs: list[dict], ckpt: Path, config: EvalConfig, recording: Recording, progress: bool,
                  desc: str) -> list[dict]:
    """The episodes one after another in this process, each step logged to ``recording``."""
    from tqdm import tqdm

    policy = load_policy(ckpt, no_language=config.no_language, device=config.device)
    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress)
    out = []
    with recording.open(desc, policy.contract):
        for j in jobs:
            ep = recording.episode(j["task"], j["episode"], j["seed"])
            res = asdict(run_episode(policy, j["task"], j["episode"], j["seed"], config, recorder=ep))
            ep.end(res)
            out.append(res)
            bar.update(1)
    bar.close()
    return out


def _map(jobs: list[dict], workers: int, progress: bool, desc: str, pool: SpawnPool | None = None) -> list[dict]:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress)
    out = []
    for r in imap_spawn(_episode_job, jobs, workers, pool=pool):
        out.append(r)
        bar.update(1)
    bar.close()
    return out


def _ray_eval_shard(jobs: list[dict], checkpoint_files: dict[str, bytes]) -> Iterator[dict]:
    """One Ray task (``--backend ray``): write the checkpoint sent by the driver to a temporary
    folder (the nodes need no shared filesystem), then run the shard's episodes one by one."""
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="peract-eval-"))
    try:
        ckpt = tmp / Path(jobs[0]["checkpoint"]).name
        ckpt.mkdir()
        for name, data in checkpoint_files.items():
            (ckpt / name).write_bytes(data)
        for job in jobs:
            yield {"task": job["task"], "episode": job["episode"], "result": _episode_job({**job, "checkpoint": str(ckpt)})}
    finally:
        _POLICY.clear()
        shutil.rmtree(tmp, ignore_errors=True)


def _map_ray(jobs: list[dict], ckpt: Path, workers: int, progress: bool, desc: str) -> list[dict]:
    """The episodes as ``workers`` Ray tasks (split by episode index), results in job order."""
    from tqdm import tqdm

    from peract_data.ray_backend import imap_shards, ray_session, shard_by_index
    from peract_model.checkpoint import CHECKPOINT_JSON, WEIGHTS

    files = {name: (ckpt / name).read_bytes() for name in (CHECKPOINT_JSON, WEIGHTS)}
    results: dict[tuple[str, int], dict] = {}
    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress)
    try:
        with ray_session():
            for item in imap_shards(_ray_eval_shard, shard_by_index(jobs, workers, "episode"), blobs=[files]):
                results[(item["task"], item["episode"])] = item["result"]
                bar.update(1)
    finally:
        bar.close()
    return [results[(j["task"], j["episode"])] for j in jobs]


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
                 pool: SpawnPool | None = None) -> dict:
    """Evaluate every checkpoint of ``run`` on ``config.split`` (in ``pool`` when given); mark the
    best as ``RUN/best``. Returns {step: mean success}."""
    from peract_model.checkpoint import verify_checkpoint

    config = config.validated()
    run = Path(run)
    ckpt_root = run / "checkpoints"
    if not ckpt_root.is_dir():
        raise ArtifactError(f"no run at {run}: expected {ckpt_root}; train first or fix --run")
    steps = sorted(p for p in ckpt_root.glob("step-*") if (p / "checkpoint.json").is_file())
    if not steps:
        raise ArtifactError(f"{ckpt_root} holds no complete checkpoint; train first")
    for ckpt in steps:
        verify_checkpoint(ckpt)
    out_dir = run / "eval" / config.split
    make_dirs(out_dir, for_out=out_dir)
    scores, per_task = {}, {}
    if config.backend == "ray":  # one Ray connection (or local Ray instance) for every checkpoint
        from peract_data.ray_backend import ray_session

        session = ray_session()
    else:
        session = contextlib.nullcontext()
    with session, SpawnPool(config.workers) if pool is None else contextlib.nullcontext(pool) as pool:  # one for all
        for ckpt in steps:
            path = out_dir / f"{ckpt.name}.json"
            identity = canonical_json(config.identity())
            res = None
            if path.exists():
                prev = json.loads(path.read_text())
                if prev.get("identity") == identity:
                    res = prev
            if res is None:
                res = relative_paths(evaluate_checkpoint(ckpt, config, progress=progress, pool=pool), out_dir)
                res["identity"] = identity
                write_json_atomic(path, res)
            scores[ckpt.name] = res["aggregated"]["mean_success_rate"]
            per_task[ckpt.name] = {t: v["success_rate"] for t, v in res["per_task"].items()}
    # Highest mean success; among equals the later (longer-trained) checkpoint.
    best = max(scores, key=lambda name: (scores[name], name))
    link_tmp = run / f".best.tmp-{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(os.path.join("checkpoints", best), link_tmp)
    os.replace(link_tmp, run / "best")
    plot_validation(scores, out_dir / "success_vs_step.png", per_task=per_task, best=best,
                    title=f"{run.resolve().name}: {config.split} success, {config.episodes} episode(s) per task")
    return scores


def validation_figure(scores: dict[str, float], per_task: dict[str, dict[str, float]] | None = None,
                      best: str | None = None, title: str = ""):
    """Success (%) against the training step: the mean over tasks (bold) and one curve per task,
    the best checkpoint marked; returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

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
    import matplotlib.pyplot as plt

    fig = validation_figure(scores, per_task, best, title)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, png)


PAPER_10_DEMOS = {
    "open_drawer": 68, "slide_block_to_color_target": 32, "sweep_to_dustpan_of_size": 72, "meat_off_grill": 68,
    "turn_tap": 72, "put_item_in_drawer": 16, "close_jar": 32, "reach_and_drag": 36, "stack_blocks": 12,
    "light_bulb_in": 28, "put_money_in_safe": 16, "place_wine_at_rack_location": 20, "put_groceries_in_cupboard": 0,
    "place_shape_in_shape_sorter": 16, "push_buttons": 56, "insert_onto_square_peg": 4, "stack_cups": 0,
    "place_cups": 0,
}
"""PerAct's success (%) per task in the paper's Table 1, multi-task, 10 demos a task, 25 test episodes."""


def results_table(results: dict, name: str = "PerAct (peract)", *more: tuple[str, dict], paper: bool = False) -> str:
    """Markdown table laid out like the paper's Table 1: tasks as columns in the paper's order, success
    % in cells; one row per (name, results), ``results`` first and then each of ``more`` (same tasks);
    ``paper`` adds the paper's 10-demo row and the distance of ``results`` to it."""
    return _table([(name, results), *more], distance_of=0 if paper else None)


def _table(rows: Sequence[tuple[str, dict]], distance_of: int | None) -> str:
    """Table 1's layout of ``rows``; ``distance_of``: the row whose distance to the paper's 10-demo row
    is added under that row (a task the paper does not report reads "-" and is left out of the means)."""
    order = list(PAPER_10_DEMOS)
    tasks = sorted(rows[0][1]["per_task"], key=lambda t: order.index(t) if t in order else len(order))
    lines = ["| Method | " + " | ".join(t.replace("_", " ") for t in tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
    for row_name, row in rows:
        lines.append(f"| {row_name} | " + " | ".join(f"{row['per_task'][t]['success_rate']:.0f}" for t in tasks)
                     + f" | {row['aggregated']['mean_success_rate']:.1f} |")
    if distance_of is not None:
        known = [t for t in tasks if t in PAPER_10_DEMOS]
        name, ours = rows[distance_of][0], {t: rows[distance_of][1]["per_task"][t]["success_rate"] for t in known}
        paper_mean = f"{np.mean([PAPER_10_DEMOS[t] for t in known]):.1f}" if known else "-"
        gap_mean = f"{np.mean([ours[t] - PAPER_10_DEMOS[t] for t in known]):+.1f}" if known else "-"
        lines.append("| paper, 10 demos | " + " | ".join(str(PAPER_10_DEMOS.get(t, "-")) for t in tasks)
                     + f" | {paper_mean} |")
        lines.append(f"| {name} − paper | " + " | ".join(f"{ours[t] - PAPER_10_DEMOS[t]:+.0f}" if t in ours else "-"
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
    ``seed``, ``iterations`` and ``config_id``, a hash of the training settings but the seed and
    those that only say where it ran (``peract_model.checkpoint.training_settings``), so that tables tell
    training seeds of one configuration from other configurations."""
    from peract_model.checkpoint import training_settings

    train = dict(meta.get("train_config", {}))
    settings = {k: v for k, v in training_settings(train).items() if k != "seed"}
    config_id = canonical_sha256(settings)[:12] if train else None
    return {"run_id": meta.get("run_id"), "seed": train.get("seed"), "iterations": train.get("iterations"),
            "config_id": config_id}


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
    configurations of one method are told apart by their steps (or config id). ``paper`` adds the
    paper's 10-demo row and PerAct's distance to it (to the last PerAct configuration's seed mean; the
    last row's when there is no PerAct)."""
    from peract_model.methods import PAPER_ORDER, method_title

    def run(r):
        return r.get("run") or {}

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
            steps = {k[2] for k in siblings}
            title += f", {key[2]} steps" if len(steps) == len(siblings) else f", config {key[3]}"
        if len(group) > 1:
            named += [(f"{title}, seed {run(r).get('seed')}", r) for r in group]
            named.append((f"{title}, mean of {len(group)} seeds", mean_of_results(group)))
        else:
            named.append((title, group[0]))
        if group[0].get("method", "peract") == "peract" and key[1]:
            peract = len(named) - 1
    return _table(named, distance_of=(peract if peract is not None else len(named) - 1) if paper else None)


def evaluate_test_split(checkpoint: str | os.PathLike, config: EvalConfig, out: str | os.PathLike, *,
                        progress: bool = True, name: str | None = None, recording: Recording | None = None,
                        pool: SpawnPool | None = None, overwrite: bool = False) -> dict:
    """Evaluate one checkpoint (usually RUN/best) and write results.json + results.md into ``out``
    (its paths relative to ``out``; its row named ``name``, by default the method's:
    :func:`peract_model.methods.method_title`); an ``out`` that already holds results is refused
    unless ``overwrite``. ``recording``: also log every step (see :func:`evaluate_checkpoint`).
    ``out`` is checked (a folder, not overlapping the checkpoint, writable) before any episode runs."""
    from peract_data.storage import check_writable
    from peract_model.checkpoint import resolve_checkpoint
    from peract_model.methods import method_title

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"--out {out} is a file, not a folder; choose another --out")
    if (out / "results.json").exists() and not overwrite:
        raise ArtifactError(f"{out} already holds results.json; pass --overwrite to replace it or choose another --out")
    check_no_overlap(out, {"checkpoint": resolve_checkpoint(checkpoint)})
    check_writable(out)
    res = relative_paths(evaluate_checkpoint(checkpoint, config, progress=progress, recording=recording, pool=pool),
                         out)
    name = name or method_title(res.get("method", "peract"), config.no_language)
    try:
        make_dirs(out, for_out=out)
        write_json_atomic(out / "results.json", res)
        tmp = out / ".results.md.tmp"
        tmp.write_text(f"# {config.split} success (%), {config.episodes} episodes per task, step {res['step']}\n\n"
                       + results_table(res, name) + "\nPer variation (success %, episodes):\n\n" + variation_table(res))
        os.replace(tmp, out / "results.md")
    except OSError as e:
        raise write_error(e, out) from None
    return res


def run_dir_of(checkpoint: str | os.PathLike) -> Path:
    """RUN from RUN, RUN/best, RUN/checkpoints/last or RUN/checkpoints/step-X."""
    p = Path(checkpoint)
    if p.name == "best":
        return p.parent
    if p.parent.name == "checkpoints" and not (p / "checkpoints").is_dir():
        return p.parent.parent
    return p


__all__ = ["EvalConfig", "EpisodeResult", "load_policy", "run_episode", "Recording", "EpisodeRecorder",
           "evaluate_checkpoint", "validate_run", "evaluate_test_split", "results_table", "variation_table",
           "paper_table", "summarize", "PAPER_10_DEMOS", "validation_figure"]
