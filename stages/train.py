"""``train``: fit PerAct on a voxels artifact, or a baseline on a frames artifact (``--method``;
``peract_model.registry``), in one nanoGPT-style loop. The method's settings (network, targets,
optimiser) come with its model preset (``peract_model/<method>/config.py``); this module's
:class:`TrainConfig` says how the loop runs.

- Task-uniform batches (draw a task, then a sample of it), on-the-fly SE(3) augmentation, LAMB.
- Every random draw of step ``s`` on rank ``r`` comes from generators seeded with ``(seed, r, s)``
  (batch, augmentation, dropout), so ``--resume`` continues bit for bit without saved RNG state.
- Checkpoints every ``checkpoint_every`` steps (``peract_model.checkpoint``), metrics per step in
  ``RUN/metrics.jsonl`` (with ``log="tensorboard"`` also TensorBoard event files in
  ``RUN/tensorboard``), the loss curves ``RUN/loss.png`` redrawn at every checkpoint. A
  non-finite loss stops the run, and non-finite weights are never checkpointed.
- The run folder is locked while training (``RUN/lock``). ``--resume`` continues the run's own
  lineage only (its ``last`` link, run id and voxels; ``--new-data`` for other voxels) and never
  replaces a later checkpoint without ``--overwrite``; metrics are cut back to the resumed step.
- ``device``: auto (CUDA when torch sees it), cpu, cuda[:i]; the model, the batches (densified and
  augmented there) and bf16 autocast follow it. Checkpoints are device-independent.
- ``RUN/train_config.json`` holds the run's resolved settings: ``peract train --out RUN --resume``
  starts from them (:func:`run_train_config`), so no option has to be retyped. A resume may change
  the :data:`RESUME_CHANGEABLE` settings (recorded in the run's ``data_lineage``); ``--recipe
  RUN/train_config.json`` starts a new run like it (``stages.recipes``).
- DDP: ``torchrun --nproc-per-node N -m peract_cli.main train ...``; only rank 0 writes.
"""
from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import torch

from peract_data.augmentation import AugmentConfig
from peract_data.dataset import TaskUniformSampler, check_contract
from peract_data.actions import check_rotation_convention
from peract_data.errors import SEED_MAX, ArtifactError, option_int
from peract_data.storage import (atomic_file, check_no_overlap, check_writable, locked_folder, make_dirs,
                                 read_manifest, remove_stale, write_atomic, write_error)
from peract_model.checkpoint import (RESUME_FREE_FIELDS, RUN_CONFIG, load_optimizer_state, load_state,
                                     read_checkpoint_meta, resolve_checkpoint, save_checkpoint, step_of,
                                     training_settings, upgrade_meta)
from peract_model.device import bf16_native, check_device, resolve_device
from peract_model.optim import check_finite
from peract_model.peract.config import DEFAULT_PRESET
from peract_model.registry import METHODS, get_method

LOGGERS = ("jsonl", "tensorboard")
TENSORBOARD_DIR = "tensorboard"
FLOAT_FIELDS = ("augment_translation", "augment_yaw_degrees")
RESUME_CHANGEABLE = ("iterations", "checkpoint_every", "threads", "device", "log", "lr", "lr_schedule")
"""Settings ``--resume`` may change (as LeRobot's resume allows): how long and where the run goes on,
what it logs and its learning rate from the resumed step on; the run's lineage records each change
(but a longer run at a constant learning rate, which is bit for bit the run started that long).
The rest (data, network, batch, seed, augmentation, targets, weight decay) would make its checkpoints
mean something else: a new run."""


