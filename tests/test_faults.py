"""Issue #19, "nothing lost, nothing silently wrong": faults tried as a hostile user would (links
and files of a run tampered with, chunks flipped, truncated or deleted, manifests and attributes
edited, concurrent writers, kills, a full or read-only disk, bad numbers). Each must end in one
``Error: ...`` line naming the problem and the fix, a non-zero exit, no data lost and nothing
half-written; kills, corruption and concurrency go through the CLI."""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.errors import ArtifactError

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
REC = "synthetic_recorder:record_demo"
GEN = ["--recipe", "smoke", "--tasks", "synth_reach", "--episodes", "2", "--image-size", "8", "--recorder", REC,
       "--no-progress"]
TRAIN = ["--recipe", "smoke", "--batch-size", "2", "--threads", "1", "--no-progress"]
VOXELIZE = ["--recipe", "smoke", "--voxel-size", "20", "--language-encoder", "hash", "--no-progress"]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(REPO)]))


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def train_cli(vox, out, iterations, *more, every=2):
    return run("train", vox, "--out", out, *TRAIN, "--iterations", iterations, "--checkpoint-every", every, *more)


def assert_one_line_error(result, *needles: str) -> str:
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, result.output
    for n in needles:
        assert n in errors[0], (n, errors[0])
    return errors[0]


