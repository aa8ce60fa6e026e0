"""The ``generate`` stage: record oracle demonstrations into a demos artifact.

    generate_demos(GenerateConfig(tasks=("open_drawer",), episodes=10, split="train"), "runs/demos")

How a run works
---------------
* The job list is every (task, episode index) pair, ``index`` in ``range(episodes)``; with
  ``shard=(k, n)`` only the indices with ``index % n == k``. Episode ``index`` of a task tries the
  seeds ``peract_data.seeds.episode_seed(split, seed, index, attempt, max_attempts_per_episode)``
  for attempt 0, 1, ... until the recorder returns a successful episode; failed attempts
  (``success=False`` or a ``DemoFailure``) are counted. Seeds depend on nothing else, so any worker
  count or sharding records the same episodes.
* Work happens in ``<out>.partial/`` (next to ``<out>``): each finished episode is a small zarr
  store ``episodes/<task>/<index:06d>.zarr``, written under a temporary name and renamed when
  complete. When all jobs are done the main process concatenates them in canonical order (task
  order, then episode index) into ``final/demos.zarr``, writes ``final/manifest.json`` last and
  renames ``final`` onto ``<out>``; then ``<out>.partial`` is deleted.
* An interrupted run leaves ``<out>.partial`` (and never ``<out>``). Rerunning the same command
  with ``resume=True`` keeps the finished episodes and gives the same data as an uninterrupted
  run; a different configuration (content id) is refused.
* The pending jobs run on the ``backend``'s executor (``peract_data.parallel``): local worker
  processes store their episodes themselves; with ``ray`` the ``workers`` Ray tasks stream their
  episodes back and this process stores them as above, so the artifact and its content id equal a
  local run's.
"""
from __future__ import annotations

import importlib
import json
import os
import re
import shutil
from collections import Counter
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from peract_data.demo_store import DEMOS_KIND, SCHEMA_VERSION, ZARR_NAME, DemoReader, DemoWriter, demos_summary
from peract_data.demos import CAMERA_NAMES, EpisodeRecord
from peract_data.errors import ArtifactError, DemoFailure, TaskCodeError, option_int
from peract_data.parallel import BACKENDS, Executor, open_executor
from peract_data.seeds import VARIATION_MODES, balanced_variation, check_split, episode_seed, last_seed
from peract_data.storage import NON_IDENTITY_FIELDS, atomic_artifact, check_no_overlap, check_output, code_version
from peract_data.storage import commit_folder, content_id, identity_of, lock_holder, locked_folder, make_dirs
from peract_data.storage import make_manifest, read_manifest, remove_stale_siblings, verify_store, write_error
from peract_data.storage import write_json_atomic, write_manifest

__all__ = [
    "GenerateConfig", "generate_demos", "merge_demos", "available_tasks", "tasks_from_spec", "parse_shard",
    "format_summary", "partial_path",
]

DEFAULT_RECORDER = "peract_data.sim.recorder:record_demo"
"""The default recorder as demos manifests name it (and their content ids hash it), from before it
moved to ``peract_data.episodes``: :data:`MOVED_RECORDERS` says where it is loaded from."""
MOVED_RECORDERS = {DEFAULT_RECORDER: "peract_data.episodes:record_demo"}
PARTIAL_SUFFIX = ".partial"
PARTIAL_STATE = "partial.json"
EPISODE_BLOCK = 64  # frames copied per block while concatenating
_TASK_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")

Recorder = Callable[[str, int, int], EpisodeRecord]


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

MAX_IMAGE_SIZE = 2048
"""Largest camera image side: four cameras' RGB, depth and mask at this size already take ~0.2 GB a
frame; far larger sizes fail inside the renderer's allocation (std::bad_alloc) instead of with a line."""