@dataclass(frozen=True)
class TrainConfig:
    """The training loop's settings; the method's own (network, targets, optimiser) come with its model
    preset. Augmentation defaults to the paper's; the model, steps and batch to a 2-core CPU's."""

    method: str = "peract"
    """The agent (``peract_model.registry``): peract (on voxels), a baseline (image_bc_cnn, image_bc_vit, c2farm_bc) or rvt (on frames)."""
    model: str = DEFAULT_PRESET
    """Model preset of the method (its ``config.py``): network, targets and optimiser; PerAct's voxel size must equal the shards'."""
    iterations: int = 2000
    """Optimiser steps in total (a resumed run continues up to this)."""
    batch_size: int = 4
    """Samples per step and per rank."""
    checkpoint_every: int = 500
    """Steps between checkpoints; the last step is always checkpointed."""
    seed: int = 0
    """Seed of the initial weights and of every step's random draws."""
    augment: bool = True
    """On-the-fly SE(3) augmentation of each batch (``peract_data.augmentation``; Image-BC, on images, has none)."""
    augment_translation: float = 0.125
    """Augmentation: +- metres per axis (paper 0.125)."""
    augment_yaw_degrees: float = 45.0
    """Augmentation: +- degrees of yaw about world z, in 5-degree steps (paper 45; 0 = none)."""
    no_language: bool = False
    """Train with the language features zeroed (the paper's w/o-language ablation)."""
    bf16: bool | None = None
    """bfloat16 autocast on the training device; unset = where it is native (a CUDA GPU with bf16, a CPU with AVX512-BF16 or AMX; emulated bf16 is slower)."""
    channels_last: bool = True
    """Feed voxel grids as channels_last_3d (faster 3D convs on CPU, same results up to rounding)."""
    threads: int = 0
    """torch threads (0 = torch's default)."""
    device: str = "auto"
    """Where to train: auto (CUDA when torch sees a GPU, else the CPU), cpu, cuda or cuda:i. A resumed run may change it."""
    log: str = "jsonl"
    """Metrics log: jsonl (RUN/metrics.jsonl only) or tensorboard (also TensorBoard event files in RUN/tensorboard). A resumed run may change it."""

    def validated(self) -> "TrainConfig":
        """A copy with ``bf16`` resolved; ArtifactError (one line naming the option) for a bad value.
        Every number is checked before anything is written."""
        if self.method not in METHODS:
            raise ArtifactError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        for name in ("iterations", "batch_size", "checkpoint_every"):
            option_int(getattr(self, name), f"--{name.replace('_', '-')}", 1)
        option_int(self.seed, "--seed", 0, SEED_MAX)
        option_int(self.threads, "--threads", 0)
        for name in FLOAT_FIELDS:
            check_finite(getattr(self, name), name)
        if self.augment_yaw_degrees > 180:
            raise ArtifactError(f"--augment-yaw-degrees must be <= 180 (a full turn either way), got {self.augment_yaw_degrees}")
        if self.augment_translation < 0 or self.augment_yaw_degrees < 0:
            raise ArtifactError(f"--augment-translation and --augment-yaw-degrees must be >= 0, got "
                                f"{self.augment_translation} and {self.augment_yaw_degrees}")
        if self.log not in LOGGERS:
            raise ArtifactError(f"--log must be one of {', '.join(LOGGERS)}, got {self.log!r}")
        config = dataclasses.replace(self, device=check_device(self.device))
        if config.bf16 is None:
            config = dataclasses.replace(config, bf16=bf16_native(resolve_device(config.device)))
        return config


def with_method_overrides(cfg, overrides: dict | None):
    """A method config with command-line ``overrides`` of its training groups ({"optimizer": {...},
    "targets": {...}}) applied and validated; ArtifactError where the method has no such group."""
    for group, values in (overrides or {}).items():
        if not values:
            continue
        if not hasattr(cfg, group):
            raise ArtifactError(f"--{next(iter(values)).replace('_', '-')}: {type(cfg).__name__} has no {group} "
                                "(its loss has no such settings); drop the option")
        cfg = cfg.replace(**{group: dataclasses.replace(getattr(cfg, group), **values)})
    return cfg


def run_train_config(run: str | os.PathLike) -> TrainConfig:
    """The settings a run was trained with (``RUN/train_config.json``, else its last checkpoint's),
    in today's layout, fields added since then at their defaults: what ``--resume`` starts from."""
    path = Path(run) / RUN_CONFIG
    if path.is_file():
        saved = upgrade_meta(json.loads(path.read_text()))["train_config"]
    else:
        saved = read_checkpoint_meta(run)["train_config"]   # ArtifactError when there is no run
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in saved.items() if k in known})


def run_shards(run: str | os.PathLike) -> str | None:
    """The voxels artifact a run was trained on (``RUN/train_config.json``), or None."""
    path = Path(run) / RUN_CONFIG
    return json.loads(path.read_text()).get("shards", {}).get("path") if path.is_file() else None


