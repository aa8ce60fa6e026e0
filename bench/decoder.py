"""The decoder's full-resolution ops in a whole train step and an inference call, the reference's
against ours, on the same model, inputs and weights, interleaved in one run: PyTorch's
``F.interpolate(trilinear)``, the kernel-1 post-upsampling conv at full resolution and ``torch.cat``
+ one ``nn.Conv3d`` for the fusion, against ``upsample_trilinear`` (three 1-D interpolations by
matmul), that conv on the patch grid before the upsampling (they commute) and ``ConcatConv3d``
(one conv per part, no concatenation).

    python bench/decoder.py                          # cpu preset, train at batch 4 / 2 threads,
                                                     # inference at batch 1 / 1 thread (as eval)
    python bench/decoder.py --threads 1              # train with 1 thread: CPU time is load-proof

Prints for each of train and inference the median wall time and CPU time (user + sys of this
process) of each variant, their ratio (reference / fast, > 1 = the fast ops are faster), and the
largest difference of the outputs (float rounding only).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import types

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import peract_model.peract.modeling as perceiver  # noqa: E402
from train_step import _setup  # noqa: E402

FAST_UPSAMPLE = perceiver.upsample_trilinear


def reference_upsample(u: torch.Tensor, scale: int) -> torch.Tensor:
    return F.interpolate(u, scale_factor=scale, mode="trilinear", align_corners=False)


def use_reference_ops(model, reference: bool) -> None:
    perceiver.upsample_trilinear = reference_upsample if reference else FAST_UPSAMPLE
    model.conv_before_upsample = not reference and model.cfg.decoder_kernel == 1
    if reference:
        model.fuse.forward = types.MethodType(lambda self, *parts: torch.nn.Conv3d.forward(self, torch.cat(parts, 1)),
                                              model.fuse)
    else:
        model.fuse.__dict__.pop("forward", None)


def timed(fn) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def compare(name: str, model, step, rounds: int, reps: int) -> None:
    times = {"reference": [], "fast": []}
    for _ in range(rounds):
        for variant in times:
            use_reference_ops(model, variant == "reference")
            step()                                            # warm-up after the switch
            times[variant] += [timed(step) for _ in range(reps)]
    med = {v: np.median(np.asarray(ts), axis=0) for v, ts in times.items()}
    print(f"{name:9s} wall reference {med['reference'][0] * 1e3:7.1f} ms  fast {med['fast'][0] * 1e3:7.1f} ms  "
          f"ratio {med['reference'][0] / med['fast'][0]:4.2f}x   CPU reference {med['reference'][1] * 1e3:7.1f} ms  "
          f"fast {med['fast'][1] * 1e3:7.1f} ms  ratio {med['reference'][1] / med['fast'][1]:4.2f}x")


def main() -> None:
    from pytorch_optimizer import Lamb

    from peract_model.losses import peract_loss
    from peract_model.peract.modeling import PerActPolicy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved passes over both variants")
    ap.add_argument("--reps", type=int, default=4, help="timed calls per variant and pass")
    args = ap.parse_args()

    cfg, model, inputs, targets = _setup(args.preset, args.batch, args.threads, True)
    with torch.no_grad():
        use_reference_ops(model, True)
        ref = model(*inputs)
        use_reference_ops(model, False)
        fast = model(*inputs)
    diff = max(float((ref[k] - fast[k]).abs().max()) for k in ref)
    print(f"preset {args.preset}, channels_last_3d, train batch {args.batch} / {args.threads} threads, "
          f"inference batch 1 / 1 thread; max |d output| {diff:.1e}")

    opt = Lamb(model.parameters(), lr=5e-4, weight_decay=1e-6)

    def train_step():
        loss = peract_loss(model(*inputs), targets, with_metrics=False)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    model.train()
    compare("train", model, train_step, args.rounds, args.reps)

    torch.set_num_threads(1)
    agent = PerActPolicy(model)
    one = tuple(x[:1] for x in inputs)
    compare("inference", model, lambda: agent.act(*one), args.rounds, args.reps)


if __name__ == "__main__":
    main()
