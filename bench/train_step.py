"""Benchmark PerceiverActor train steps and inference on this machine (not a test).

    .venv/bin/python bench/train_step.py                                  # smoke,cpu; B 1,4; all variants; the baselines
    .venv/bin/python bench/train_step.py --presets cpu --batch-sizes 4 --dtypes fp32 --layouts channels_last --alloc tcmalloc
    .venv/bin/python bench/train_step.py --presets paper --batch-sizes 1 --dtypes bf16 --layouts channels_last --iters 1 --warmup 1 --split paper
    .venv/bin/python bench/train_step.py --device cuda --presets paper --batch-sizes 1,16 --dtypes fp32,bf16 --layouts contiguous

For every (allocator, preset, batch size, dtype, layout) one fresh worker process measures:

* ``train``: one train step = forward + ``peract_loss`` + backward + LAMB step
  (``pytorch_optimizer.Lamb``, lr 5e-4, weight decay 1e-6): min and median over ``--iters`` timed
  steps after ``--warmup``, in each of ``--rounds`` interleaved passes over all configurations;
* ``infer``: ``PerActPolicy.act`` latency (eval, no grad), min and median;
* peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) after the inference runs (they come
  first) and after the train steps (the process peak).

``--device cuda[:i]`` (or ``auto``) runs everything on that GPU (``torch.cuda.synchronize`` before
each clock read; the allocator variants are then moot, so glibc only) and reports the peak GPU
memory and the inference rate (calls per second at batch 1 = frames per second of the agent's
network). The paper reports 2.23 fps inference on a Titan X, RVT re-measured 4.9 fps.

The other methods (``--methods``, ``peract_model.registry``: the baselines and RVT) get the same
train step (forward + their loss + backward + LAMB) and inference (eval forward) on synthetic inputs
shaped as the ``default`` recipe's data, at ``--method-preset`` (cpu), and a table of ratios against
PerAct's ``cpu`` preset measured in the same run (on ``--device`` too), with the training samples per
second; RVT's per-batch rendering of its views (with the zoom, both stages') is timed too and counted
in its samples per second, and its inference is its ``act`` on a cloud whose views are rendered
(with the zoom: both stages, the cube's rendering included).

Variants: fp32 vs bf16 autocast (``torch.autocast(device type, torch.bfloat16)``), contiguous vs
``channels_last_3d`` (model and voxel grid), glibc malloc vs tcmalloc (``LD_PRELOAD`` of
``libtcmalloc_minimal.so.4`` in the worker's environment; Debian ``libtcmalloc-minimal4``).
Ratios are against the baseline of the same preset and batch size measured in the same run:
glibc, fp32, contiguous, or the closest variant measured when that one was not run
(``x`` > 1 = faster), from the wall-time minima and from the process-CPU-time minima. On a shared
machine other processes inflate wall medians far more than minima; with ``--threads 1`` the CPU
time (user + sys, which includes glibc's page faults) is nearly independent of the other load.

``--split PRESET`` times the forward of each submodule (forward hooks) and the backward of the
decoder convolutions (full backward hooks) for one sample, and prints the hand count of
multiply-accumulates per component (``peract_model.estimate_macs``): the share of the dense
full-resolution decoder convolutions versus the rest. Results: docs/experiments.md, "Train step
time".
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TCMALLOC_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4",
                       "/usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4")


def find_tcmalloc() -> str | None:
    return next((p for p in TCMALLOC_CANDIDATES if os.path.exists(p)), None)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # KiB on Linux


# ----------------------------------------------------------------------------------------------
# Worker: one configuration in this process
# ----------------------------------------------------------------------------------------------

def get_preset(name: str, **overrides):
    """PerAct's preset ``name`` (``peract_model.peract.config.PRESETS``) with ``overrides``, validated."""
    from peract_model.peract.config import PRESETS

    if name not in PRESETS:
        raise KeyError(f"unknown model preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name].validate()


def _setup(preset: str, batch: int, threads: int, channels_last: bool, seed: int = 0,
           overrides: dict | None = None, device: str = "cpu"):
    import torch
    from peract_model.peract.modeling import PerceiverActor

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    cfg = get_preset(preset, **(overrides or {}))
    model = PerceiverActor(cfg)
    n = cfg.voxel_size
    g = torch.Generator().manual_seed(seed)
    voxels = torch.randn(batch, cfg.in_channels, n, n, n, generator=g)
    proprio = torch.rand(batch, cfg.proprio_dim, generator=g)
    lang = torch.randn(batch, cfg.lang_tokens, cfg.lang_dim, generator=g)
    mask = torch.zeros(batch, cfg.lang_tokens, dtype=torch.bool)
    mask[:, :12] = True
    if channels_last:
        model = model.to(memory_format=torch.channels_last_3d)
        voxels = voxels.contiguous(memory_format=torch.channels_last_3d)
    targets = {
        "trans_index": torch.randint(0, n, (batch, 3), generator=g),
        "rot_bins": torch.randint(0, cfg.rotation_bins, (batch, 3), generator=g),
        "grip": torch.randint(0, 2, (batch,), generator=g),
        "collide": torch.randint(0, 2, (batch,), generator=g),
    }
    dev = torch.device(device)
    if dev.type != "cpu":
        model = model.to(dev)
        voxels, proprio, lang, mask = (t.to(dev) for t in (voxels, proprio, lang, mask))
        targets = {k: v.to(dev) for k, v in targets.items()}
    return cfg, model, (voxels, proprio, lang, mask), targets


def _sync(device: str) -> None:
    """Wait for the GPU's queued work, so a clock read after it measures it."""
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize(device)


def _time_calls(call, spec: dict, device: str) -> tuple[list[float], list[float], list]:
    """Call ``call()`` warmup + iters times: the wall and process-CPU seconds of each call after the
    warm-up, and every call's return value."""
    wall, cpu, returned = [], [], []
    for i in range(spec["warmup"] + spec["iters"]):
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        returned.append(call())
        _sync(device)
        if i >= spec["warmup"]:
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return wall, cpu, returned


def _time_training(model, loss_fn, spec: dict, device: str):
    """(wall times, CPU times, losses) of LAMB train steps (lr 5e-4, weight decay 1e-6) on ``loss_fn()``."""
    from pytorch_optimizer import Lamb

    model.train()
    opt = Lamb(model.parameters(), lr=5e-4, weight_decay=1e-6)

    def step():
        loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach()

    train, train_cpu, losses = _time_calls(step, spec, device)
    return train, train_cpu, [loss.item() for loss in losses]


def _spec_setup(spec: dict):
    """:func:`_setup` of a worker's spec: (config, model, inputs, targets)."""
    return _setup(spec["preset"], spec["batch"], spec["threads"], spec["layout"] == "channels_last",
                  overrides=spec.get("overrides"), device=spec.get("device", "cpu"))


def run_worker(spec: dict) -> dict:
    import torch
    from peract_model.losses import peract_loss
    from peract_model.peract.cost import count_parameters
    from peract_model.peract.modeling import PerActPolicy

    bf16, device, (cfg, model, inputs, targets) = spec["dtype"] == "bf16", spec.get("device", "cpu"), _spec_setup(spec)
    dev_type = device.split(":")[0]
    autocast = (lambda: torch.autocast(dev_type, dtype=torch.bfloat16)) if bf16 else None

    # inference first, so the RSS read after it is the inference peak
    agent = PerActPolicy(model, autocast_dtype=torch.bfloat16 if bf16 else None)
    infer, infer_cpu, _ = _time_calls(lambda: agent.act(*inputs), spec, device)
    rss_infer = _rss_mb()

    def loss():
        with autocast() if autocast else contextlib.nullcontext():
            out = model(*inputs)
        return peract_loss(out, targets, with_metrics=False)["loss"]

    train, train_cpu, losses = _time_training(model, loss, spec, device)
    return {**spec, "params": count_parameters(cfg), "train_all": train, "infer_all": infer,
            "train_cpu_all": train_cpu, "infer_cpu_all": infer_cpu,
            "rss_infer_mb": rss_infer, "rss_peak_mb": _rss_mb(),
            "loss_first": losses[0], "loss_last": losses[-1],
            "gpu_peak_mb": torch.cuda.max_memory_allocated(device) / 2**20 if dev_type == "cuda" else None,
            "ld_preload": os.environ.get("LD_PRELOAD", "")}


BENCH_CONTRACT = {"voxel_size": 40, "language_dim": 384, "episode_length": 25, "image_size": 128,
                  "cameras": ["front", "left_shoulder", "right_shoulder", "wrist"], "rotation_bins": 72}
"""What the methods' models are fitted to: the ``default`` recipe's data (MiniLM, 128 px, 4 cameras)."""


def _method_batch(method: str, cfg, batch: int, g) -> dict:
    """A synthetic training batch of a baseline, shaped as ``peract_model.registry`` builds them."""
    import torch
    from peract_data.scene import SCENE_BOUNDS

    lang = torch.randn(batch, 77, BENCH_CONTRACT["language_dim"], generator=g)
    mask = torch.zeros(batch, 77, dtype=torch.bool)
    mask[:, :12] = True
    out = {"proprio": torch.rand(batch, 4, generator=g), "lang_tokens": lang, "lang_mask": mask,
           "rot_bins": torch.randint(0, 72, (batch, 3), generator=g), "grip": torch.randint(0, 2, (batch,), generator=g),
           "collide": torch.randint(0, 2, (batch,), generator=g)}
    if method.startswith("image_bc"):
        n = cfg.image_size
        return {**out, "image": torch.randn(batch, 6, n, n, generator=g), "target": torch.rand(batch, 9, generator=g),
                "bounds": SCENE_BOUNDS}
    if method == "rvt":
        return {**out, **_rvt_batch(cfg, batch, g)}
    for i, n in enumerate(cfg.voxel_sizes):                # ~4 % occupied grids, as the scenes
        grid = torch.zeros(batch, 10, n, n, n)
        occ = torch.rand(batch, 1, n, n, n, generator=g) < 0.04
        grid[:, :6] = torch.rand(batch, 6, n, n, n, generator=g) * occ
        grid[:, 6:7] = occ.float()
        grid[:, 7:] = torch.rand(batch, 3, n, n, n, generator=g)
        out.setdefault("grids", []).append(grid)
        out[f"trans_index{i}"] = torch.randint(0, n, (batch, 3), generator=g)
        out[f"trans_coord{i}"] = out[f"trans_index{i}"].float()
    return out


def _rvt_batch(cfg, batch: int, g) -> dict:
    """RVT's inputs: the fused clouds of the default recipe's cameras (4 x 128^2 points, 70 % in the
    scene bounds) rendered to its views (``peract_model.rvt.modeling.render_targets``), and its targets."""
    import numpy as np
    import torch
    from peract_data.scene import SCENE_BOUNDS
    from peract_model.rvt.modeling import render_targets

    cams, side = len(BENCH_CONTRACT["cameras"]), BENCH_CONTRACT["image_size"]
    lo, hi = torch.tensor(SCENE_BOUNDS[:3]), torch.tensor(SCENE_BOUNDS[3:])
    points = lo + (torch.rand(batch, cams * side * side, 3, generator=g) * 1.2 - 0.1) * (hi - lo)
    rgb = torch.randint(0, 256, points.shape, generator=g, dtype=torch.uint8)
    positions = (lo + torch.rand(batch, 3, generator=g) * (hi - lo)).double().numpy()
    return {"cloud": (points, rgb, positions, SCENE_BOUNDS),
            **render_targets(points, rgb, positions, SCENE_BOUNDS, cfg, np.random.default_rng(0))}


def run_method_worker(spec: dict) -> dict:
    """A baseline's train step (forward + its loss + backward + LAMB) and inference (eval forward,
    no grad; C2F-ARM's on-the-fly voxelization not included), as :func:`run_worker` for PerAct."""
    import torch
    from peract_data.scene import SCENE_BOUNDS
    from peract_model.registry import count_parameters, get_method

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    method = get_method(spec["method"])
    cfg = method.model_config(spec["method_preset"], {**BENCH_CONTRACT, "tasks": [], "scene_bounds": SCENE_BOUNDS})
    device = spec.get("device", "cpu")
    dev = torch.device(device)
    model = method.build(cfg).to(dev)
    batch = _method_batch(spec["method"], cfg, spec["batch"], torch.Generator().manual_seed(0))
    bf16 = spec["dtype"] == "bf16"

    def autocast():
        return torch.autocast(dev.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    first = [g.to(dev) for g in batch["grids"]] if "grids" in batch else batch.get("views", batch.get("image")).to(dev)
    inputs = [first, batch["proprio"].to(dev), batch["lang_tokens"].to(dev), batch["lang_mask"].to(dev)]
    model.eval()
    cloud = batch.get("cloud")                   # RVT acts on the cloud (with the zoom, its cube is rendered)
    if cloud is not None:
        points, rgb, positions, bounds = cloud
        points, rgb = points.to(dev), rgb.to(dev)

    def infer_call():
        with torch.no_grad(), autocast():
            if cloud is None:
                model(*inputs)
            else:
                model.act(points, rgb, bounds, *inputs[1:], views=first)

    infer, infer_cpu, _ = _time_calls(infer_call, spec, device)
    rss_infer = _rss_mb()
    train, train_cpu, losses = _time_training(   # channels_last grids for C2F-ARM, as training
        model, lambda: method.losses(model, batch, cfg, dev, autocast, True)["loss"], spec, device)
    render = None
    if cloud is not None:                        # RVT renders every batch's views: timed on its own
        import numpy as np
        from peract_model.rvt.modeling import render_targets

        render = _time_calls(lambda: render_targets(points, rgb, positions, bounds, cfg, np.random.default_rng(0)),
                             spec, device)[0]
    return {**spec, "params": count_parameters(model), "train_all": train, "infer_all": infer, "render_all": render,
            "train_cpu_all": train_cpu, "infer_cpu_all": infer_cpu, "rss_infer_mb": rss_infer,
            "rss_peak_mb": _rss_mb(), "loss_first": losses[0], "loss_last": losses[-1],
            "gpu_peak_mb": torch.cuda.max_memory_allocated(device) / 2**20 if dev.type == "cuda" else None,
            "ld_preload": os.environ.get("LD_PRELOAD", "")}


def print_methods(rows: list[dict]) -> None:
    """Each baseline against PerAct's ``cpu`` preset of the same batch, dtype and allocator (its
    channels_last variant, what training runs, where measured)."""
    base = {}
    for r in rows:
        if r.get("method") or r["preset"] != "cpu" or "error" in r:
            continue
        key = (r["batch"], r["dtype"], r["alloc"])
        if key not in base or r["layout"] == "channels_last":
            base[key] = r
    ms = [r for r in rows if r.get("method")]
    if not ms:
        return
    hdr = (f"\n{'method (preset)':<26}{'B':>3} {'alloc':<9}{'dtype':<6}{'params':>10}{'train min':>10}{'cpu':>7}"
           f"{'x cpu':>7}{'infer min':>10}{'x cpu':>7}{'render':>8}{'samples/s':>10}{'x cpu':>7}{'RSS peak':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in ms:
        head = f"{r['method'] + ' (' + r['method_preset'] + ')':<26}{r['batch']:>3} {r['alloc']:<9}{r['dtype']:<6}"
        if "error" in r:
            print(head + f" ERROR {r['error']}")
            continue
        b = base.get((r["batch"], r["dtype"], r["alloc"]))
        xt = f"{b['train_min_s'] / r['train_min_s']:7.2f}" if b else f"{'-':>7}"
        xi = f"{b['infer_min_s'] / r['infer_min_s']:7.2f}" if b else f"{'-':>7}"
        render = min(r["render_all"]) if r.get("render_all") else 0.0
        rate = r["batch"] / (r["train_min_s"] + render)
        xs = f"{rate / (b['batch'] / b['train_min_s']):7.2f}" if b else f"{'-':>7}"
        print(head + f"{r['params']:>10,}{r['train_min_s']:10.3f}{r['train_cpu_min_s']:7.3f}{xt}"
              f"{r['infer_min_s']:10.3f}{xi}{render:8.3f}{rate:10.1f}{xs}{r['rss_peak_mb']:9.0f}")
    print("x cpu = PerAct cpu preset's time / the method's (wall minima, same run; > 1 = the method is faster);\n"
          "render = RVT's views of one batch (min); samples/s = batch / (train step + render), its x cpu against\n"
          "PerAct's cpu batch / train step (PerAct's voxelization is not timed: the ratio is RVT's lower bound)")


def aggregate(results: list[dict]) -> dict:
    """Merge the rounds of one configuration: min and median over every timed iteration."""
    ok = [r for r in results if "error" not in r]
    if not ok:
        return results[-1]
    r = dict(ok[0])
    r["train_all"] = [t for x in ok for t in x["train_all"]]
    r["infer_all"] = [t for x in ok for t in x["infer_all"]]
    r["train_s"], r["train_min_s"] = statistics.median(r["train_all"]), min(r["train_all"])
    r["infer_s"], r["infer_min_s"] = statistics.median(r["infer_all"]), min(r["infer_all"])
    for k in ("train_cpu", "infer_cpu"):
        r[f"{k}_all"] = [t for x in ok for t in x[f"{k}_all"]]
        r[f"{k}_min_s"] = min(r[f"{k}_all"])
    r["render_all"] = [t for x in ok for t in (x.get("render_all") or [])]
    r["rss_infer_mb"] = max(x["rss_infer_mb"] for x in ok)
    r["rss_peak_mb"] = max(x["rss_peak_mb"] for x in ok)
    r["rounds"] = len(ok)
    return r


def run_split(spec: dict) -> dict:
    """Per-submodule forward time (hooks) and decoder-conv backward time for one sample."""
    import torch
    from peract_model.losses import peract_loss
    from peract_model.peract.cost import estimate_macs

    bf16, device, (cfg, model, inputs, targets) = spec["dtype"] == "bf16", spec.get("device", "cpu"), _spec_setup(spec)
    groups = {
        "voxel_encoder": ["voxel_encoder"], "patchify": ["patchify"],
        "perceiver": ["encoder_cross", "layers", "decoder_cross"],
        # a kernel-1 post-upsampling conv runs on the patch grid (peract_model/peract/modeling.py)
        "decoder_patch": ["up_conv"] + (["full_conv"] if cfg.decoder_kernel == 1 else []),
        "decoder_full_res": (["full_conv"] if cfg.decoder_kernel > 1 else []) + ["fuse", "trans_head"],
        "heads": ["head_mlp", "rot_head", "grip_head", "collide_head"],
    }
    fwd = {k: 0.0 for k in groups}
    bwd = {k: 0.0 for k in ("decoder_patch", "decoder_full_res")}
    starts = {}

    def hooks(group, name, mod, backward):
        def pre(m, *a):
            starts[(name, "f")] = time.perf_counter()

        def post(m, *a):
            fwd[group] += time.perf_counter() - starts[(name, "f")]

        mod.register_forward_pre_hook(pre)
        mod.register_forward_hook(post)
        if backward:
            def bpre(m, grad_out):
                starts[(name, "b")] = time.perf_counter()

            def bpost(m, grad_in, grad_out):
                bwd[group] += time.perf_counter() - starts[(name, "b")]

            mod.register_full_backward_pre_hook(bpre)
            mod.register_full_backward_hook(bpost)

    for group, names in groups.items():
        for name in names:
            mod = getattr(model, name)
            if isinstance(mod, torch.nn.ModuleList):      # never called itself: hook its members
                for i, sub in enumerate(mod):
                    hooks(group, f"{name}.{i}", sub, group in bwd)
            elif mod is not None:
                hooks(group, name, mod, group in bwd)

    # the trilinear upsampling is a function, not a module: time it by wrapping the model's
    import peract_model.peract.modeling as perceiver
    fwd["upsample"] = 0.0
    upsample = perceiver.upsample_trilinear

    def timed_upsample(*a, **k):
        t = time.perf_counter()
        y = upsample(*a, **k)
        fwd["upsample"] += time.perf_counter() - t
        return y

    perceiver.upsample_trilinear = timed_upsample
    model.train()
    ctx = (lambda: torch.autocast(device.split(":")[0], dtype=torch.bfloat16)) if bf16 else None
    result = None
    for it in range(spec["warmup"] + 1):
        for d in (fwd, bwd):
            for k in d:
                d[k] = 0.0
        t0 = time.perf_counter()
        if ctx:
            with ctx():
                out = model(*inputs)
        else:
            out = model(*inputs)
        t1 = time.perf_counter()
        loss = peract_loss(out, targets, with_metrics=False)["loss"]
        loss.backward()
        t2 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        result = {"forward_s": t1 - t0, "backward_s": t2 - t1, "fwd": dict(fwd), "bwd": dict(bwd)}
    result["macs"] = estimate_macs(cfg)
    return {**spec, **result}


# ----------------------------------------------------------------------------------------------
# Parent: spawn workers, print the table
# ----------------------------------------------------------------------------------------------

def spawn(spec: dict, tcmalloc: str | None, mode: str = "worker", timeout: float = 3600) -> dict:
    env = dict(os.environ)
    env.pop("LD_PRELOAD", None)
    if tcmalloc:
        env["LD_PRELOAD"] = tcmalloc
    env["OMP_NUM_THREADS"] = str(spec["threads"])
    cmd = [sys.executable, str(Path(__file__).resolve()), f"--{mode}", json.dumps(spec)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        return {**spec, "error": (proc.stderr or proc.stdout).strip().splitlines()[-1:]}
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["wall_s"] = time.perf_counter() - t0
    return res


def print_table(rows: list[dict]):
    # baseline per (preset, batch): glibc fp32 contiguous, else the closest variant measured
    def rank(r):
        return (r["alloc"] != "glibc", r["dtype"] != "fp32", r["layout"] != "contiguous")

    base = {}
    for r in rows:
        key = (r["preset"], r["batch"])
        if "error" not in r and (key not in base or rank(r) < rank(base[key])):
            base[key] = r
    for (preset, batch), b in base.items():
        if rank(b) != (False, False, False):
            print(f"note: baseline of {preset} B{batch} is {b['alloc']} {b['dtype']} {b['layout']}")
    hdr = (f"{'preset':<9}{'B':>3} {'alloc':<9}{'dtype':<6}{'layout':<14}"
           f"{'train min':>10}{'med':>7}{'cpu':>7}{'x':>6}{'x cpu':>6}"
           f"{'infer min':>10}{'med':>7}{'cpu':>7}{'x':>6}{'x cpu':>6}{'RSS inf':>9}{'RSS peak':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        head = f"{r['preset']:<9}{r['batch']:>3} {r['alloc']:<9}{r['dtype']:<6}{r['layout']:<14}"
        if "error" in r:
            print(head + f" ERROR {r['error']}")
            continue
        b = base.get((r["preset"], r["batch"]))
        cols = ""
        for k in ("train", "infer"):
            x = b[f"{k}_min_s"] / r[f"{k}_min_s"]
            xc = b[f"{k}_cpu_min_s"] / r[f"{k}_cpu_min_s"]
            cols += f"{r[f'{k}_min_s']:10.3f}{r[f'{k}_s']:7.3f}{r[f'{k}_cpu_min_s']:7.3f}{x:6.2f}{xc:6.2f}"
        print(head + cols + f"{r['rss_infer_mb']:9.0f}{r['rss_peak_mb']:9.0f}")
    print("seconds per step / call; min and median wall time; cpu = min process CPU time (user + sys, "
          "all threads); x = baseline / this (wall min, CPU min); RSS = peak resident MB")
    for r in rows:
        if "error" not in r and r.get("device", "cpu") != "cpu":
            print(f"{r['preset']} B{r['batch']} {r['dtype']} {r['layout']} on {r['device']}: inference "
                  f"{r['batch'] / r['infer_min_s']:.1f} samples/s (median {r['batch'] / r['infer_s']:.1f}), "
                  f"train {r['batch'] / r['train_min_s']:.1f} samples/s, GPU peak {r['gpu_peak_mb']:.0f} MB")


def print_split(r: dict):
    if "error" in r:
        print(f"split ERROR {r['error']}")
        return
    print(f"\nCompute split of preset {r['preset']!r}, batch {r['batch']}, {r['dtype']}, {r['layout']}, "
          f"{r['alloc']} (one train forward + backward, hook timing):")
    fwd, tot = r["fwd"], r["forward_s"]
    other = tot - sum(fwd.values())
    print(f"  forward {tot:.2f} s:")
    for k, v in fwd.items():
        print(f"    {k:<17}{v:8.3f} s {100 * v / tot:6.1f} %")
    print(f"    {'other (cat, relu, pool, embeddings)':<17}{other:8.3f} s {100 * other / tot:6.1f} %")
    bt = r["backward_s"]
    print(f"  backward {bt:.2f} s: decoder_full_res {r['bwd']['decoder_full_res']:.3f} s "
          f"({100 * r['bwd']['decoder_full_res'] / bt:.1f} %), decoder_patch {r['bwd']['decoder_patch']:.3f} s")
    full = fwd["decoder_full_res"] + r["bwd"]["decoder_full_res"]
    print(f"  (load average now {os.getloadavg()[0]:.2f})")
    print(f"  dense full-resolution decoder convs: {full:.2f} s of {tot + bt:.2f} s forward+backward "
          f"({100 * full / (tot + bt):.1f} %)")
    m = r["macs"]
    print("  hand count, GMAC per sample forward:")
    for k, v in m.items():
        print(f"    {k:<17}{v / 1e9:9.2f} {100 * v / m['total']:6.2f} %")


def _arguments(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="smoke,cpu", help="comma-separated; '' = none (e.g. with --split)")
    ap.add_argument("--batch-sizes", default="1,4")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--layouts", default="contiguous,channels_last")
    ap.add_argument("--alloc", default="both", choices=("both", "glibc", "tcmalloc"),
                    help="both: every configuration with and without LD_PRELOAD=tcmalloc")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2,
                    help="run every configuration this many times, interleaved (robust to other load)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--split", default="", help="preset whose compute split to measure (e.g. paper)")
    ap.add_argument("--split-dtype", default="bf16", choices=("fp32", "bf16"))
    ap.add_argument("--split-layout", default="channels_last", choices=("contiguous", "channels_last"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a PerceiverConfig field of every preset (repeatable), e.g. voxel_size=50")
    ap.add_argument("--methods", default="image_bc_cnn,image_bc_vit,c2farm_bc,rvt",
                    help="baselines (peract_model.registry) measured against PerAct's cpu preset; '' = none")
    ap.add_argument("--method-preset", default="cpu", help="the baselines' preset")
    ap.add_argument("--json", default="", help="also write all results to this file")
    ap.add_argument("--device", default="cpu",
                    help="cpu, cuda, cuda:i or auto (cuda when torch sees a GPU): where the network runs")
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    ap.add_argument("--split-worker", default="", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def _device(args) -> str:
    """The device ``--device`` names (auto = CUDA when torch sees a GPU); on a GPU the host allocator
    does not matter, so ``--alloc both`` measures glibc only."""
    import torch

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit(f"--device {args.device}: torch {torch.__version__} sees no CUDA device here")
        device = str(torch.device(device if ":" in device else "cuda:0"))
        print(f"device {device}: {torch.cuda.get_device_name(device)}")
        if args.alloc == "both":
            args.alloc = "glibc"
    elif device != "cpu":
        raise SystemExit(f"--device must be cpu, cuda, cuda:i or auto, got {args.device!r}")
    return device


def main(argv=None):
    args = _arguments(argv)

    if args.worker:
        spec = json.loads(args.worker)
        print(json.dumps(run_method_worker(spec) if spec.get("method") else run_worker(spec)))
        return
    if args.split_worker:
        print(json.dumps(run_split(json.loads(args.split_worker))))
        return

    overrides = {}
    for item in args.set:
        k, _, v = item.partition("=")
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    device = _device(args)
    tc = find_tcmalloc()
    allocs = {"both": ["glibc", "tcmalloc"], "glibc": ["glibc"], "tcmalloc": ["tcmalloc"]}[args.alloc]
    if "tcmalloc" in allocs and not tc:
        print("tcmalloc not found (apt-get install -y libtcmalloc-minimal4); glibc only")
        allocs = [a for a in allocs if a != "tcmalloc"] or ["glibc"]
    import torch
    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, "
          f"tcmalloc: {tc or 'absent'}, iters {args.iters} after {args.warmup} warm-up, "
          f"load average {os.getloadavg()[0]:.2f} (other processes skew timings: compare ratios "
          f"of runs made together; 'x' uses minima)")
    presets = [p for p in args.presets.split(",") if p]
    methods = [m for m in args.methods.split(",") if m]
    if methods and "cpu" not in presets:
        presets.append("cpu")                  # the baselines' ratios are against it
    for preset in presets + ([args.split] if args.split else []):
        get_preset(preset, **overrides)          # fail fast on unknown names / bad overrides
    specs = []
    for preset in presets:
        for batch in [int(b) for b in args.batch_sizes.split(",")]:
            for alloc in allocs:
                for dtype in args.dtypes.split(","):
                    for layout in args.layouts.split(","):
                        specs.append(dict(preset=preset, batch=batch, dtype=dtype, layout=layout,
                                          alloc=alloc, threads=args.threads, iters=args.iters,
                                          warmup=args.warmup, overrides=overrides, device=device))
    for method in methods:
        for batch in [int(b) for b in args.batch_sizes.split(",")]:
            for alloc in allocs:
                for dtype in args.dtypes.split(","):
                    specs.append(dict(preset=f"{method}:{args.method_preset}", method=method,
                                      method_preset=args.method_preset, batch=batch, dtype=dtype,
                                      layout="contiguous", alloc=alloc, threads=args.threads, iters=args.iters,
                                      warmup=args.warmup, device=device))
    results = [[] for _ in specs]
    for rnd in range(args.rounds):
        for spec, res in zip(specs, results):
            r = spawn(spec, tc if spec["alloc"] == "tcmalloc" else None)
            res.append(r)
            msg = r.get("error") or (f"train {min(r['train_all']):.3f} s, infer {min(r['infer_all']):.3f} s, "
                                     f"peak {r['rss_peak_mb']:.0f} MB")
            print(f"  round {rnd + 1}: {spec['preset']} B{spec['batch']} {spec['alloc']} {spec['dtype']} "
                  f"{spec['layout']}: {msg} (load {os.getloadavg()[0]:.2f})", flush=True)
    rows = [aggregate(res) for res in results]
    if rows:
        from peract_model.peract.cost import count_parameters
        print()
        for preset in dict.fromkeys(r["preset"] for r in rows if not r.get("method")):
            print(f"{preset}: {count_parameters(get_preset(preset, **overrides)):,} parameters"
                  + (f" (with {overrides})" if overrides else ""))
        print_table([r for r in rows if not r.get("method")])
        print_methods(rows)
    split = None
    if args.split:
        alloc = "tcmalloc" if tc and "tcmalloc" in allocs else "glibc"
        spec = dict(preset=args.split, batch=1, dtype=args.split_dtype, layout=args.split_layout,
                    alloc=alloc, threads=args.threads, iters=1, warmup=args.warmup, overrides=overrides,
                    device=device)
        split = spawn(spec, tc if alloc == "tcmalloc" else None, mode="split-worker")
        print_split(split)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "split": split}, indent=1))


if __name__ == "__main__":
    main()