def _step_seed(seed: int, rank: int, step: int, stream: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, stream]).generate_state(1, np.uint64)[0] % (2**63))


def _dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def train(shards_path: str | os.PathLike, run: str | os.PathLike, config: TrainConfig = TrainConfig(), *,
          method_overrides: dict | None = None, resume: bool = False, overwrite: bool = False,
          new_data: bool = False, progress: bool = True) -> dict:
    """Train ``config.method`` on ``shards_path`` (a voxels artifact for PerAct, a frames artifact
    for the baselines) into ``run``; returns the final metrics row. The run folder is locked while
    training. ``method_overrides``: see :func:`with_method_overrides`. ``resume``: continue from
    ``RUN/checkpoints/last`` (with ``overwrite``: discarding the run's later checkpoints);
    ``new_data``: allow resuming on data other than the run's (same data contract)."""
    config = config.validated()
    method = get_method(config.method)
    method.preset(config.model)
    if new_data and not resume:
        raise ArtifactError("--new-data continues a run on other data: use it with --resume")
    summary_writer = _tensorboard_writer_class() if config.log == "tensorboard" else None
    rank, _ = _dist_env()
    device = resolve_device(config.device)
    run = Path(run)
    kind = read_manifest(shards_path)["kind"]
    if kind != method.data_kind:
        raise ArtifactError(f"--method {method.name} trains on a {method.data_kind} artifact (peract "
                            f"{method.data_stage}), but {shards_path} is a {kind} artifact")
    shards = method.open_data(shards_path, device=device)
    check_no_overlap(run, {"shards": shards_path})
    contract = method.contract(shards)
    check_rotation_convention(contract["rotation_convention"], f"{kind} {shards_path}",
                              f"rerun peract {method.data_stage} on its demos")
    model_cfg = with_method_overrides(method.model_config(config.model, contract), method_overrides)
    if kind == "voxels":
        check_batch_memory(config.batch_size, contract["voxel_size"])
    args = (method, shards_path, shards, contract, model_cfg, method_overrides, run, config,
            _Mode(resume, overwrite, new_data, progress), device, summary_writer)
    if rank != 0:
        return _train(*args)
    if resume:
        resolve_checkpoint(run)  # a missing run is refused before anything is written
    elif run.exists() and not run.is_dir():
        raise ArtifactError(f"--out {run} is a file; choose a folder for the run")
    created = not run.exists()
    make_dirs(run, for_out=run)
    check_writable(run)
    locked = False
    try:
        with locked_folder(run):
            locked = True
            return _train(*args)
    except BaseException as e:
        if created and locked and not any((run / "checkpoints").glob("step-*")):
            shutil.rmtree(run, ignore_errors=True)  # a new run that saved nothing leaves nothing
        if isinstance(e, OSError):  # disk full, read-only folder
            raise write_error(e, run) from None
        raise


@dataclass(frozen=True)
class _Mode:
    resume: bool
    overwrite: bool
    new_data: bool
    progress: bool


@dataclass(frozen=True)
class _Start:
    """Where a run starts: its first step, id, data lineage, network and the checkpoint it resumes."""
    step: int
    run_id: str
    lineage: list
    model_cfg: object
    checkpoint: Path | None


def check_batch_memory(batch_size: int, voxel_size: int) -> None:
    """Refuse a batch whose dense voxel grids alone (10 float32 channels of V^3) exceed this
    machine's memory: it would only hang in allocation."""
    need = batch_size * 40 * voxel_size ** 3
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not Linux
        return
    if need > have:
        raise ArtifactError(f"--batch-size {batch_size} needs {need / 2**30:.1f} GiB for the {voxel_size}^3 voxel grids "
                            f"alone, more than this machine's {have / 2**30:.1f} GiB; use a smaller --batch-size")