@dataclass(frozen=True)
class GenerateConfig:
    tasks: tuple[str, ...]
    """Task names, in the order their episodes are stored (see ``peract_data.tasks.TASKS``)."""
    episodes: int
    """Successful episodes to store per task (before sharding); must be >= 1."""
    split: str
    """``train``, ``val`` or ``test``: picks the disjoint seed range (``peract_data.seeds``)."""
    seed: int = 0
    """Base seed, an offset inside the split's seed range (default 0)."""
    workers: int = 1
    """Worker processes (spawn start method; 1 records in this process), or the number of Ray tasks
    with ``backend`` ray. Does not change the data."""
    shard: tuple[int, int] = (0, 1)
    """``(k, n)``: record only episode indices with ``index % n == k`` (default: everything)."""
    max_attempts_per_episode: int = 10
    """Seeds tried per episode before the run fails (default 10)."""
    image_size: int = 128
    """Camera image height = width in pixels (default 128)."""
    variations: str = "seeded"
    """``seeded``: each episode's variation comes from its seed (the paper's random draw);
    ``balanced``: dealt out in shuffled rounds so every variation appears (as evenly as the
    episode count allows; ``peract_data.seeds.balanced_variation``). Needs a recorder that takes a
    ``variation`` keyword and knows its tasks' variation counts."""
    task_module: tuple[str, ...] = ()
    """Your own task files (my_tasks.py) or module names, comma-separated: their Task subclasses join the task registry (docs/tasks.md, "Write your own task"). Each file is recorded by absolute path and sha256: its code is part of the content id."""
    backend: str = "local"
    """``local`` (worker processes on this machine) or ``ray``: ``workers`` Ray tasks on the cluster
    RAY_ADDRESS names. Does not change the data (same content id)."""

    def validated(self, tasks_available: Sequence[str] | None = None) -> "GenerateConfig":
        """A normalised copy; raises ArtifactError (one line, naming the fix) for bad values."""
        tasks = tuple(self.tasks) if not isinstance(self.tasks, str) else (self.tasks,)
        if not tasks:
            raise ArtifactError("no tasks given; pass --tasks with one or more task names (or all)")
        for t in tasks:
            if not isinstance(t, str) or not _TASK_NAME.match(t):
                raise ArtifactError(f"invalid task name {t!r}")
        dup = [t for t, c in Counter(tasks).items() if c > 1]
        if dup:
            raise ArtifactError(f"task(s) listed twice: {', '.join(dup)}; list each task once")
        if tasks_available is not None:
            unknown = [t for t in tasks if t not in tasks_available]
            if unknown:
                raise ArtifactError(f"unknown task(s) {', '.join(unknown)}; valid tasks: {', '.join(tasks_available)}")
        episodes = option_int(self.episodes, "--episodes", 1)
        check_split(self.split)
        seed = option_int(self.seed, "--seed", 0)
        workers = option_int(self.workers, "--workers", 1)
        shard = tuple(self.shard)
        if len(shard) != 2:
            raise ArtifactError(f"shard must be (k, n), got {self.shard!r}")
        k, n = option_int(shard[0], "--shard"), option_int(shard[1], "--shard")
        if n < 1 or not 0 <= k < n:
            raise ArtifactError(f"--shard {k}/{n} is invalid; use i/n with 0 <= i < n (e.g. 0/4)")
        attempts = option_int(self.max_attempts_per_episode, "--max-attempts", 1)
        size = option_int(self.image_size, "--image-size", 1, MAX_IMAGE_SIZE)
        last_seed(self.split, seed, episodes, attempts)  # SeedRangeError if the run leaves its range
        if self.variations not in VARIATION_MODES:
            raise ArtifactError(f"--variations must be one of {', '.join(VARIATION_MODES)}, got {self.variations!r}")
        if self.backend not in BACKENDS:
            raise ArtifactError(f"--backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        modules = (self.task_module,) if isinstance(self.task_module, str) else tuple(self.task_module)
        return GenerateConfig(tasks=tasks, episodes=episodes, split=self.split, seed=seed, workers=workers,
                              shard=(k, n), max_attempts_per_episode=attempts, image_size=size,
                              variations=self.variations, task_module=tuple(_task_module_ref(m) for m in modules),
                              backend=self.backend)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["tasks"] = list(self.tasks)
        d["shard"] = list(self.shard)
        if self.task_module:
            d["task_module"] = list(self.task_module)
        else:
            del d["task_module"]   # the suite's own tasks: the same config (and content id) as before the field
        return d

    def jobs(self) -> list[tuple[str, int]]:
        """(task, episode index) pairs of this shard, in canonical (storage) order."""
        k, n = self.shard
        return [(t, i) for t in self.tasks for i in range(self.episodes) if i % n == k]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "GenerateConfig":
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["tasks"] = tuple(kw.get("tasks", ()))
        for name in ("shard", "task_module"):
            if name in kw:
                kw[name] = tuple(kw[name])
        return cls(**kw)


def _task_module_ref(ref: str) -> str:
    """A task file made absolute (workers and later runs find it from anywhere), a module name as given
    (``peract_data.tasks.task_module_ref``, without importing the simulator)."""
    ref = str(ref)
    return os.path.abspath(ref) if ref.endswith(".py") or "/" in ref or os.sep in ref else ref


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)``; ArtifactError for anything else or ``i >= n``."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
        raise ArtifactError(f"--shard {text!r} is invalid; use i/n with 0 <= i < n (e.g. 0/4)")
    k, n = int(m.group(1)), int(m.group(2))
    if n < 1 or k >= n:
        raise ArtifactError(f"--shard {text} is invalid; use i/n with 0 <= i < n (e.g. 0/4)")
    return k, n


