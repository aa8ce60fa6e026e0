"""--device auto|cpu|cuda[:i]: parsing, resolution, the policy and the train-step benchmark on it.
The GPU tests run only where torch sees CUDA."""
import sys
from pathlib import Path

import pytest
import torch

from peract_data.errors import ArtifactError
from peract_model.device import bf16_native, check_device, resolve_device

CUDA = torch.cuda.is_available()
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


def test_device_names():
    assert [check_device(s) for s in ("auto", " CPU ", "cuda", "cuda:1")] == ["auto", "cpu", "cuda", "cuda:1"]
    for bad in ("gpu", "cpu:0", "cuda:x", "auto:1", ""):
        with pytest.raises(ArtifactError, match="--device must be auto, cpu, cuda or cuda:i"):
            check_device(bad)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")
    assert bf16_native("cpu") in (True, False)


@pytest.mark.skipif(CUDA, reason="checks the error on a machine without CUDA")
def test_cuda_without_a_gpu_is_a_one_line_error():
    for spec in ("cuda", "cuda:0"):
        with pytest.raises(ArtifactError, match="no CUDA device") as e:
            resolve_device(spec)
        assert "\n" not in str(e.value)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
def test_cuda_devices_resolve_with_the_local_rank(monkeypatch):
    assert resolve_device("cuda") == torch.device("cuda", 0)
    monkeypatch.setenv("LOCAL_RANK", "0")
    assert resolve_device("auto") == torch.device("cuda", 0)
    with pytest.raises(ArtifactError, match="only .* CUDA device"):
        resolve_device(f"cuda:{torch.cuda.device_count()}")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not CUDA, reason="needs CUDA"))])
def test_train_step_benchmark_runs_on_the_device(device):
    import train_step

    spec = dict(preset="smoke", batch=1, dtype="bf16" if device == "cuda" else "fp32", layout="contiguous",
                alloc="glibc", threads=1, iters=1, warmup=0, device=device)
    threads = torch.get_num_threads()
    try:
        r = train_step.run_worker(spec)
    finally:
        torch.set_num_threads(threads)          # the worker sets its own; later tests expect the default
    assert r["device"] == device and len(r["train_all"]) == len(r["infer_all"]) == 1
    assert (r["gpu_peak_mb"] is None) == (device == "cpu")
    assert r["loss_first"] == r["loss_first"]          # finite, not NaN


@pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without CUDA")
def test_gpu_check_stops_at_once_without_cuda(tmp_path):
    """bench/gpu_check.sh: one line on stderr naming what is missing, exit 2, nothing written."""
    import os
    import subprocess

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "VENV": str(Path(sys.executable).parent.parent), "GPU_CHECK_OUT": str(tmp_path / "out")}
    p = subprocess.run(["bash", str(root / "bench" / "gpu_check.sh")], env=env, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and p.stdout == "", p.stdout
    assert len(p.stderr.strip().splitlines()) == 1 and "sees no CUDA GPU here" in p.stderr
    assert f"torch ({torch.__version__}, " in p.stderr and not (tmp_path / "out").exists()