def _plan_start(method, shards_path, shards, contract: dict, model_cfg, overrides, run: Path, config: TrainConfig,
                mode: _Mode, rank: int) -> _Start:
    """A new run, or where ``--resume`` continues (checked against the saved settings, data and
    later checkpoints); rank 0 clears what the new start replaces."""
    ckpt_dir = run / "checkpoints"
    if rank == 0:
        remove_stale(ckpt_dir, r"\.(?:step-\d+|last)\.tmp-(?P<pid>\d+)(?:-(?P<token>[0-9a-f]+))?")
        remove_stale(run, r"\.best\.tmp-(?P<pid>\d+)")
    if not mode.resume:
        if rank == 0:
            _clear_for_new_run(run, ckpt_dir, mode.overwrite)
        return _Start(0, secrets.token_hex(8), [{"shards": shards.content_id, "from_step": 0}], model_cfg, None)
    last = resolve_checkpoint(run)
    meta = read_checkpoint_meta(last)
    check_contract(meta["data_contract"], contract, f"{method.data_kind} {shards_path}")
    # the run keeps the network it was started with, even if its preset has changed since
    model_cfg = with_method_overrides(method.config_from_dict(meta["model_config"]), overrides)
    changed = _check_same_settings(meta, config, model_cfg, run)
    start_step = int(meta["step"])
    trained_on = meta.get("shards", {}).get("content_id")
    lineage = meta.get("data_lineage") or [{"shards": trained_on, "from_step": 0}]
    if changed:
        lineage = [*lineage, {"shards": trained_on, "from_step": start_step, "changed": changed}]
    if trained_on != shards.content_id:
        if not mode.new_data:
            raise ArtifactError(f"--resume on other voxels: the run trained on shards {trained_on}, {shards_path} "
                                f"is {shards.content_id}; resume with the run's voxels, or pass --new-data to "
                                "continue on these (e.g. fine-tuning; the run records it)")
        if changed:
            lineage[-1]["shards"] = shards.content_id
        else:
            lineage = [*lineage, {"shards": shards.content_id, "from_step": start_step}]
    later = sorted(p for p in ckpt_dir.glob("step-*") if (step_of(p) or 0) > start_step)
    if later and not mode.overwrite:
        raise ArtifactError(f"{ckpt_dir / 'last'} is step {start_step} but the run holds later checkpoints "
                            f"({', '.join(p.name for p in later)}) that resuming would replace; pass --overwrite "
                            "to discard them, or point last at the newest")
    if mode.overwrite and not later:
        raise ArtifactError(f"--overwrite with --resume discards checkpoints after the resumed one, and {run} has "
                            f"none after step {start_step}; drop --overwrite (or --resume, to start over)")
    if rank == 0:
        _discard_after(run, start_step, later)
        _truncate_metrics(run / "metrics.jsonl", start_step)
    return _Start(start_step, meta.get("run_id") or secrets.token_hex(8), lineage, model_cfg, last)


def _check_same_settings(meta: dict, config: TrainConfig, model_cfg, run: Path) -> dict:
    """The settings a resume changes, ``{field: [saved, now]}``: only RESUME_CHANGEABLE ones (fields
    added since the checkpoint was written count as their defaults); any other is refused."""
    def settings(train_config: dict, model_config: dict) -> dict:  # the resume-free fields included
        return {**training_settings(train_config, model_config), **{k: train_config[k] for k in RESUME_FREE_FIELDS}}

    saved = settings({**asdict(TrainConfig()), **meta["train_config"]}, meta["model_config"])
    now = settings(asdict(config), model_cfg.to_dict())
    if saved.get("lr_schedule") == now["lr_schedule"] == "constant":   # running longer at a constant lr: the same run
        saved.pop("iterations", None)
        now.pop("iterations")
    changed = {k: [saved.get(k), now[k]] for k in sorted(now) if saved.get(k) != now[k]}
    fixed = [k for k in changed if k not in RESUME_CHANGEABLE]
    if fixed:
        k = fixed[0]
        raise ArtifactError(
            f"--resume cannot change {', '.join(fixed)} ({k} was {changed[k][0]!r}, now {changed[k][1]!r}): it changes "
            f"what the checkpoints mean; resume with the run's value, or start a new run like this one with "
            f"peract train SHARDS --recipe {run / RUN_CONFIG} --{k.replace('_', '-')} {changed[k][1]} --out NEW_RUN "
            f"(a resume may change {', '.join(RESUME_CHANGEABLE)})")
    return changed