def available_tasks(recorder: Any = None) -> tuple[str, ...]:
    """Valid task names: the recorder's own ``tasks`` attribute if it has one, else the task
    registry ``peract_data.tasks.TASKS``."""
    own = getattr(recorder, "tasks", None)
    if own is not None:
        return tuple(own)
    from peract_data.tasks import TASKS  # noqa: PLC0415 - lazy: pulls in the simulator
    return tuple(TASKS)


def resolve_tasks(spec: str | Sequence[str], available: Sequence[str]) -> tuple[str, ...]:
    """``"open_drawer,push_buttons"`` or ``"all"`` -> a task tuple, validated against ``available``."""
    if isinstance(spec, str):
        names = [s.strip() for s in spec.split(",") if s.strip()]
    else:
        names = [str(s).strip() for s in spec]
    if names == ["all"]:
        return tuple(available)
    if not names:
        raise ArtifactError(f"no tasks given; pass --tasks with comma-separated names or all (valid: {', '.join(available)})")
    if "all" in names:
        raise ArtifactError("--tasks all cannot be combined with task names; pass either all or a list")
    unknown = [t for t in names if t not in available]
    if unknown:
        raise ArtifactError(f"unknown task(s) {', '.join(unknown)}; valid tasks: {', '.join(available)}")
    return tuple(names)


def tasks_from_spec(spec: str | Sequence[str], recorder: "Recorder | str | None" = None) -> tuple[str, ...]:
    """Resolve ``--tasks`` text (``"a,b"`` or ``"all"``) against the tasks valid for ``recorder``
    (the task registry for the default recorder, which is not imported here)."""
    if recorder is None or recorder == DEFAULT_RECORDER:
        return resolve_tasks(spec, available_tasks(None))
    rec, _ = _resolve_recorder(recorder)
    return resolve_tasks(spec, available_tasks(rec))


# ---------------------------------------------------------------------------------------------
# Recorder resolution
# ---------------------------------------------------------------------------------------------

def _load_recorder(ref: str) -> Recorder:
    mod_name, _, attr = MOVED_RECORDERS.get(ref, ref).partition(":")
    if not mod_name or not attr:
        raise ArtifactError(f"recorder {ref!r} must be written module:function")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        if ref == DEFAULT_RECORDER:
            raise ArtifactError(f"the simulator recorder {ref} is not available ({type(e).__name__}: {e}); "
                                "install the simulator dependencies (make install)") from None
        raise ArtifactError(f"cannot import recorder module {mod_name!r} ({e}); check --recorder") from None
    obj: Any = mod
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ArtifactError(f"recorder {ref!r}: {mod_name} has no {attr}; check --recorder")
    if not callable(obj):
        raise ArtifactError(f"recorder {ref!r} is not callable")
    return obj


def _recorder_ref(recorder: Recorder) -> str:
    return f"{getattr(recorder, '__module__', '?')}:{getattr(recorder, '__qualname__', type(recorder).__name__)}"


def _resolve_recorder(recorder: Recorder | str | None) -> tuple[Recorder, str]:
    if recorder is None:
        recorder = DEFAULT_RECORDER
    if isinstance(recorder, str):
        return _load_recorder(recorder), recorder
    return recorder, _recorder_ref(recorder)


def _check_importable(recorder: Recorder, ref: str) -> None:
    """Worker processes (spawn) import the recorder by name: it must resolve to the same object."""
    try:
        ok = _load_recorder(ref) is recorder
    except ArtifactError:
        ok = False
    if not ok:
        raise ArtifactError(f"recorder {ref} cannot be imported by worker processes; "
                            "use a module-level function, or --workers 1 with --backend local")


# ---------------------------------------------------------------------------------------------
# One episode (runs in a worker process with the spawn start method, or in-process)
# ---------------------------------------------------------------------------------------------