def digest(folder: Path) -> dict[str, str]:
    """Every entry under ``folder``: file contents, link targets and folders."""
    out = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        out[key] = ("link " + os.readlink(p) if p.is_symlink() else
                    "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def flip(path: Path, at: float = 0.5) -> None:
    b = bytearray(path.read_bytes())
    b[int(len(b) * at)] ^= 0xFF
    path.write_bytes(bytes(b))


def chunk(array: Path) -> Path:
    """The first chunk (or shard) file of a zarr array folder."""
    return sorted(p for p in (array / "c").rglob("*") if p.is_file())[0]


def steps(run_dir: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]


@pytest.fixture(scope="module")
def vox(small_demos, small_keyframes, tmp_path_factory):
    from stages.voxelize import VoxelizeConfig, voxelize_demos

    out = tmp_path_factory.mktemp("faults") / "vox"
    voxelize_demos(small_demos, small_keyframes, out, VoxelizeConfig(voxel_size=20, language_encoder="hash"))
    return out


@pytest.fixture(scope="module")
def run4(vox, tmp_path_factory):
    """A smoke run of 4 steps through the CLI, checkpoints at steps 2 and 4."""
    out = tmp_path_factory.mktemp("faults") / "run"
    r = train_cli(vox, out, 4)
    assert r.exit_code == 0, r.output
    return out


def other_run(run4: Path, dst: Path) -> Path:
    """A copy of ``run4`` that stands for another run (another run id, same files)."""
    b = copy(run4, dst)
    for f in [b / "train_config.json", *b.glob("checkpoints/step-*/checkpoint.json")]:
        f.write_text(json.dumps({**json.loads(f.read_text()), "run_id": "0" * 16}))
    return b


# --- 1. checkpoint lineage -------------------------------------------------------------------------

def test_resume_refuses_a_last_link_outside_the_run(run4, vox, tmp_path):
    a, b = copy(run4, tmp_path / "a"), other_run(run4, tmp_path / "b")
    (a / "checkpoints/last").unlink()
    os.symlink(b / "checkpoints/step-0000002", a / "checkpoints/last")
    before = digest(a)
    assert_one_line_error(train_cli(vox, a, 4, "--resume"), "points outside its run")
    assert digest(a) == before          # step-0000004 and the metrics are a's own


def test_resume_refuses_a_checkpoint_of_another_run(run4, vox, tmp_path):
    a, b = copy(run4, tmp_path / "a"), other_run(run4, tmp_path / "b")
    copy(b / "checkpoints/step-0000004", a / "checkpoints/step-0000006")
    (a / "checkpoints/last").unlink()
    os.symlink("step-0000006", a / "checkpoints/last")
    before = digest(a)
    assert_one_line_error(train_cli(vox, a, 8, "--resume"), "belongs to another run")
    assert digest(a) == before


def test_resume_never_replaces_later_checkpoints_without_overwrite(run4, vox, tmp_path):
    a = copy(run4, tmp_path / "a")
    original = (a / "checkpoints/step-0000004/model.safetensors").read_bytes()
    (a / "checkpoints/last").unlink()
    os.symlink("step-0000002", a / "checkpoints/last")
    before = digest(a)
    assert_one_line_error(train_cli(vox, a, 4, "--resume"), "step-0000004", "--overwrite")
    assert digest(a) == before
    r = train_cli(vox, a, 4, "--resume", "--overwrite")   # consent: step 4 is made again
    assert r.exit_code == 0, r.output
    assert (a / "checkpoints/step-0000004/model.safetensors").read_bytes() == original   # bit for bit
    assert steps(a) == [1, 2, 3, 4]


def test_eval_and_view_refuse_a_best_link_outside_the_run(run4, vox, tmp_path):
    a, b = copy(run4, tmp_path / "a"), other_run(run4, tmp_path / "b")
    os.symlink(b / "checkpoints/step-0000004", a / "best")
    before = digest(tmp_path)
    assert_one_line_error(run("eval", "--checkpoint", a / "best", "--episodes", 1, "--no-progress"),
                          "points outside its run")
    assert_one_line_error(run("view", vox, "--checkpoint", a / "best", "--save", tmp_path / "v.rrd"),
                          "points outside its run")
    assert digest(tmp_path) == before


# --- 2. every reader verifies -----------------------------------------------------------------------

def test_missing_keyframes_chunk_is_named_not_read_as_zeros(small_demos, small_keyframes, tmp_path):
    from peract_data.keyframes import KeyframeSet

    kf = copy(small_keyframes, tmp_path / "kf")
    missing = chunk(kf / "keyframes.zarr/samples/frame")
    missing.unlink()
    with pytest.raises(ArtifactError, match="samples/frame.*missing"):
        KeyframeSet(kf)
    before = digest(tmp_path)
    assert_one_line_error(run("voxelize", small_demos, kf, "--out", tmp_path / "vox", *VOXELIZE),
                          "samples/frame", "missing")
    assert_one_line_error(run("info", kf), "samples/frame", "missing")
    assert digest(tmp_path) == before


def test_info_verify_decodes_keyframes(small_keyframes, tmp_path):
    kf = copy(small_keyframes, tmp_path / "kf")
    assert "checksums ok" in run("info", kf, "--verify").output
    flip(chunk(kf / "keyframes.zarr/episodes/max_error"))
    assert_one_line_error(run("info", kf, "--verify"), "episodes/max_error", "corrupt")


# --- 3, 11, 13. a locked run, killed and resumed -------------------------------------------------------

@pytest.mark.slow
def test_locked_run_killed_and_resumed_keeps_one_row_per_step(vox, tmp_path):
    """A run is trained to step 2, resumed in another process (no checkpoint before step 1000),
    which holds the run: a second train is refused naming it. Killed with SIGKILL midway, the run
    resumes from step 2; metrics.jsonl then has each step once and equals an uninterrupted run,
    and a temporary checkpoint folder the killed process left is removed (and said so)."""
    a = tmp_path / "run"
    assert train_cli(vox, a, 2, every=1000).exit_code == 0
    cmd = [sys.executable, "-m", "peract_cli.main", "train", str(vox), "--out", str(a), *TRAIN,
           "--iterations", "1000", "--checkpoint-every", "1000", "--resume"]
    proc = subprocess.Popen(cmd, env=ENV, cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while len(steps(a)) < 5:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the resumed run made no progress"
            time.sleep(0.05)
        for args in ([], ["--resume"], ["--overwrite"]):   # 3: the holder is named, nothing is touched
            assert_one_line_error(train_cli(vox, a, 1000, *args, every=1000), f"pid {proc.pid}", str(a))
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    killed = steps(a)
    assert killed == list(range(1, len(killed) + 1)) and len(killed) >= 5   # no interleaved rows
    assert os.readlink(a / "checkpoints/last") == "step-0000002"
    stale = a / "checkpoints" / f".step-0001000.tmp-{proc.pid}-0123abcd"   # as a kill mid-save leaves it
    stale.mkdir()
    (stale / ".peract-temporary").write_text(json.dumps({"pid": proc.pid, "start": "1", "token": "0123abcd"}))
    (stale / "model.safetensors").write_bytes(b"half")

    r = train_cli(vox, a, 4, "--resume", every=1000)
    assert r.exit_code == 0, r.output
    assert f"removed {stale}" in r.output and not stale.exists()     # 13
    assert steps(a) == [1, 2, 3, 4]                                  # 11: truncated to step 2, then 3, 4
    straight = tmp_path / "straight"
    assert train_cli(vox, straight, 4, every=1000).exit_code == 0
    rows = [json.loads(line) for line in (a / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(line) for line in (straight / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in rows] == [r["loss"] for r in ref]


# --- 4. outputs never overlap inputs ------------------------------------------------------------------

OVERLAPS = [
    ("keyframe onto its demos", lambda d: ["keyframe", d["demos"], "--out", d["demos"], "--overwrite"]),
    ("keyframe inside its demos", lambda d: ["keyframe", d["demos"], "--out", d["demos"] / "kf"]),
    ("keyframe around its demos", lambda d: ["keyframe", d["demos"], "--out", d["root"], "--overwrite"]),
    ("voxelize onto its keyframes", lambda d: ["voxelize", d["demos"], d["kf"], "--out", d["kf"], "--overwrite",
                                               *VOXELIZE]),
    ("voxelize inside its demos", lambda d: ["voxelize", d["demos"], d["kf"], "--out", d["demos"] / "demos.zarr/v",
                                             *VOXELIZE]),
    ("train inside its store", lambda d: ["train", d["vox"], "--out", d["vox"] / "shards.zarr/run", *TRAIN]),
    ("train onto its shards", lambda d: ["train", d["vox"], "--out", d["vox"], "--overwrite", *TRAIN]),
    ("train around its shards", lambda d: ["train", d["vox"], "--out", d["root"], "--overwrite", *TRAIN]),
    ("eval into its checkpoint", lambda d: ["eval", "--checkpoint", d["run"] / "checkpoints/last", "--episodes", 1,
                                            "--out", d["run"] / "checkpoints/step-0000004", "--no-progress"]),
]


@pytest.mark.parametrize("argv", [a for _, a in OVERLAPS], ids=[n for n, _ in OVERLAPS])
def test_out_overlapping_an_input_is_refused(small_demos, small_keyframes, vox, run4, tmp_path, argv):
    d = {"root": tmp_path, "demos": copy(small_demos, tmp_path / "demos"), "kf": copy(small_keyframes, tmp_path / "kf"),
         "vox": copy(vox, tmp_path / "vox"), "run": copy(run4, tmp_path / "run")}
    before = digest(tmp_path)
    assert_one_line_error(run(*argv(d)), "--out", "input", "choose another --out")
    assert digest(tmp_path) == before


def test_merge_onto_a_shard_is_refused(tmp_path):
    parts = []
    for k in range(2):
        assert run("generate", *GEN, "--shard", f"{k}/2", "--out", tmp_path / f"s{k}").exit_code == 0
        parts.append(tmp_path / f"s{k}")
    before = digest(tmp_path)
    assert_one_line_error(run("merge", *parts, "--out", parts[0], "--overwrite"), "input shard")
    assert digest(tmp_path) == before


# --- 5. checkpoint files are checksummed -----------------------------------------------------------------

@pytest.mark.parametrize("name", ["model.safetensors", "optimizer.pt"])
def test_damaged_checkpoint_file_is_refused_naming_it(run4, vox, tmp_path, name):
    a = copy(run4, tmp_path / "run")
    flip(a / "checkpoints/step-0000004" / name)
    before = digest(tmp_path)
    assert_one_line_error(train_cli(vox, a, 6, "--resume"), name, "sha256")
    assert_one_line_error(run("eval", "--checkpoint", a, "--episodes", 1, "--out", tmp_path / "res", "--no-progress"),
                          name, "sha256")
    if name == "model.safetensors":
        assert_one_line_error(run("view", vox, "--checkpoint", a, "--save", tmp_path / "v.rrd"), name, "sha256")
    assert digest(tmp_path) == before


# --- 6. numbers are finite; non-finite weights are never saved --------------------------------------------

@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_learning_rate_is_refused_before_anything_is_written(vox, tmp_path, value):
    assert_one_line_error(train_cli(vox, tmp_path / "run", 2, "--lr", value), "--lr", "finite")
    assert list(tmp_path.iterdir()) == []


def test_non_finite_weights_are_never_checkpointed(vox, tmp_path, monkeypatch):
    import pytorch_optimizer
    import torch

    from stages.train import TrainConfig, train

    real, calls = pytorch_optimizer.Lamb.step, {"n": 0}

    def poisoned(self, *a, **k):
        out = real(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == 3:   # the update of step 3 makes the weights NaN, the loss is still finite
            with torch.no_grad():
                next(p for g in self.param_groups for p in g["params"]).fill_(float("nan"))
        return out

    monkeypatch.setattr(pytorch_optimizer.Lamb, "step", poisoned)
    with pytest.raises(ArtifactError, match="weights became non-finite at step 3.*step 2"):
        train(vox, tmp_path / "run", TrainConfig(model="smoke", iterations=4, batch_size=2, checkpoint_every=1),
              progress=False)
    ckpts = tmp_path / "run/checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["last", "step-0000001", "step-0000002"]
    assert os.readlink(ckpts / "last") == "step-0000002"


# --- 7. resuming on other voxels ----------------------------------------------------------------------

def test_resume_on_other_voxels_needs_new_data_and_is_recorded(small_demos, small_keyframes, run4, vox, tmp_path):
    from peract_data.storage import read_manifest

    other = tmp_path / "vox2"
    r = run("voxelize", small_demos, small_keyframes, "--out", other, *VOXELIZE, "--shard-size", 7)
    assert r.exit_code == 0, r.output                # the same data contract, another content id
    old_id, new_id = read_manifest(vox)["content_id"], read_manifest(other)["content_id"]
    assert old_id != new_id
    a = copy(run4, tmp_path / "run")
    before = digest(a)
    assert_one_line_error(train_cli(other, a, 6, "--resume"), old_id, new_id, "--new-data")
    assert digest(a) == before
    assert train_cli(other, a, 6, "--resume", "--new-data").exit_code == 0
    meta = json.loads((a / "checkpoints/last/checkpoint.json").read_text())
    assert meta["shards"]["content_id"] == new_id
    assert meta["data_lineage"] == [{"shards": old_id, "from_step": 0}, {"shards": new_id, "from_step": 4}]
    assert_one_line_error(train_cli(other, tmp_path / "fresh", 2, "--new-data"), "--new-data", "--resume")


# --- 8. content ids and attributes are checked on read ---------------------------------------------------

def _edit_json(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


EDITS = [
    ("demos config", "demos", "manifest.json", lambda m: m["config"].update(episodes=3), "content id"),
    ("demos inputs", "demos", "manifest.json", lambda m: m["inputs"].update(x="0" * 16), "content id"),
    ("keyframes inputs", "kf", "manifest.json", lambda m: m["inputs"].update(demos="0" * 16), "content id"),
    ("voxels config", "vox", "manifest.json", lambda m: m["config"].update(voxel_size=40), "content id"),
    ("demos goals", "demos", "demos.zarr/zarr.json", lambda z: z["attributes"]["goals"].__setitem__(0, "open it"),
     "attributes"),
    ("demos tasks", "demos", "demos.zarr/zarr.json", lambda z: z["attributes"].update(tasks=["open_drawer"]),
     "attributes"),
    ("voxels goals", "vox", "shards.zarr/zarr.json", lambda z: z["attributes"]["goals"].__setitem__(0, "open it"),
     "attributes"),
    ("voxels cameras", "vox", "shards.zarr/zarr.json", lambda z: z["attributes"]["cameras"].pop(), "attributes"),
]


@pytest.mark.parametrize("what,file,edit,needle", [e[1:] for e in EDITS], ids=[e[0] for e in EDITS])
def test_edited_manifest_or_attributes_are_refused(small_demos, small_keyframes, vox, tmp_path, what, file, edit,
                                                   needle):
    src = {"demos": small_demos, "kf": small_keyframes, "vox": vox}[what]
    art = copy(src, tmp_path / what)
    _edit_json(art / file, edit)
    before = digest(tmp_path)
    assert_one_line_error(run("info", art, "--verify"), needle, "regenerate")
    if what == "vox":
        assert_one_line_error(train_cli(art, tmp_path / "run", 2), needle)
    elif what == "demos":
        assert_one_line_error(run("keyframe", art, "--out", tmp_path / "kf2"), needle)
    assert digest(tmp_path) == before


# --- 9. one-line errors ---------------------------------------------------------------------------------

def _disk_full(monkeypatch, target: str) -> None:
    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    async def full_async(*a, **k):
        full()

    if target == "zarr":
        import zarr.storage

        monkeypatch.setattr(zarr.storage.LocalStore, "set", full_async)
    else:
        import peract_model.checkpoint

        monkeypatch.setattr(peract_model.checkpoint, "save_file", full)


def _malicious_optimizer(a: Path) -> Path:
    import torch

    marker = a.parent / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    ckpt = a / "checkpoints/step-0000004"
    torch.save({"state": Evil()}, ckpt / "optimizer.pt")
    digest_ = hashlib.sha256((ckpt / "optimizer.pt").read_bytes()).hexdigest()   # a consistent attacker
    _edit_json(ckpt / "checkpoint.json", lambda m: m["files"].update({"optimizer.pt": digest_}))
    return marker


def _no_checksums(a: Path) -> Path:
    """A checkpoint as written before the files' checksums (and run ids) existed."""
    ckpt = a / "checkpoints/step-0000004"
    for f in (ckpt / "checkpoint.json", a / "train_config.json"):
        _edit_json(f, lambda m: [m.pop(k, None) for k in ("files", "run_id", "data_lineage")])
    return ckpt


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _shape(path: Path, rows: int) -> None:
    _edit_json(path / "zarr.json", lambda z: z["shape"].__setitem__(0, rows))


BAD = {
    # flipped or truncated chunks, read by every stage
    "voxelize flipped image chunk": lambda d, m: (flip(chunk(d["demos"] / "demos.zarr/data/front_rgb"), 0),
                                                  ["voxelize", d["demos"], d["kf"], "--out", d["out"], *VOXELIZE],
                                                  ["front_rgb", "corrupt"]),
    "keyframe flipped chunk": lambda d, m: (flip(chunk(d["demos"] / "demos.zarr/data/joint_velocities")),
                                            ["keyframe", d["demos"], "--out", d["out"]], ["joint_velocities", "corrupt"]),
    "keyframe truncated chunk": lambda d, m: (_truncate(chunk(d["demos"] / "demos.zarr/data/gripper_open")),
                                              ["keyframe", d["demos"], "--out", d["out"]], ["gripper_open", "corrupt"]),
    "view flipped chunk": lambda d, m: (flip(chunk(d["demos"] / "demos.zarr/data/front_depth"), 0),
                                        ["view", d["demos"], "--save", d["root"] / "v.rrd"], ["front_depth", "corrupt"]),
    "info flipped chunk": lambda d, m: (flip(chunk(d["demos"] / "demos.zarr/data/wrist_rgb"), 0),
                                        ["info", d["demos"], "--verify"], ["wrist_rgb", "corrupt"]),
    "info truncated shard": lambda d, m: (_truncate(chunk(d["demos"] / "demos.zarr/data/front_mask")),
                                          ["info", d["demos"]], ["front_mask"]),
    "train flipped voxels": lambda d, m: (flip(chunk(d["vox"] / "shards.zarr/voxels/index"), 0.05),
                                          ["train", d["vox"], "--out", d["out"], *TRAIN], ["voxels/index", "corrupt"]),
    # damaged checkpoints
    "resume damaged safetensors header": lambda d, m: (
        (d["run"] / "checkpoints/step-0000004/model.safetensors").write_bytes(b"\xff" * 64),
        ["train", d["vox"], "--out", d["run"], *TRAIN, "--iterations", 6, "--checkpoint-every", 2, "--resume"],
        ["model.safetensors"]),
    "eval damaged safetensors header, no checksums": lambda d, m: (
        (_no_checksums(d["run"]) / "model.safetensors").write_bytes(b"\x10" + b"\x00" * 7 + b"{bad"),
        ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out", d["out"], "--no-progress"],
        ["model.safetensors", "unreadable"]),
    "view truncated safetensors, no checksums": lambda d, m: (
        _truncate(_no_checksums(d["run"]) / "model.safetensors"),
        ["view", d["vox"], "--checkpoint", d["run"], "--save", d["root"] / "v.rrd"], ["model.safetensors", "unreadable"]),
    "eval checkpoint.json bad JSON": lambda d, m: (
        (d["run"] / "checkpoints/step-0000004/checkpoint.json").write_text("{"),
        ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out", d["out"], "--no-progress"],
        ["checkpoint.json", "unreadable"]),
    "eval checkpoint.json without data_contract": lambda d, m: (
        _edit_json(d["run"] / "checkpoints/step-0000004/checkpoint.json", lambda c: c.pop("data_contract")),
        ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out", d["out"], "--no-progress"],
        ["data_contract"]),
    "resume malicious optimizer.pt": lambda d, m: (
        _malicious_optimizer(d["run"]),
        ["train", d["vox"], "--out", d["run"], *TRAIN, "--iterations", 6, "--checkpoint-every", 2, "--resume"],
        ["optimizer.pt", "does not unpickle"]),
    # a full disk, an impossible or read-only --out
    "generate disk full": lambda d, m: (_disk_full(m, "zarr"), ["generate", *GEN, "--out", d["out"]],
                                        ["No space left on device", "--resume"]),
    "voxelize disk full": lambda d, m: (_disk_full(m, "zarr"), ["voxelize", d["demos"], d["kf"], "--out", d["out"],
                                                                *VOXELIZE], ["No space left on device"]),
    "train disk full": lambda d, m: (_disk_full(m, "checkpoint"), ["train", d["vox"], "--out", d["out"], *TRAIN],
                                     ["No space left on device"]),
    "train impossible out": lambda d, m: (None, ["train", d["vox"], "--out", "/proc/peract-test/run", *TRAIN],
                                          ["/proc/peract-test/run"]),
    "train read-only out": lambda d, m: (None, ["train", d["vox"], "--out", "/sys/kernel", *TRAIN], ["/sys/kernel"]),
    "eval impossible out": lambda d, m: (None, ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out",
                                                "/proc/peract-test/res", "--no-progress"], ["/proc/peract-test/res"]),
    "eval read-only out": lambda d, m: (None, ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out",
                                               "/sys/kernel", "--no-progress"], ["/sys/kernel"]),
    "eval out is a file": lambda d, m: ((d["root"] / "f.txt").write_text("x"),
                                        ["eval", "--checkpoint", d["run"], "--episodes", 1, "--out", d["root"] / "f.txt",
                                         "--no-progress"], ["is a file"]),
    "pipeline impossible out": lambda d, m: (None, ["pipeline", "--recipe", "smoke", "--out", "/proc/peract-test/p",
                                                    "--no-progress"], ["/proc/peract-test/p"]),
    "pipeline read-only out": lambda d, m: (None, ["pipeline", "--recipe", "smoke", "--out", "/sys/kernel",
                                                   "--no-progress"], ["/sys/kernel"]),
    "pipeline out is a file": lambda d, m: ((d["root"] / "f.txt").write_text("x"),
                                            ["pipeline", "--recipe", "smoke", "--out", d["root"] / "f.txt"], ["is a file"]),
    # numbers
    "keyframe velocity threshold nan": lambda d, m: (None, ["keyframe", d["demos"], "--out", d["out"],
                                                            "--velocity-threshold", "nan"], ["--velocity-threshold"]),
    "keyframe velocity threshold inf": lambda d, m: (None, ["keyframe", d["demos"], "--out", d["out"],
                                                            "--velocity-threshold", "inf"], ["--velocity-threshold"]),
    "train seed -1": lambda d, m: (None, ["train", d["vox"], "--out", d["out"], *TRAIN, "--seed", -1], ["--seed"]),
    "train threads -3": lambda d, m: (None, ["train", d["vox"], "--out", d["out"], *TRAIN, "--threads", -3],
                                      ["--threads"]),
    "train augment translation nan": lambda d, m: (None, ["train", d["vox"], "--out", d["out"], *TRAIN,
                                                          "--augment-translation", "nan"], ["--augment-translation"]),
    "train augment yaw nan": lambda d, m: (None, ["train", d["vox"], "--out", d["out"], *TRAIN,
                                                  "--augment-yaw-degrees", "nan"], ["--augment-yaw-degrees"]),
    "train trans label sigma nan": lambda d, m: (None, ["train", d["vox"], "--out", d["out"], *TRAIN,
                                                        "--trans-label-sigma", "nan"], ["--trans-label-sigma"]),
    "voxelize augment copies 1e8": lambda d, m: (None, ["voxelize", d["demos"], d["kf"], "--out", d["out"], *VOXELIZE,
                                                        "--augment-copies", 100_000_000], ["--augment-copies"]),
    # damaged manifests and array metadata
    "manifest summary is a string": lambda d, m: (_edit_json(d["demos"] / "manifest.json",
                                                             lambda x: x.update(summary="x")),
                                                  ["info", d["demos"]], ["summary"]),
    "manifest config is null": lambda d, m: (_edit_json(d["kf"] / "manifest.json", lambda x: x.update(config=None)),
                                             ["voxelize", d["demos"], d["kf"], "--out", d["out"], *VOXELIZE], ["config"]),
    "demos array with an edited shape": lambda d, m: (_shape(d["demos"] / "demos.zarr/data/gripper_pose", 40),
                                                      ["keyframe", d["demos"], "--out", d["out"]],
                                                      ["data/gripper_pose", "shape"]),
    "voxels array with an edited shape": lambda d, m: (_shape(d["vox"] / "shards.zarr/samples/proprio", 3),
                                                       ["train", d["vox"], "--out", d["out"], *TRAIN],
                                                       ["samples/proprio", "shape"]),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_one_line_error_nothing_written(small_demos, small_keyframes, vox, run4, tmp_path, monkeypatch,
                                                   case):
    monkeypatch.chdir(tmp_path)
    d = {"root": tmp_path, "out": tmp_path / "out", "demos": copy(small_demos, tmp_path / "demos"),
         "kf": copy(small_keyframes, tmp_path / "kf"), "vox": copy(vox, tmp_path / "vox"),
         "run": copy(run4, tmp_path / "run")}
    _, argv, needles = BAD[case](d, monkeypatch)
    before = digest(tmp_path)
    error = assert_one_line_error(run(*argv), *needles)
    assert "weights_only" not in error                    # never advise unpickling
    after = {k: v for k, v in digest(tmp_path).items() if not k.startswith("out.partial")}
    assert after == before                                # nothing written, nothing half-written
    assert not (tmp_path / "pwned").exists()              # the pickle never ran
    if case == "generate disk full":                      # its finished episodes wait for --resume
        monkeypatch.undo()
        r = run(*argv, "--resume")
        assert r.exit_code == 0 and (tmp_path / "out/manifest.json").exists(), r.output


@pytest.mark.slow
def test_info_verify_on_a_flipped_chunk_prints_one_line(small_demos, tmp_path):
    """zarr reads the chunks of a shard concurrently; the reads left pending when one fails must
    not be reported at exit (asyncio's "Task was destroyed but it is pending!", once per chunk)."""
    demos = copy(small_demos, tmp_path / "demos")
    flip(chunk(demos / "demos.zarr/data/front_rgb"), 0.1)
    p = subprocess.run([sys.executable, "-m", "peract_cli.main", "info", str(demos), "--verify"], env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build time")]
    assert len(lines) == 1 and lines[0].startswith("Error:") and "front_rgb" in lines[0], p.stderr


# --- 10. numbers checked before any work --------------------------------------------------------------------

@pytest.mark.timeout(120)
@pytest.mark.parametrize("argv,needle", [
    (["--episodes", 99_999_999_999], "--episodes"),
    (["--episode-length", 0], "--episode-length"),
    (["--episode-length", -1], "--episode-length"),
    (["--workers", 0], "--workers"),
], ids=["episodes 1e11", "episode-length 0", "episode-length -1", "workers 0"])
def test_eval_numbers_are_checked_before_any_episode(run4, tmp_path, argv, needle):
    a = copy(run4, tmp_path / "run")
    before = digest(tmp_path)
    assert_one_line_error(run("eval", "--run", a, *argv, "--no-progress"), needle)
    assert_one_line_error(run("eval", "--checkpoint", a, *argv, "--no-progress"), needle)
    assert digest(tmp_path) == before        # no eval/ folder, no results


@pytest.mark.timeout(120)
def test_train_batch_size_beyond_memory_is_refused(vox, tmp_path):
    assert_one_line_error(train_cli(vox, tmp_path / "run", 2, "--batch-size", 100_000_000), "--batch-size", "GiB")
    assert list(tmp_path.iterdir()) == []


# --- 12. messages -------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_second_generate_while_the_first_runs_names_the_holder(tmp_path):
    out, partial = tmp_path / "demos", tmp_path / "demos.partial"
    cmd = [sys.executable, "-m", "peract_cli.main", "generate", *GEN, "--episodes", "20", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=dict(ENV, PERACT_SYNTH_DELAY="0.5"), cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not list((partial / "episodes").glob("*/*.zarr")):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the first run made no progress"
            time.sleep(0.05)
        error = assert_one_line_error(run("generate", *GEN, "--episodes", "20", "--out", out), f"pid {proc.pid}")
        assert "interrupted" not in error
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_view_save_on_a_read_only_filesystem_does_not_advise_a_viewer(small_demos, tmp_path):
    error = assert_one_line_error(run("view", small_demos, "--save", "/sys/kernel/peract.rrd"), "/sys/kernel/peract.rrd")
    assert "viewer" not in error and "--spawn" not in error


def test_train_resume_with_overwrite_is_not_ignored(run4, vox, tmp_path):
    a = copy(run4, tmp_path / "run")
    before = digest(a)
    assert_one_line_error(train_cli(vox, a, 6, "--resume", "--overwrite"), "--overwrite", "none after step 4")
    assert digest(a) == before


# --- 13. stale temporary folders ---------------------------------------------------------------------------

def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _temporary_of_a_killed_run(parent: Path, name: str, token: str) -> Path:
    """``parent/<name>-<pid>-<token>``, made as a stage makes its temporary folder, by a process
    (of that pid) that is gone by now."""
    code = ("import os, sys; from pathlib import Path; from peract_data.storage import make_temporary; "
            "p = Path(sys.argv[1]) / f'{sys.argv[2]}-{os.getpid()}-{sys.argv[3]}'; make_temporary(p, sys.argv[3]); "
            "(p / 'manifest.json').write_text('{}'); print(p)")
    out = subprocess.run([sys.executable, "-c", code, str(parent), name, token], env=ENV, check=True,
                         capture_output=True, text=True).stdout.strip()
    return Path(out)


def test_stale_temporary_folders_of_killed_runs_are_removed(small_demos, tmp_path):
    from peract_data.storage import make_temporary

    out = tmp_path / "kf"
    stale = [_temporary_of_a_killed_run(tmp_path, "kf.tmp", "0123abcd"),
             _temporary_of_a_killed_run(tmp_path, "kf.old", "89abcdef")]
    live = make_temporary(tmp_path / f"kf.tmp-{os.getpid()}-01234567", "01234567")  # a run still going: kept
    r = run("keyframe", small_demos, "--out", out)
    assert r.exit_code == 0, r.output
    for p in stale:
        assert not p.exists() and f"removed {p}" in r.output
    assert live.exists() and str(live) not in r.output


# --- 14. forked DataLoader workers -------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.timeout(300)
def test_voxel_shards_in_forked_dataloader_workers(vox):
    import torch

    from peract_data.dataset import VoxelShards

    ds = VoxelShards(vox)
    first = ds[0]                       # the parent reads first: its thread pool exists
    assert ds._pool is not None
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, multiprocessing_context="fork",
                                         timeout=120)
    got = [s for _, s in zip(range(4), loader)]
    assert torch.equal(got[0]["voxels"], first["voxels"])
    for i, s in enumerate(got):
        assert torch.equal(s["voxels"], ds[i]["voxels"]) and int(s["index"]) == i


# === issue 32: the newer paths ===========================================================================

# --- 1, 2. export and import never destroy their input ---------------------------------------------------

@pytest.fixture(scope="module")
def rlbench_src(small_demos, tmp_path_factory):
    """An RLBench saved-demo folder of the small demos."""
    from peract_data.demo_store import DemoReader
    from test_import_rlbench import write_rlbench_layout

    root = tmp_path_factory.mktemp("rlbench") / "data"
    r = DemoReader(small_demos)
    far = float(max(r.frames(names=[f"{c}_depth"])[f"{c}_depth"].max() for c in r.cameras)) + 0.01
    write_rlbench_layout(small_demos, root, far)
    return root


@pytest.mark.parametrize("out,more", [(".", ["--overwrite"]), ("demos.zarr/lr", []), ("..", ["--overwrite"])],
                         ids=["onto", "inside", "around"])
def test_export_refuses_an_out_overlapping_its_demos(small_demos, tmp_path, out, more):
    demos = copy(small_demos, tmp_path / "d" / "demos")
    before = digest(tmp_path)
    assert_one_line_error(run("export", demos, "--out", demos / out, *more, "--no-progress"),
                          "--out", "input demos", "choose another --out")
    assert digest(tmp_path) == before


@pytest.mark.parametrize("out,more", [(".", ["--overwrite"]), ("lr", []), ("..", ["--overwrite"])],
                         ids=["onto", "inside", "around"])
def test_import_refuses_an_out_overlapping_its_source(rlbench_src, tmp_path, out, more):
    src = copy(rlbench_src, tmp_path / "s" / "src")
    before = digest(tmp_path)
    assert_one_line_error(run("import", "rlbench", src, "--out", src / out, *more, "--no-progress"),
                          "--out", "input RLBench folder", "choose another --out")
    assert digest(tmp_path) == before


def test_a_killed_exports_temporary_folder_is_removed_by_the_next(small_demos, tmp_path):
    dead = _temporary_of_a_killed_run(tmp_path, "lr.tmp", "0badc0de")
    (dead / "dataset").mkdir()
    r = run("export", small_demos, "--out", tmp_path / "lr", "--no-progress")
    assert r.exit_code == 0, r.output
    assert not dead.exists() and f"removed {dead}" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]


# --- 3. stale-temporary cleanup removes only what the toolkit made ----------------------------------------

@pytest.mark.parametrize("name", ["kf.old-20241223", "kf.tmp-20241223", f"kf.tmp-{4194304 + 1}-0123abcd",
                                  "kf.tmp-99999999999999999999"],
                         ids=["dated backup", "dated tmp", "beyond pid_max", "huge digits"])
def test_cleanup_keeps_a_users_folder_named_like_a_temporary(small_demos, tmp_path, name):
    user = tmp_path / name
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    before = digest(user)
    r = run("keyframe", small_demos, "--out", tmp_path / "kf")
    assert r.exit_code == 0, r.output
    assert digest(user) == before and "removed" not in r.output


def test_cleanup_needs_the_marker_of_the_named_run(small_demos, tmp_path):
    dead = _dead_pid()
    unmarked = tmp_path / f"kf.tmp-{dead}-0123abcd"      # the name of a temporary, no marker
    unmarked.mkdir()
    other = _temporary_of_a_killed_run(tmp_path, "kf.tmp", "89abcdef")
    forged = tmp_path / f"kf.tmp-{dead}-deadbeef"           # another folder's marker copied in
    forged.mkdir()
    shutil.copy(other / ".peract-temporary", forged / ".peract-temporary")
    linked = tmp_path / f"kf.old-{dead}-feedface"           # the marker is a link
    linked.mkdir()
    os.symlink(other / ".peract-temporary", linked / ".peract-temporary")
    r = run("keyframe", small_demos, "--out", tmp_path / "kf")
    assert r.exit_code == 0, r.output
    assert unmarked.exists() and forged.exists() and linked.exists() and not other.exists()


# --- 4. lock files are never followed ---------------------------------------------------------------------

def test_a_lock_link_is_refused_and_its_target_untouched(run4, vox, tmp_path):
    a = copy(run4, tmp_path / "run")
    precious = tmp_path / "precious.txt"
    precious.write_text("precious\n")
    (a / "lock").unlink()
    os.symlink("../precious.txt", a / "lock")
    before = digest(tmp_path)
    assert_one_line_error(train_cli(vox, a, 6, "--resume"), str(a / "lock"), "link", "remove it")
    assert digest(tmp_path) == before and precious.read_text() == "precious\n"


@pytest.mark.parametrize("kind", ["hard link", "fifo", "folder"])
def test_a_lock_that_is_not_a_regular_file_is_refused(tmp_path, kind):
    from peract_data.storage import lock_holder, locked_folder

    folder = tmp_path / "partial"
    folder.mkdir()
    precious = tmp_path / "precious.txt"
    precious.write_text("precious\n")
    {"hard link": lambda p: os.link(precious, p), "fifo": os.mkfifo, "folder": os.mkdir}[kind](folder / "lock")
    with pytest.raises(ArtifactError, match="not peract's lock file"):
        with locked_folder(folder):
            pass
    if kind != "folder":
        with pytest.raises(ArtifactError, match="not peract's lock file"):
            lock_holder(folder)
    assert precious.read_text() == "precious\n"


# --- 5. every recipe field has its declared type -----------------------------------------------------------

@pytest.mark.parametrize("section,field,value,needle", [
    ("train", "no_language", "false", "true or false"),
    ("train", "augment", "no", "true or false"),
    ("train", "bf16", "false", "true or false"),
    ("eval", "no_language", "false", "true or false"),
    ("train", "iterations", "6", "an integer"),
    ("train", "batch_size", True, "an integer"),
    ("generate", "episodes", 2.5, "an integer"),
    ("generate", "tasks", "synth_reach", "a list of a string"),
    ("generate", "shard", [0], "a list of 2"),
    ("voxelize", "augment", {"translation": "0.1"}, "a number"),
    ("keyframe", "heuristic", {"refractory_frames": "4"}, "an integer"),
    ("keyframe", "heuristic", {"refractory": 4}, None),
    (None, "val_episodes", "2", "an integer"),
], ids=lambda v: str(v))
def test_recipe_fields_of_the_wrong_type_are_refused_naming_them(tmp_path, section, field, value, needle):
    from stages.recipes import load_recipe

    data = {"base": "smoke", **({section: {field: value}} if section else {field: value})}
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps(data))
    named = f"{field}.{next(iter(value))} must be {needle}" if isinstance(value, dict) and needle else \
        f"{field} has unknown fields" if isinstance(value, dict) else f"{field} must be {needle}"
    with pytest.raises(ArtifactError, match=named):
        load_recipe(path)


def test_a_string_boolean_in_a_recipe_stops_train_before_anything_is_written(vox, tmp_path):
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps({"base": "smoke", "train": {"no_language": "false"}}))
    r = run("train", vox, "--out", tmp_path / "run", "--recipe", path, "--no-progress")
    assert_one_line_error(r, "no_language must be true or false", '"false"')
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text,needle", [("[1, 2]", "JSON object"), ('{"train": 5}', "section train"),
                                         ('{"train": {', "not valid JSON")], ids=["list", "section", "truncated"])
def test_malformed_recipe_json_is_one_line(tmp_path, text, needle):
    path = tmp_path / "recipe.json"
    path.write_text(text)
    assert_one_line_error(run("train", tmp_path, "--out", tmp_path / "run", "--recipe", path), needle)


# --- 6. concurrent evals into one --out ---------------------------------------------------------------

def test_eval_holds_its_results_folder_for_the_whole_evaluation(run4, tmp_path, monkeypatch):
    import stages.evaluate as evaluate
    from peract_data.storage import lock_holder

    out = tmp_path / "results"
    seen = []
    real = evaluate.evaluate_checkpoint

    def watched(*a, **k):
        seen.append(lock_holder(out))
        return real(*a, **k)

    monkeypatch.setattr(evaluate, "evaluate_checkpoint", watched)
    r = run("eval", "--checkpoint", run4, "--episodes", 1, "--episode-length", 1, "--out", out, "--no-progress")
    assert r.exit_code == 0, r.output
    assert seen == [str(os.getpid())]
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["lock", "results.json",
                                                                                  "results.md"]


def test_a_second_eval_into_a_folder_being_written_is_refused(run4, tmp_path):
    from peract_data.storage import locked_folder

    out = tmp_path / "results"
    out.mkdir()
    with locked_folder(out):                 # another eval is running into ``out``
        r = run("eval", "--checkpoint", run4, "--episodes", 1, "--episode-length", 1, "--out", out, "--overwrite",
                "--no-progress")
    assert_one_line_error(r, f"pid {os.getpid()}", str(out), "wait for it to finish")
    assert sorted(p.name for p in out.iterdir()) == ["lock"]


# --- issue 31's and 32's Ray items: a local Ray that does not start, a RAY_ADDRESS where no Ray listens ------

RAY_GENERATE = ["generate", *GEN, "--backend", "ray"]


@contextlib.contextmanager
def _listener(reply: bytes | None):
    """A plain TCP server on a free local port that reads what it gets and sends ``reply`` (None:
    nothing); yields its ``host:port``, stopped when the block ends."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    stop = threading.Event()
    conns = []

    def serve():
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            conns.append(conn)
            conn.settimeout(0.5)
            with contextlib.suppress(OSError):
                conn.recv(1024)
                if reply is not None:
                    conn.sendall(reply)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(5)
        for c in conns:
            c.close()
        server.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("reply,needle", [(None, "no reply within"),
                                          (b"HTTP/1.1 400 Bad Request\r\n\r\n", "not as Ray's gRPC server")],
                         ids=["silent", "http1"])
def test_a_ray_address_where_something_else_listens_is_one_line(tmp_path, monkeypatch, reply, needle):
    import ray

    if ray.is_initialized():
        pytest.skip("a Ray is already initialised in this process")
    with _listener(reply) as address:
        monkeypatch.setenv("RAY_ADDRESS", address)
        r = run(*RAY_GENERATE, "--out", tmp_path / "x")
    assert_one_line_error(r, f"RAY_ADDRESS={address} is not a Ray cluster", needle, "--backend local")
    assert sorted(os.listdir(tmp_path)) == []


@pytest.mark.parametrize("failures", [1, 2], ids=["once", "twice"])
def test_a_local_ray_that_misses_its_start_limit_is_retried_then_one_line(monkeypatch, failures):
    import ray

    from peract_data.ray_backend import ray_session

    if ray.is_initialized():
        pytest.skip("a Ray is already initialised in this process")
    calls = []

    def init(**kw):  # Ray's own words when its raylet misses the 30 s limit (ray/_private/node.py)
        calls.append(kw)
        if len(calls) <= failures:
            raise Exception("The current node timed out during startup. This could happen because some of "
                            "the raylet failed to startup or the GCS has become overloaded.")

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "shutdown", lambda: None)
    if failures == 1:
        with ray_session():
            pass
        assert len(calls) == 2
    else:
        with pytest.raises(ArtifactError) as e:
            with ray_session():
                pass
        msg = str(e.value)
        assert len(calls) == 2 and "\n" not in msg
        assert "timed out during startup" in msg and "ray start --head" in msg and "--backend local" in msg


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_ray_address_probe_accepts_a_real_ray():
    import ray

    from peract_data.ray_backend import _probe

    if ray.is_initialized():
        pytest.skip("a Ray is already initialised in this process")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        _probe(ray.get_runtime_context().gcs_address)   # its GCS answers the HTTP/2 greeting
    finally:
        ray.shutdown()


# --- integrity fields are required in today's layouts; info --verify checks runs and checkpoints ------------

def test_a_checkpoint_whose_checksums_were_removed_is_refused(run4, vox, tmp_path):
    a = copy(run4, tmp_path / "run")
    ckpt = a / "checkpoints/step-0000004"
    _edit_json(ckpt / "checkpoint.json", lambda m: m.pop("files"))
    flip(ckpt / "model.safetensors", 0.9)                     # corrupted weights, nothing to catch them
    before = digest(tmp_path)
    assert_one_line_error(train_cli(vox, a, 6, "--resume"), "records no sha256", "model.safetensors")
    assert_one_line_error(run("eval", "--checkpoint", a, "--episodes", 1, "--out", tmp_path / "e", "--no-progress"),
                          "records no sha256")
    assert_one_line_error(run("info", ckpt, "--verify"), "records no sha256")
    assert digest(tmp_path) == before


def test_removing_the_run_id_too_does_not_pass_for_an_older_layout(run4, tmp_path):
    a = copy(run4, tmp_path / "run")
    ckpt = a / "checkpoints/step-0000004"
    _edit_json(ckpt / "checkpoint.json", lambda m: [m.pop(k) for k in ("files", "run_id")])
    assert_one_line_error(run("info", a, "--verify"), "records no sha256")


def test_info_names_the_integrity_layout_of_a_checkpoint(run4, tmp_path):
    r = run("info", run4 / "checkpoints/step-0000004")
    assert r.exit_code == 0 and "integrity: sha256 of each file recorded" in r.output, r.output
    old = _no_checksums(copy(run4, tmp_path / "run"))
    r = run("info", old, "--verify")
    assert r.exit_code == 0, r.output
    assert "older layout (before 2026-12-18)" in r.output and "check: 1 checkpoint(s)" in r.output


@pytest.mark.parametrize("what", ["damaged weights", "pickled optimizer"])
def test_info_verify_refuses_a_checkpoint_every_loader_refuses(run4, tmp_path, what):
    a = copy(run4, tmp_path / "run")
    if what == "damaged weights":
        flip(a / "checkpoints/step-0000002/model.safetensors", 0.9)
    else:
        _malicious_optimizer(a)
    assert_one_line_error(run("info", a, "--verify"), "step-000000")
    assert not (tmp_path / "pwned").exists()
    assert run("info", a).exit_code == 0                    # without --verify: the files are not read


def test_a_manifest_whose_attributes_checksum_was_removed_is_refused(small_demos, tmp_path):
    demos = copy(small_demos, tmp_path / "demos")
    _edit_json(demos / "manifest.json", lambda m: m.pop("attributes_sha256"))
    before = digest(tmp_path)
    assert_one_line_error(run("keyframe", demos, "--out", tmp_path / "kf"), "attributes_sha256", "regenerate")
    assert digest(tmp_path) == before


# --- pipeline: every stage's numbers before the first stage -----------------------------------------------

@pytest.mark.timeout(120)
@pytest.mark.parametrize("fields,needle", [({"val_episodes": 0}, "val_episodes must be >= 1"),
                                           ({"test_episodes": -1}, "test_episodes must be >= 1"),
                                           ({"eval": {"episode_length": 0}}, "--episode-length"),
                                           ({"train": {"checkpoint_every": 0}}, "--checkpoint-every")],
                         ids=["val_episodes", "test_episodes", "eval episode_length", "train checkpoint_every"])
def test_pipeline_checks_every_stage_before_the_first(tmp_path, fields, needle):
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps({"base": "smoke", **fields}))
    assert_one_line_error(run("pipeline", "--recipe", path, "--out", tmp_path / "out", "--no-progress"), needle)
    assert not (tmp_path / "out").exists()


# --- numbers beyond what the arithmetic holds ---------------------------------------------------------------

@pytest.mark.parametrize("argv,needle", [(["--lr", "1e300"], "--lr must be within float32's range"),
                                         (["--seed", str(10**20)], "--seed must be <=")],
                         ids=["lr 1e300", "seed 1e20"])
def test_train_numbers_beyond_their_arithmetic_are_refused(vox, tmp_path, argv, needle):
    assert_one_line_error(train_cli(vox, tmp_path / "run", 2, *argv), needle)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv", [["--image-size", 100000]], ids=["image-size 1e5"])
def test_generate_sizes_beyond_the_renderer_are_refused(tmp_path, argv):
    assert_one_line_error(run("generate", *GEN, *argv, "--out", tmp_path / "d"), "--image-size must be <=")
    assert sorted(os.listdir(tmp_path)) == []


# --- a bad or missing zarr.json -------------------------------------------------------------------------

@pytest.mark.parametrize("damage", ["missing", "bad JSON", "not an object"])
@pytest.mark.parametrize("node", ["data/joint_positions", "meta"], ids=["array", "group"])
def test_a_bad_or_missing_node_zarr_json_is_one_line(small_demos, tmp_path, node, damage):
    demos = copy(small_demos, tmp_path / "demos")
    meta = demos / "demos.zarr" / node / "zarr.json"
    assert meta.is_file()
    {"missing": lambda: meta.unlink(), "bad JSON": lambda: meta.write_text('{"zarr_format": 3, "shape": ['),
     "not an object": lambda: meta.write_text("[]")}[damage]()
    before = digest(tmp_path)
    for argv in (["keyframe", demos, "--out", tmp_path / "kf"], ["info", demos, "--verify"]):
        assert_one_line_error(run(*argv), str(meta), "regenerate it")
    assert digest(tmp_path) == before


# --- a full disk, as the writers report it --------------------------------------------------------------

@pytest.mark.parametrize("how", ["safetensors", "torch.save"])
def test_train_on_a_full_disk_is_one_line_and_leaves_nothing(vox, tmp_path, monkeypatch, how):
    import shutil as shutil_module

    import peract_model.checkpoint as checkpoint
    from safetensors import SafetensorError

    if how == "safetensors":   # the error safetensors raises on ENOSPC
        def full(*a, **k):
            raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")
        monkeypatch.setattr(checkpoint, "save_file", full)
    else:                      # torch.save's zip writer on ENOSPC, with no space left
        def full(*a, **k):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 102464 vs 102352")
        usage = shutil_module.disk_usage(tmp_path)
        monkeypatch.setattr(checkpoint.torch, "save", full)
        monkeypatch.setattr(checkpoint.shutil, "disk_usage", lambda p: usage._replace(free=4096))
    r = train_cli(vox, tmp_path / "run", 2)
    assert_one_line_error(r, "No space left on device", "free some space")
    assert sorted(os.listdir(tmp_path)) == []


def test_export_on_a_full_disk_is_one_line_and_leaves_nothing(small_demos, tmp_path, monkeypatch):
    import stages.export as export

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(export, "write_manifest", full)     # the disk fills as the dataset is finished
    assert_one_line_error(run("export", small_demos, "--out", tmp_path / "lr", "--no-progress"),
                          "No space left on device", "free some space")
    assert sorted(os.listdir(tmp_path)) == []


def test_validation_on_a_full_disk_is_one_line_and_leaves_nothing(run4, tmp_path, monkeypatch):
    import stages.evaluate as evaluate

    a = copy(run4, tmp_path / "run")

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(evaluate, "write_json_atomic", full)
    before = digest(tmp_path)
    assert_one_line_error(run("eval", "--run", a, "--episodes", 1, "--episode-length", 1, "--no-progress"),
                          "No space left on device", "free some space")
    assert digest(tmp_path) == before