def _clear_for_new_run(run: Path, ckpt_dir: Path, overwrite: bool) -> None:
    if ckpt_dir.exists() and any(ckpt_dir.iterdir()) and not overwrite:
        raise ArtifactError(f"{run} already holds checkpoints; pass --resume to continue or --overwrite to start over")
    if overwrite and run.exists():
        # what the old run made, its validation results and best link included (they would be taken for this run's)
        for name in ("checkpoints", "metrics.jsonl", "loss.png", TENSORBOARD_DIR, "eval", "best"):
            p = run / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()


def _discard_after(run: Path, step: int, later: list[Path]) -> None:
    """Delete the checkpoints after ``step`` (and what was derived from them: their validation
    results, a ``best`` link to one of them); says so."""
    best = run / "best"
    for p in later:
        if best.is_symlink() and os.path.realpath(best) == os.path.realpath(p):
            best.unlink()
        shutil.rmtree(p)
        for res in (run / "eval").glob(f"*/{p.name}.json"):
            res.unlink()
        print(f"note: discarded {p} (after the resumed step {step})", file=sys.stderr)


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep the metrics rows up to ``step``: those after it were made by a run killed before its
    next checkpoint, and the resumed run makes them again."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line if line.endswith("\n") else line + "\n")
        except ValueError:  # a row cut short by the kill
            continue
    write_atomic(path, "".join(keep))


def _train(method, shards_path, shards, contract: dict, model_cfg, overrides, run: Path, config: TrainConfig,
           mode: _Mode, device, summary_writer) -> dict:
    """The training loop of :func:`train` (rank 0: with the run folder locked)."""
    rank, world = _dist_env()
    start = _plan_start(method, shards_path, shards, contract, model_cfg, overrides, run, config, mode, rank)
    model_cfg = start.model_cfg
    if config.threads:
        torch.set_num_threads(config.threads)
    ddp = world > 1
    if ddp:
        import torch.distributed as dist  # only for torchrun

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    model, optimizer, net = _build(method, model_cfg, config.seed, device, start.checkpoint, ddp)
    sampler = TaskUniformSampler(shards.task_ids, config.batch_size, seed=config.seed)
    augment = AugmentConfig(translation=config.augment_translation,
                            yaw_degrees=config.augment_yaw_degrees) if config.augment else None
    meta_base = {"model_config": model_cfg.to_dict(), "data_contract": contract, "train_config": asdict(config),
                 "shards": {"path": str(shards_path), "content_id": shards.content_id}, "world_size": world,
                 "run_id": start.run_id, "data_lineage": start.lineage}
    log = _RunLog(run, config, method.name, start.step, summary_writer, mode.progress) if rank == 0 else None
    if rank == 0:
        write_atomic(run / RUN_CONFIG, json.dumps(meta_base, indent=2, sort_keys=True))

    def autocast():
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(config.bf16))

    def make_batch(step: int):
        idx = sampler.draw(np.random.default_rng(_step_seed(config.seed, rank, step, 0)))
        batch = method.batch(shards, idx, model_cfg, augment, np.random.default_rng(_step_seed(config.seed, rank, step, 1)))
        if config.no_language:
            _zero_language(batch)
        return idx, batch

    row: dict = {}
    saved_step = start.step if mode.resume else None
    model.train()
    batches = _BatchesAhead(make_batch, start.step, config.iterations)
    try:
        for step in range(start.step, config.iterations):
            t0 = time.perf_counter()
            idx, batch = batches.take(step)
            t1 = time.perf_counter()
            torch.manual_seed(_step_seed(config.seed, rank, step, 2))
            lr = model_cfg.optimizer.learning_rate(step, config.iterations)
            for group in optimizer.param_groups:
                group["lr"] = lr
            losses = method.losses(net, batch, model_cfg, device, autocast, config.channels_last)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise ArtifactError(f"loss became {loss.item()} at step {step}; training stopped, "
                                    + _last_good(run / "checkpoints", saved_step))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            t2 = time.perf_counter()
            row = {"step": step + 1, **{k: float(v.detach()) for k, v in losses.items()}, "lr": lr,
                   "step_time": t2 - t1, "data_time": t1 - t0}
            if log is not None:
                log.write(row)
                done = step + 1
                if done % config.checkpoint_every == 0 or done == config.iterations:
                    _save(run, done, model, optimizer, {**meta_base, "metrics": row}, saved_step)
                    log.checkpointed()
                    saved_step = done
        if ddp and row:
            row["replica_max_diff"] = _replica_max_diff(model)
            row["last_indices"] = [int(i) for i in idx]
    finally:
        batches.close()
        if log is not None:
            log.close()
        if ddp:
            import torch.distributed as dist  # only for torchrun

            dist.destroy_process_group()
    if log is not None and not log.plotted:
        plot_loss_curve(run / "metrics.jsonl", run / "loss.png")
    return row