def variation_counts(recorder: Recorder, tasks: Sequence[str]) -> dict[str, int]:
    """Variations per task for ``--variations balanced``: the recorder's ``num_variations`` mapping
    when it has one, else the suite's (``peract_data.tasks.TASKS``)."""
    counts = getattr(recorder, "num_variations", None)
    if counts is None:
        from peract_data.tasks import TASKS  # noqa: PLC0415 - imports the simulator

        counts = {t: TASKS[t].num_variations for t in tasks if t in TASKS}
    missing = [t for t in tasks if t not in counts]
    if missing:
        raise ArtifactError(f"--variations balanced: the recorder gives no variation count for {', '.join(missing)}; "
                            f"use --variations seeded")
    return {t: int(counts[t]) for t in tasks}


def _episode_path(episodes_dir: Path, task: str, index: int) -> Path:
    return episodes_dir / task / f"{index:06d}.zarr"


class _EpisodeRecorder:
    """The job function of a generation map: ``job -> (episode, stats)``. In this process it calls
    ``recorder`` (which may be any callable); pickled for a worker it leaves the recorder behind, and
    the worker imports it by name (``job["recorder"]``, checked by :func:`_check_importable`)."""

    def __init__(self, recorder: Recorder | None):
        self.recorder = recorder

    def __call__(self, job: dict) -> tuple[EpisodeRecord, dict]:
        return _attempt_episode(job, self.recorder)

    def __getstate__(self) -> dict:
        return {"recorder": None}


def _attempt_episode(job: dict, recorder: Recorder | None = None) -> tuple[EpisodeRecord, dict]:
    """Try seeds for one (task, index) until a demo succeeds: (the episode, its stats)."""
    task, index = job["task"], job["index"]
    if job.get("task_module"):   # a worker process: the user's tasks join its registry too
        from peract_data.tasks import load_task_modules  # noqa: PLC0415

        load_task_modules(job["task_module"])
    if recorder is None:
        recorder = _load_recorder(job["recorder"])
    failures: list[dict] = []
    attempts = job["max_attempts"]
    for attempt in range(attempts):
        seed = episode_seed(job["split"], job["seed"], index, attempt, attempts)
        try:
            if job.get("variation") is None:
                ep = recorder(task, seed, job["image_size"])
            else:
                ep = recorder(task, seed, job["image_size"], variation=job["variation"])
        except DemoFailure as e:
            failures.append({"attempt": attempt, "seed": seed, "reason": str(getattr(e, "reason", "") or type(e).__name__),
                             "message": f"{type(e).__name__}: {e}"[:200]})
            continue
        except Exception as e:
            if job.get("task_module"):   # the user's task code: one line naming its file and method
                from peract_data.tasks import task_code_error  # noqa: PLC0415 - loaded above with the module

                error = task_code_error(task, e)
                if error is not None:
                    raise error from None
            raise
        if not getattr(ep, "success", False):
            failures.append({"attempt": attempt, "seed": seed, "reason": "success=False"})
            continue
        if ep.task != task or int(ep.seed) != seed:
            raise ArtifactError(f"recorder {job['recorder']} returned task {ep.task!r} seed {ep.seed} when asked "
                                f"for task {task!r} seed {seed}; fix the recorder")
        if job.get("variation") is not None and int(ep.variation) != job["variation"]:
            raise ArtifactError(f"recorder {job['recorder']} returned variation {ep.variation} when asked for "
                                f"{job['variation']} ({task!r} seed {seed}); fix the recorder")
        stats = {"task": task, "index": index, "seed": seed, "attempts": attempt + 1, "failures": failures,
                 "frames": ep.num_frames}
        return ep, stats
    last = failures[-1].get("message", failures[-1]["reason"]) if failures else "?"
    seeds = f"{failures[0]['seed']}..{failures[-1]['seed']}" if failures else "?"
    raise ArtifactError(f"task {task!r} episode {index}: all {attempts} attempts failed (seeds {seeds}; last: {last}); "
                        f"fix the task or raise --max-attempts")


def _store_episode(job: dict, recorded: tuple[EpisodeRecord, dict]) -> dict:
    """Write one recorded episode as ``episodes/<task>/<index>.zarr`` (the rename marks it done);
    return its stats."""
    ep, stats = recorded
    task, index = job["task"], job["index"]
    final = _episode_path(Path(job["episodes_dir"]), task, index)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    with DemoWriter(tmp, job["image_size"], job["cameras"], tasks=[task], attrs={"generate": stats},
                    compact=True) as w:
        w.append(ep, episode_index=index)
    try:
        os.replace(tmp, final)
    except OSError:
        if not final.exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another process finished the same job first
    return stats


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------

