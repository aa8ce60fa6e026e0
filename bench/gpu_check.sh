#!/usr/bin/env bash
# The GPU check: what `--device cuda` gives on one GPU, in at most about 8 minutes.
#
#   bash bench/gpu_check.sh        (or: make gpu-check; VENV=path/to/venv, GPU_CHECK_OUT=runs/gpu-check)
#
# 1. the paper preset (100^3 voxels, 2048 latents): one train step at batch 1 and the inference rate
#    (calls per second at batch 1 = the agent's frames per second; the paper: 2.23 fps on a Titan X,
#    RVT-2: 20.6 fps);
# 2. the cpu preset's train samples per second at batch sizes up to one that fills the GPU (a batch
#    that does not fit shows as an error row);
# 3. a short suite run on the GPU: every registered task, 1 demo each, 300 train steps, then the
#    validation pass of its checkpoint (1 episode a task).
# Each part has its own time limit (470 s in all). Where torch sees no CUDA device it stops at once with one line.
# The venv needs a CUDA build of torch (this machine's torch==2.13.0 file is the CPU build).
# Put the figures in docs/experiments.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${VENV:-.venv}/bin/python"
OUT="${GPU_CHECK_OUT:-runs/gpu-check}"

if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" >/dev/null 2>&1; then
  version=$("$PY" -c "import torch; print(torch.__version__)" 2>/dev/null || echo "not importable")
  echo "gpu_check: torch ($version, $PY) sees no CUDA GPU here; run this on a machine with an NVIDIA GPU and a CUDA build of torch" >&2
  exit 2
fi
TC=$(ls /usr/lib/*-linux-gnu/libtcmalloc_minimal.so.4 2>/dev/null | head -n1 || true)
if [ -n "$TC" ]; then export LD_PRELOAD="$TC"; fi
rm -rf "$OUT"
mkdir -p "$OUT"
"$PY" -c "import torch; print('gpu_check:', torch.cuda.get_device_name(0), '| torch', torch.__version__, '| CUDA', torch.version.cuda)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true

part() {  # part NAME SECONDS COMMAND...: run COMMAND within SECONDS, print its wall time
  local name=$1 limit=$2 t0=$SECONDS
  shift 2
  echo "== $name (at most ${limit} s)"
  if ! timeout "$limit" "$@"; then
    echo "gpu_check: part '$name' failed or ran past ${limit} s" >&2
    exit 1
  fi
  echo "== $name: $((SECONDS - t0)) s"
}

# 1 and 2: bench/train_step.py on the GPU (one worker process per configuration)
part "paper preset: train step and inference rate" 100 \
  "$PY" bench/train_step.py --device cuda --presets paper --batch-sizes 1 --dtypes fp32,bf16 --layouts contiguous \
  --alloc glibc --iters 3 --warmup 1 --rounds 1 --methods "" --json "$OUT/paper.json"
part "cpu preset: samples per second" 70 \
  "$PY" bench/train_step.py --device cuda --presets cpu --batch-sizes 16,64,256 --dtypes bf16 --layouts contiguous \
  --alloc glibc --iters 5 --warmup 2 --rounds 1 --methods "" --json "$OUT/cpu.json"
"$PY" - "$OUT/paper.json" "$OUT/cpu.json" <<'EOF'
import json, sys
for path in sys.argv[1:]:
    for r in json.load(open(path))["rows"]:
        if r.get("error"):
            print(f"{r['preset']} batch {r['batch']} {r['dtype']}: {r['error']}")
            continue
        step, call = min(r["train_all"]), min(r["infer_all"])
        print(f"{r['preset']} batch {r['batch']} {r['dtype']}: train step {step:.3f} s = {r['batch'] / step:.1f} samples/s; "
              f"inference {1 / call:.2f} calls/s")
EOF

# 3: a short suite run, stage by stage, from a recipe of its own
cat > "$OUT/recipe.json" <<'EOF'
{"description": "gpu_check: every task, 1 demo each, the cpu model 300 steps on the GPU, one validation episode a task.",
 "base": "suite",
 "generate": {"episodes": 1, "workers": 12},
 "voxelize": {"workers": 12},
 "train": {"iterations": 300, "checkpoint_every": 300, "batch_size": 16, "device": "cuda"},
 "eval": {"workers": 8, "device": "cuda"},
 "val_episodes": 1}
EOF
R="$OUT/recipe.json"
part "suite: generate (CPU)" 100 "$PY" -m peract_cli.main generate --recipe "$R" --out "$OUT/demos" --no-progress
part "suite: keyframe" 20 "$PY" -m peract_cli.main keyframe "$OUT/demos" --recipe "$R" --out "$OUT/keyframes"
part "suite: voxelize" 40 "$PY" -m peract_cli.main voxelize "$OUT/demos" "$OUT/keyframes" --recipe "$R" \
  --out "$OUT/voxels" --no-progress
part "suite: train on the GPU" 60 "$PY" -m peract_cli.main train "$OUT/voxels" --recipe "$R" --out "$OUT/run" --no-progress
part "suite: validation on the GPU" 80 "$PY" -m peract_cli.main eval --run "$OUT/run" --recipe "$R" --no-progress
echo "gpu_check: done; the figures above go to docs/experiments.md"