class _BatchesAhead:
    """Each step's batch, made by ``make(step)`` one step ahead in a background thread while the
    current step trains. A batch depends on its step's seeds alone, so this changes no number of a
    run (nor its resume); the data time left in the metrics is the wait for it."""

    def __init__(self, make, start: int, stop: int):
        self._make, self._stop = make, stop
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="peract-batch")
        self._next = self._pool.submit(make, start) if start < stop else None

    def take(self, step: int):
        made = self._next.result()
        self._next = self._pool.submit(self._make, step + 1) if step + 1 < self._stop else None
        return made

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _build(method, model_cfg, seed: int, device, checkpoint: Path | None, ddp: bool):
    """(model, its optimiser, the module to call: the model or its DDP wrapper), from ``seed`` or
    with the weights and optimiser state of ``checkpoint``."""
    torch.manual_seed(seed)
    model = method.build(model_cfg).to(device)
    optimizer = model_cfg.optimizer.build(model.parameters())
    if checkpoint is not None:
        load_state(model, checkpoint, device)
        optimizer.load_state_dict(load_optimizer_state(checkpoint))
    if not ddp:
        return model, optimizer, model
    from torch.nn.parallel import DistributedDataParallel  # only for torchrun

    return model, optimizer, DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def _zero_language(batch: dict) -> None:
    """The w/o-language ablation: zero features and one neutral token, so attention has something to attend to."""
    lang, mask = torch.zeros_like(batch["lang_tokens"]), torch.zeros_like(batch["lang_mask"])
    mask[:, 0] = True
    batch["lang_tokens"], batch["lang_mask"] = lang, mask


def _save(run: Path, step: int, model, optimizer, meta: dict, saved_step: int | None) -> None:
    """A checkpoint of ``step``; non-finite weights are never checkpointed."""
    if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
        raise ArtifactError(f"the weights became non-finite at step {step}; training stopped, "
                            + _last_good(run / "checkpoints", saved_step))
    save_checkpoint(run, step, model, optimizer, meta)


class _RunLog:
    """Rank 0's outputs of a run while it trains: metrics.jsonl, TensorBoard events, the progress
    bar, and the loss picture redrawn at every checkpoint."""

    def __init__(self, run: Path, config: TrainConfig, name: str, start_step: int, summary_writer, progress: bool):
        self.run = run
        self.metrics = open(run / "metrics.jsonl", "a")
        # purge_step: a resumed run's events replace those a crash left after its checkpoint
        self.tb = None if summary_writer is None else summary_writer(
            str(run / TENSORBOARD_DIR), purge_step=start_step + 1 if start_step else None)
        self.bar = None
        if progress:
            from tqdm import tqdm  # the progress bar only

            self.bar = tqdm(total=config.iterations, initial=start_step, desc=f"train {name}", unit="step")
        self.plotted = False

    def write(self, row: dict) -> None:
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.tb is not None:
            _log_tensorboard(self.tb, row)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{row['loss']:.3f}")

    def checkpointed(self) -> None:
        plot_loss_curve(self.run / "metrics.jsonl", self.run / "loss.png")   # the picture follows the run
        self.plotted = True
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.metrics.close()
        if self.tb is not None:
            self.tb.close()