def partial_path(out: str | os.PathLike) -> Path:
    out = Path(os.path.abspath(os.fspath(out)))
    return out.with_name(out.name + PARTIAL_SUFFIX)


def _resolved(config: GenerateConfig, recorder_ref: str) -> tuple[dict, dict]:
    """(resolved config for the manifest, identity hashed into the content id)."""
    resolved = config.to_dict()
    resolved["recorder"] = recorder_ref
    resolved["cameras"] = list(CAMERA_NAMES)
    if recorder_ref == DEFAULT_RECORDER:
        # Physics, control and recording settings (grasp_assist among them) are part of what a
        # demo is: record them, and let a change in them change the content id.
        from dataclasses import asdict

        from peract_data.sim.world import SimConfig  # noqa: PLC0415 - imports the simulator

        resolved["sim"] = asdict(SimConfig(image_size=config.image_size))
    if config.task_module:   # the task code is part of what a demo is (the suite's own: the code version)
        from peract_data.tasks import task_module_files  # noqa: PLC0415 - the modules are loaded by now

        resolved["task_modules"] = task_module_files(config.task_module)
    return resolved, identity_of(resolved)


@dataclass(frozen=True)
class _Plan:
    """What a run records and how it is identified, once its configuration is valid."""

    config: GenerateConfig
    recorder: Recorder
    recorder_ref: str
    counts: dict[str, int]
    """Variations per task with balanced variations, else empty."""
    resolved: dict
    identity: dict
    version: str
    content_id: str


def generate_demos(config: GenerateConfig, out: str | os.PathLike, *, overwrite: bool = False,
                   resume: bool = False, recorder: Recorder | str | None = None,
                   progress: bool = True) -> dict:
    """Record demonstrations into a demos artifact at ``out``; returns its manifest.

    ``recorder``: a callable ``(task, seed, image_size) -> EpisodeRecord`` or a ``"module:function"``
    string; default ``peract_data.episodes:record_demo`` (imported lazily). With
    ``workers > 1`` it must be importable by name. Validation happens before anything is written.
    """
    config = config.validated()
    if config.task_module:
        from peract_data.tasks import load_task_modules  # noqa: PLC0415

        load_task_modules(config.task_module)
    if recorder is None or recorder == DEFAULT_RECORDER:
        config.validated(available_tasks(None))  # report unknown tasks before importing the simulator
    rec, recorder_ref = _resolve_recorder(recorder)
    config = config.validated(available_tasks(rec))
    # refuses a recorder without variation counts before anything is written
    counts = variation_counts(rec, config.tasks) if config.variations == "balanced" else {}
    executor = open_executor(config.backend, config.workers)
    if not executor.runs_in_this_process(len(config.jobs())):
        _check_importable(rec, recorder_ref)
    resolved, identity = _resolved(config, recorder_ref)
    version = code_version()
    plan = _Plan(config, rec, recorder_ref, counts, resolved, identity, version, content_id(identity, version, {}))
    with executor:  # reaches a Ray cluster before anything is written
        return _generate(plan, out, executor, overwrite=overwrite, resume=resume, progress=progress)


def _generate(plan: _Plan, out: str | os.PathLike, executor: Executor, *, overwrite: bool, resume: bool,
              progress: bool) -> dict:
    """The rest of :func:`generate_demos`, once the configuration is valid."""
    out = Path(os.path.abspath(os.fspath(out)))
    partial = partial_path(out)
    cid = plan.content_id
    if out.exists() and resume and not overwrite:
        existing = read_manifest(out)
        if existing.get("content_id") == cid:
            shutil.rmtree(partial, ignore_errors=True)
            return existing
        _check_task_code_unchanged(existing.get("config"), plan.resolved, out)
        raise ArtifactError(f"output {out} already exists with different content (content id {existing.get('content_id')} "
                            f"vs {cid}); pass --overwrite to replace it or choose another --out")
    check_output(out, overwrite=overwrite)
    if partial.exists():
        _settle_partial(partial, plan, resume=resume, overwrite=overwrite)
    make_dirs(partial, for_out=out)
    remove_stale_siblings(out)
    try:
        return _record(plan, out, partial, executor, overwrite=overwrite, progress=progress)
    except TaskCodeError:   # the task must change, and with it the content id: nothing here can be resumed
        shutil.rmtree(partial, ignore_errors=True)
        raise


def _record(plan: _Plan, out: Path, partial: Path, executor: Executor, *, overwrite: bool, progress: bool) -> dict:
    """Record the missing episodes into ``partial`` (locked) and commit the artifact to ``out``."""
    cid = plan.content_id
    with locked_folder(partial):
        try:
            if not (partial / PARTIAL_STATE).exists():
                write_json_atomic(partial / PARTIAL_STATE, {"content_id": cid, "config": plan.resolved,
                                                            "created_by": f"peract {plan.version}"})
            episodes_dir = partial / "episodes"
            episodes_dir.mkdir(exist_ok=True)
            for stale in episodes_dir.glob("*/*.tmp-*"):
                shutil.rmtree(stale, ignore_errors=True)
            jobs = plan.config.jobs()
            pending = [(t, i) for t, i in jobs if not _episode_path(episodes_dir, t, i).exists()]
            _run_jobs(plan, executor, episodes_dir, pending, done=len(jobs) - len(pending), progress=progress)
            manifest = _assemble(plan, episodes_dir, jobs, partial / "final")
            commit_folder(partial / "final", out, overwrite=overwrite)
        except OSError as e:  # disk full: the finished episodes stay for --resume
            shutil.rmtree(partial / "final", ignore_errors=True)
            raise ArtifactError(f"{write_error(e, out)}, then rerun with --resume (the finished episodes are kept)") from None
    shutil.rmtree(partial, ignore_errors=True)
    return manifest


def _check_task_code_unchanged(before: dict | None, resolved: dict, where: Path) -> None:
    """Refuse, naming the file, a resume whose task module's code differs from the one ``where`` was made with."""
    old = {m["path"]: m["sha256"] for m in (before or {}).get("task_modules", [])}
    for m in resolved.get("task_modules", []):
        if m["path"] in old and old[m["path"]] != m["sha256"]:
            raise ArtifactError(f"task module {m['path']} has changed since {where} was started (sha256 "
                                f"{old[m['path']][:12]} -> {m['sha256'][:12]}), and its demos would mix both versions; "
                                "restore the file and rerun with --resume, or pass --overwrite to start over")


def _settle_partial(partial: Path, plan: _Plan, *, resume: bool, overwrite: bool) -> None:
    """Keep the ``<out>.partial`` an earlier run left (``resume``, same content id), delete it (it
    holds nothing yet, or ``overwrite``), or refuse with the option that continues or discards it."""
    prev = _read_partial_state(partial)
    cid = plan.content_id
    if resume and prev is not None and prev.get("content_id") == cid:
        return
    if resume and prev is not None and not overwrite:
        _check_task_code_unchanged(prev.get("config"), plan.resolved, partial)
    if prev is None or overwrite:  # None: killed before its state file was written, it holds no episodes yet
        with locked_folder(partial):
            pass
        shutil.rmtree(partial)
        return
    if resume:
        raise ArtifactError(
            f"{partial} was started with a different configuration (content id "
            f"{prev.get('content_id')} vs {cid}); rerun the original command "
            "with --resume, or pass --overwrite to discard it")
    holder = lock_holder(partial)
    if holder is not None:  # not interrupted: running
        raise ArtifactError(f"another peract process (pid {holder}) is writing {partial}; wait for it to "
                            "finish or choose another --out")
    raise ArtifactError(f"an interrupted run left {partial}; pass --resume to continue it or --overwrite to discard it")