def _tensorboard_writer_class():
    """``torch.utils.tensorboard.SummaryWriter``; ArtifactError naming the extra when it is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ArtifactError("--log tensorboard needs the tensorboard package: pip install 'peract[tensorboard]' "
                            "(or pip install tensorboard)") from None
    return SummaryWriter


def _log_tensorboard(tb, row: dict) -> None:
    """One metrics row as TensorBoard scalars: loss/*, accuracy/*, lr, time/*."""
    step = row["step"]
    for k, v in row.items():
        if k.startswith("loss"):
            tb.add_scalar("loss/" + (k[5:] or "total"), v, step)
        elif k.startswith("acc_"):
            tb.add_scalar("accuracy/" + k[4:], v, step)
    tb.add_scalar("lr", row["lr"], step)
    tb.add_scalar("time/step_s", row["step_time"], step)
    tb.add_scalar("time/data_s", row["data_time"], step)


def _last_good(ckpt_dir: Path, step: int | None) -> str:
    if step is None:
        return "no checkpoint was written (check --lr and the data)"
    return f"the last good checkpoint is {ckpt_dir / 'last'} (step {step})"


def _replica_max_diff(model) -> float:
    """Largest difference of any parameter between DDP replicas (0.0 when they agree)."""
    import torch.distributed as dist  # only for torchrun

    flat = torch.cat([p.detach().reshape(-1).float().cpu() for p in model.parameters()])
    gathered = [torch.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    return float(max((g - flat).abs().max() for g in gathered))


def read_metrics(path: str | os.PathLike) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


LOSS_CURVES = {"loss": "total", "loss_trans": "translation", "loss_rot": "rotation", "loss_grip": "gripper",
               "loss_collide": "collision"}
OTHER_METHODS_LOSS_CURVES = {"loss_pos": "position (Image-BC, MSE)",
                             "loss_trans_coarse": "translation, first stage (RVT zoom)"}
"""Curves only another method's metrics have (drawn after PerAct's where present)."""
ACCURACY_CURVES = {"acc_trans_1vox": "translation within 1 voxel", "acc_rot": "rotation (3 axes exact)",
                   "acc_grip": "gripper", "acc_collide": "collision"}
OTHER_METHODS_ACCURACY_CURVES = {"acc_trans_coarse_1vox": "translation within 1 cell, first stage (RVT zoom)"}


def _smooth(values: list[float], window: int) -> np.ndarray:
    """Trailing mean over ``window`` steps (fewer at the start)."""
    v = np.asarray(values, np.float64)
    c = np.cumsum(np.insert(v, 0, 0.0))
    n = np.minimum(np.arange(1, len(v) + 1), window)
    return (c[1:] - c[np.arange(1, len(v) + 1) - n]) / n


def loss_figure(rows: list[dict], title: str = ""):
    """The training curves of ``rows`` (metrics.jsonl): losses (log scale) and accuracies of the
    batches, each per step (faint) and as a trailing mean (bold); returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    steps = [r["step"] for r in rows]
    window = max(1, len(rows) // 20)
    fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, curves, ylabel in ((ax_loss, {**LOSS_CURVES, **OTHER_METHODS_LOSS_CURVES}, "loss (cross-entropy)"),
                               (ax_acc, {**ACCURACY_CURVES, **OTHER_METHODS_ACCURACY_CURVES},
                                "accuracy on the training batch")):
        for i, (key, label) in enumerate(curves.items()):
            if key not in rows[0]:
                continue
            values = [r[key] for r in rows]
            colour = f"C{i}"
            ax.plot(steps, values, color=colour, lw=0.6, alpha=0.3)
            ax.plot(steps, _smooth(values, window), color=colour, lw=2 if key == "loss" else 1.4, label=label)
        ax.set_xlabel("training step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    ax_loss.set_yscale("log")
    ax_loss.set_title("Training loss")
    ax_acc.set_ylim(-0.02, 1.02)
    ax_acc.set_title("Training accuracy")
    fig.suptitle((title + ": " if title else "") + f"step {steps[-1]}, lr {rows[-1].get('lr', float('nan')):.2g}"
                 + (f" (bold: mean of the last {window} steps)" if window > 1 else ""), fontsize=11)
    fig.tight_layout()
    return fig


def plot_loss_curve(metrics_path: Path, png: Path) -> None:
    """Draw ``loss_figure`` of a run's metrics into ``png`` (replaced atomically)."""
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    if not rows:
        return
    fig = loss_figure(rows, title=Path(metrics_path).resolve().parent.name)
    try:
        with atomic_file(png) as tmp:
            fig.savefig(tmp, dpi=100)
    finally:
        plt.close(fig)


__all__ = ["TrainConfig", "train", "with_method_overrides", "LOGGERS", "read_metrics", "run_train_config", "run_shards",
           "loss_figure", "plot_loss_curve"]