def _read_partial_state(partial: Path) -> dict | None:
    try:
        return json.loads((partial / PARTIAL_STATE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _run_jobs(plan: _Plan, executor: Executor, episodes_dir: Path, pending: list[tuple[str, int]], *, done: int,
              progress: bool) -> None:
    """Record the pending (task, index) jobs on ``executor``; ``done``: the jobs recorded before."""
    config, counts = plan.config, plan.counts
    payloads = [{
        "task": t, "index": i, "split": config.split, "seed": config.seed,
        "variation": balanced_variation(counts[t], config.seed, t, i) if counts else None,
        "max_attempts": config.max_attempts_per_episode, "image_size": config.image_size,
        "cameras": list(CAMERA_NAMES), "recorder": plan.recorder_ref, "episodes_dir": str(episodes_dir),
        "task_module": list(config.task_module),
    } for t, i in pending]
    for _ in executor.map(_EpisodeRecorder(plan.recorder), payloads, store=_store_episode, ordered=False,
                          progress="generate" if progress else None, done=done):
        pass


def _copy_episode(writer: DemoWriter, reader: DemoReader, episode: int, episode_index: int) -> None:
    """Append episode ``episode`` of ``reader`` to ``writer`` as the task's episode ``episode_index``."""
    m = reader.episode_meta(episode)
    writer.begin_episode(task=m["task"], variation=m["variation"], goal=m["goal"], seed=m["seed"],
                         waypoints=reader.waypoint_array(episode), success=m["success"], episode_index=episode_index)
    for start in range(0, m["num_frames"], EPISODE_BLOCK):
        writer.add_frames(reader.episode_frames(episode, start=start, stop=start + EPISODE_BLOCK))
    writer.end_episode()


def _copy_stored_episode(writer: DemoWriter, store: Path, episode_index: int) -> dict:
    """Append the one episode of a finished ``episodes/<task>/<index>.zarr``; return its stats."""
    r = DemoReader(store, verify=True)
    if r.num_episodes != 1:
        raise ArtifactError(f"{store} holds {r.num_episodes} episodes, expected 1; delete it and rerun with --resume")
    _copy_episode(writer, r, 0, episode_index)
    return dict(r.attrs.get("generate", {}))


def _task_stats(per_episode: list[dict], tasks: Sequence[str]) -> dict[str, dict]:
    out = {t: {"attempts": 0, "failures": 0, "retries": 0, "failure_reasons": {}} for t in tasks}
    for s in per_episode:
        d = out[s["task"]]
        d["attempts"] += int(s["attempts"])
        d["failures"] += len(s["failures"])
        d["retries"] += int(s["attempts"]) - 1
        reasons = Counter(d["failure_reasons"])
        reasons.update(f["reason"] for f in s["failures"])
        d["failure_reasons"] = dict(sorted(reasons.items()))
    return out


def _merged_task_stats(manifests: Sequence[Mapping[str, Any]], tasks: Sequence[str]) -> dict[str, dict]:
    """:func:`_task_stats` of a run from its shards' manifests."""
    out = {t: {"attempts": 0, "failures": 0, "retries": 0, "failure_reasons": Counter()} for t in tasks}
    for m in manifests:
        for t, d in m["summary"]["tasks"].items():
            for k in ("attempts", "failures", "retries"):
                out[t][k] += d.get(k, 0)
            out[t]["failure_reasons"].update(d.get("failure_reasons", {}))
    for d in out.values():
        d["failure_reasons"] = dict(sorted(d["failure_reasons"].items()))
    return out


def _assemble(plan: _Plan, episodes_dir: Path, jobs: list[tuple[str, int]], final: Path) -> dict:
    config = plan.config
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir()
    per_episode = []
    attrs = {"split": config.split, "shard": list(config.shard)}
    with DemoWriter(final / ZARR_NAME, config.image_size, CAMERA_NAMES, tasks=config.tasks, attrs=attrs) as w:
        for t, i in jobs:
            per_episode.append(_copy_stored_episode(w, _episode_path(episodes_dir, t, i), i))
    return _finish(final, plan.resolved, plan.identity, plan.version, config,
                   lambda tasks: _task_stats(per_episode, tasks))


def _finish(folder: Path, resolved: dict, identity: dict, version: str, config: GenerateConfig,
            stats_of: Callable[[Sequence[str]], dict[str, dict]]) -> dict:
    """Verify the store written into ``folder``, then write its manifest (the summary with the
    per-task attempt stats ``stats_of(tasks)``) last; return the manifest."""
    verify_store(folder / ZARR_NAME)
    reader = DemoReader(folder / ZARR_NAME, verify=False)
    summary = demos_summary(reader)
    stats = stats_of(reader.tasks)
    for t, d in summary["tasks"].items():
        d.update(stats[t])
    summary["split"] = config.split
    summary["shard"] = list(config.shard)
    summary["attempts"] = sum(d["attempts"] for d in stats.values())
    summary["failures"] = sum(d["failures"] for d in stats.values())
    manifest = make_manifest(DEMOS_KIND, resolved, schema_version=SCHEMA_VERSION, inputs={},
                             summary=summary, identity=identity, version=version, store=folder / ZARR_NAME)
    write_manifest(folder, manifest)
    return manifest


# ---------------------------------------------------------------------------------------------
# Merging shards
# ---------------------------------------------------------------------------------------------

def merge_demos(paths: Sequence[str | os.PathLike], out: str | os.PathLike, *, overwrite: bool = False,
                progress: bool = False) -> dict:
    """Merge the n shard artifacts of one run (``--shard 0/n`` ... ``n-1/n``) into one artifact
    equal to an unsharded run (same arrays, same content id)."""
    from tqdm import tqdm

    if not paths:
        raise ArtifactError("merge needs at least one shard artifact")
    manifests = [read_manifest(p, kind=DEMOS_KIND) for p in paths]
    base = _shards_config(paths, manifests)
    config = GenerateConfig.from_dict({**base, "shard": (0, 1), "workers": manifests[0]["config"].get("workers", 1)})
    resolved, identity = _resolved(config, base["recorder"])
    resolved["cameras"] = base.get("cameras", list(CAMERA_NAMES))
    identity["cameras"] = resolved["cameras"]
    resolved["merged_from"] = {f"shard_{m['config']['shard'][0]}": m["content_id"] for m in manifests}
    version = manifests[0]["created_by"].split(" ", 1)[1]
    where: dict[tuple[str, int], tuple[DemoReader, int]] = {}
    for r in map(DemoReader, paths):
        for e in range(r.num_episodes):
            m = r.episode_meta(e)
            where[(m["task"], m["episode_index"])] = (r, e)
    jobs = config.jobs()
    if set(where) != set(jobs):
        raise ArtifactError("the shards do not hold exactly the episodes of one run; regenerate the missing shard")
    check_no_overlap(check_output(out, overwrite=overwrite), {f"shard {p}": p for p in paths})
    with atomic_artifact(out, overwrite=overwrite) as tmp:
        attrs = {"split": config.split, "shard": [0, 1]}
        with DemoWriter(tmp / ZARR_NAME, config.image_size, tuple(resolved["cameras"]), tasks=config.tasks, attrs=attrs) as w:
            for t, i in tqdm(jobs, desc="merge", disable=not progress):
                _copy_episode(w, *where[(t, i)], i)
        return _finish(tmp, resolved, identity, version, config, lambda tasks: _merged_task_stats(manifests, tasks))


def _shards_config(paths: Sequence[str | os.PathLike], manifests: list[dict]) -> dict:
    """The configuration the shard artifacts share (shard and execution fields aside); ArtifactError
    unless they are all the shards of one run, made by one peract version."""
    def shared(m: dict) -> dict:
        return {k: v for k, v in m["config"].items() if k not in ("shard",) + NON_IDENTITY_FIELDS}

    base = shared(manifests[0])
    for p, m in zip(paths, manifests):
        if shared(m) != base:
            raise ArtifactError(f"{p} was generated with a different configuration than {paths[0]}; merge only shards of one run")
        if m["created_by"] != manifests[0]["created_by"]:
            raise ArtifactError(f"{p} was made by {m['created_by']}, {paths[0]} by {manifests[0]['created_by']}; "
                                "regenerate the shards with one peract version")
    shards = sorted(tuple(m["config"]["shard"]) for m in manifests)
    n = shards[0][1]
    if shards != [(k, n) for k in range(n)]:
        raise ArtifactError(f"shards {['%d/%d' % s for s in shards]} do not cover one run exactly; pass every shard 0/n..{n - 1}/n once")
    return base


# ---------------------------------------------------------------------------------------------
# Reporting
# ---------------------------------------------------------------------------------------------

def format_summary(manifest: Mapping[str, Any], out: str | os.PathLike | None = None) -> str:
    """Human-readable end-of-run summary: per task stored episodes, attempts, failures, frames."""
    s = manifest["summary"]
    cfg = manifest["config"]
    head = (f"generated {s['episodes']} episodes ({s['frames']} frames) for {len(s['tasks'])} task(s), "
            f"split {cfg['split']}, shard {cfg['shard'][0]}/{cfg['shard'][1]}, content id {manifest['content_id']}")
    if out is not None:
        head += f" -> {out}"
    width = max([4] + [len(t) for t in s["tasks"]])
    lines = [head, f"{'task':<{width}}  {'stored':>6}  {'attempts':>8}  {'failures':>8}  {'frames':>7}"]
    for t, d in s["tasks"].items():
        lines.append(f"{t:<{width}}  {d['episodes']:>6}  {d.get('attempts', 0):>8}  {d.get('failures', 0):>8}  {d['frames']:>7}")
    return "\n".join(lines)

