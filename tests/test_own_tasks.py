"""A task of the user's own, outside the package: the example of docs/tasks.md ("Write your own
task") generates demos through `peract generate --task-module`, and the same registry finds tasks
through the `peract.tasks` entry points and PERACT_TASK_MODULES."""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.errors import ArtifactError

REPO = Path(__file__).resolve().parents[1]


def example_code() -> str:
    """The first python block of docs/tasks.md's "Write your own task" section."""
    text = (REPO / "docs/tasks.md").read_text()
    section = text.split("## Write your own task", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def my_tasks(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("user") / "my_tasks.py"
    path.write_text(example_code())
    return path


def test_the_documented_task_generates_demos_with_its_keyframes(my_tasks, tmp_path):
    from peract_data.demo_store import DemoReader
    from peract_data.storage import read_manifest
    from peract_data.tasks import TASKS

    out = tmp_path / "demos"
    r = CliRunner().invoke(cli, ["generate", "--task-module", str(my_tasks), "--tasks", "touch_block", "--episodes", "2",
                                 "--image-size", "16", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "touch_block" in TASKS
    manifest = read_manifest(out)
    assert manifest["config"]["task_module"] == [str(my_tasks)] and manifest["config"]["tasks"] == ["touch_block"]
    demos = DemoReader(out)
    assert demos.num_episodes == 2 and all(re.fullmatch(r"touch the (red|blue) block", g) for g in demos.goals)
    r = CliRunner().invoke(cli, ["keyframe", str(out), "--out", str(tmp_path / "kf")])
    assert r.exit_code == 0, r.output
    kf = read_manifest(tmp_path / "kf")["summary"]["tasks"]["touch_block"]
    assert kf["match_rate"] == 1.0 and kf["avg_keyframes"] == 2    # one keyframe per oracle waypoint


def test_task_module_errors_are_one_line(tmp_path):
    (tmp_path / "empty.py").write_text("X = 1\n")
    (tmp_path / "broken.py").write_text("raise RuntimeError('oops')\n")
    for module, message in ((tmp_path / "missing.py", "does not exist"), (tmp_path / "empty.py", "defines no Task"),
                            (tmp_path / "broken.py", "failed to import (RuntimeError: oops)")):
        r = CliRunner().invoke(cli, ["generate", "--task-module", str(module), "--tasks", "x", "--episodes", "1",
                                     "--out", str(tmp_path / "o"), "--no-progress"])
        assert r.exit_code != 0 and message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "o").exists()


def test_clashing_task_name_is_refused(tmp_path):
    (tmp_path / "clash.py").write_text(example_code().replace('"touch_block"', '"open_drawer"'))
    from peract_data.errors import ArtifactError
    from peract_data.tasks import load_task_module

    with pytest.raises(ArtifactError, match="'open_drawer' of task module .* already defined"):
        load_task_module(str(tmp_path / "clash.py"))


def test_entry_points_and_environment_join_the_registry(my_tasks, tmp_path):
    """An installed package's `peract.tasks` entry point and PERACT_TASK_MODULES, seen by `peract tasks`."""
    site = tmp_path / "site"
    (site / "touch_pkg-1.0.dist-info").mkdir(parents=True)
    (site / "touch_pkg.py").write_text(example_code())
    (site / "touch_pkg-1.0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: touch-pkg\nVersion: 1.0\n")
    (site / "touch_pkg-1.0.dist-info" / "entry_points.txt").write_text("[peract.tasks]\ntouch = touch_pkg\n")
    other = tmp_path / "env_tasks.py"
    other.write_text(example_code().replace('"touch_block"', '"touch_block_again"'))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(REPO)]), PERACT_TASK_MODULES=str(other))
    p = subprocess.run([sys.executable, "-m", "peract_cli.main", "tasks", "--json"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rows = {row["name"]: row for row in json.loads(p.stdout)}
    assert {"touch_block", "touch_block_again", "open_drawer"} <= set(rows)
    assert rows["touch_block"]["template"] == "touch the ___ block" and rows["touch_block"]["variations"] == 2
    assert "Warning" not in p.stderr


@pytest.mark.slow
def test_worker_processes_load_the_task_module(my_tasks, tmp_path):
    from stages.generate import GenerateConfig, generate_demos

    cfg = GenerateConfig(tasks=("touch_block",), episodes=2, split="train", image_size=16, workers=2,
                         task_module=(str(my_tasks),))
    one = generate_demos(cfg, tmp_path / "two_workers", progress=False)
    import dataclasses

    same = generate_demos(dataclasses.replace(cfg, workers=1), tmp_path / "one_worker", progress=False)
    assert one["content_id"] == same["content_id"] and one["summary"]["episodes"] == 2


OVERRIDING_TASK = '''
import numpy as np

from peract_data.demos import Waypoint
from peract_data.geometry import top_down_quat
from peract_data.tasks.base import Task


class TouchTheBlock(Task):
    """Written against the protocol alone: goal and reset of its own (no variation_words, no build_scene)."""
    name = "touch_the_block"
    num_variations = 2
    template = "touch the ___ block"

    def goal(self, variation):
        self.check_variation(variation)
        return f"touch the {('near', 'far')[variation]} block"

    def reset(self, world, variation, rng):
        self.check_variation(variation)
        self.variation = variation
        world.add_box("block", [0.025] * 3, [0.4 + 0.15 * variation, rng.uniform(-0.1, 0.1), 0.025], mass=0.1)

    def oracle(self, world):
        block, _ = world.body_pose("block")
        yield Waypoint(block + [0, 0, 0.15], top_down_quat(0.0), gripper_open=False, ignore_collisions=False)
        yield Waypoint(block + [0, 0, 0.045], top_down_quat(0.0), gripper_open=False, ignore_collisions=True)

    def success(self, world):
        block, _ = world.body_pose("block")
        tool, _ = world.tool_pose()
        return bool(np.linalg.norm(tool[:2] - block[:2]) < 0.02 and tool[2] - block[2] < 0.06)
'''


def test_a_task_with_its_own_goal_and_reset_records_demos(tmp_path):
    from peract_data.episodes import record_demo
    from peract_data.tasks import load_task_module

    (tmp_path / "overriding.py").write_text(OVERRIDING_TASK)
    assert load_task_module(str(tmp_path / "overriding.py")) == ("touch_the_block",)
    ep = record_demo("touch_the_block", 0, render=False)  # raises DemoFailure unless success() holds
    assert ep.success and ep.goal == ("touch the near block", "touch the far block")[ep.variation]


def test_a_task_without_oracle_or_with_a_broken_one_is_one_line_and_leaves_nothing(tmp_path):
    """The missing method is named at load time; an oracle that raises names the file, line and method,
    and neither leaves an output nor a .partial folder behind."""
    code = example_code().replace('"touch_block"', '"touch_block_b"')
    (tmp_path / "no_oracle.py").write_text(code.replace("def oracle(", "def expert("))
    (tmp_path / "broken.py").write_text(code.replace("        block, _ = world.body_pose(list(COLORS)[self.variation])\n"
                                                     "        down =", "        down = undefined_name +", 1))
    for module, message in ((tmp_path / "no_oracle.py", f"'touch_block_b' of task module {tmp_path / 'no_oracle.py'} "
                                                        "has no oracle() method"),
                            (tmp_path / "broken.py", f"task 'touch_block_b' of {tmp_path / 'broken.py'} line 29, in "
                                                     "oracle(): NameError: name 'undefined_name' is not defined")):
        out = tmp_path / module.stem
        r = CliRunner().invoke(cli, ["generate", "--task-module", str(module), "--tasks", "touch_block_b",
                                     "--episodes", "1", "--image-size", "16", "--out", str(out), "--no-progress"])
        assert r.exit_code != 0 and message in r.output and len(r.output.strip().splitlines()) == 1, r.output
        assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_task_code_is_part_of_the_content_id_and_of_the_resume_check(tmp_path):
    """Editing one's task file makes other demos (another content id), and a --resume of demos started
    with the old code is refused naming the file."""
    from stages.generate import PARTIAL_STATE, GenerateConfig, generate_demos, partial_path

    path = tmp_path / "my_tasks.py"
    path.write_text(example_code().replace('"touch_block"', '"touch_block_c"'))
    cfg = GenerateConfig(tasks=("touch_block_c",), episodes=1, split="train", image_size=16, task_module=(str(path),))
    first = generate_demos(cfg, tmp_path / "a", progress=False)
    recorded = first["config"]["task_modules"]
    assert recorded == [{"module": str(path), "path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}]
    # a run killed mid-way with the old code, then the file is edited
    partial = partial_path(tmp_path / "b")
    partial.mkdir()
    (partial / PARTIAL_STATE).write_text(json.dumps({"content_id": first["content_id"], "config": first["config"]}))
    path.write_text(path.read_text() + "\n# edited\n")
    with pytest.raises(ArtifactError, match=f"task module {path} has changed since {partial} was started"):
        generate_demos(cfg, tmp_path / "b", resume=True, progress=False)
    assert generate_demos(cfg, tmp_path / "c", progress=False)["content_id"] != first["content_id"]


@pytest.mark.slow
def test_own_task_travels_with_the_checkpoint_to_eval(tmp_path):
    """generate -> keyframe -> voxelize -> train with a task file; `peract eval` in a fresh process (no
    PERACT_TASK_MODULES) finds it from the checkpoint's data contract; edited, it is refused naming the
    file unless --task-module says to use it as it is."""
    path = tmp_path / "my_tasks.py"
    path.write_text(example_code().replace('"touch_block"', '"touch_block_d"'))

    def ok(*args):
        r = CliRunner().invoke(cli, [str(a) for a in args])
        assert r.exit_code == 0, r.output
        return r.output

    ok("generate", "--task-module", path, "--tasks", "touch_block_d", "--episodes", "2", "--recipe", "smoke",
       "--out", tmp_path / "demos", "--no-progress")
    ok("keyframe", tmp_path / "demos", "--out", tmp_path / "kf")
    ok("voxelize", tmp_path / "demos", tmp_path / "kf", "--recipe", "smoke", "--out", tmp_path / "vox", "--no-progress")
    ok("train", tmp_path / "vox", "--recipe", "smoke", "--iterations", "2", "--out", tmp_path / "run", "--no-progress")
    contract = json.loads((tmp_path / "run/train_config.json").read_text())["data_contract"]
    assert [m["path"] for m in contract["task_modules"]] == [str(path)]
    env = {k: v for k, v in os.environ.items() if k != "PERACT_TASK_MODULES"}
    env["PYTHONPATH"] = str(REPO)
    p = subprocess.run([sys.executable, "-m", "peract_cli.main", "eval", "--checkpoint", str(tmp_path / "run"),
                        "--split", "test", "--episodes", "1", "--recipe", "smoke", "--no-progress"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads((tmp_path / "run/eval/test/results.json").read_text())["per_task"]["touch_block_d"]["episodes"] == 1
    path.write_text(path.read_text() + "\n# edited\n")
    args = ["eval", "--checkpoint", str(tmp_path / "run"), "--split", "test", "--episodes", "1", "--recipe", "smoke",
            "--out", str(tmp_path / "e2"), "--no-progress"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code != 0 and f"task module {path} has changed since the data of checkpoint" in r.output
    assert f"pass --task-module {path}" in r.output and len(r.output.strip().splitlines()) == 1
    ok(*args, "--task-module", path)


def test_a_recipe_names_its_task_module_as_a_string_or_a_list(tmp_path, monkeypatch):
    from stages.recipes import load_recipe

    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_tasks.py").write_text(example_code().replace('"touch_block"', '"touch_block_e"'))
    for value in ("my_tasks.py", ["my_tasks.py"]):
        (tmp_path / "mine.json").write_text(json.dumps({"tasks": ["touch_block_e"], "generate": {
            "task_module": value, "episodes": 1, "image_size": 16}}))
        assert load_recipe("./mine.json").generate.task_module == ("my_tasks.py",)
    r = CliRunner().invoke(cli, ["generate", "--recipe", "./mine.json", "--out", "demos", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "demos/manifest.json").read_text())["config"]["task_module"] == [
        str(tmp_path / "my_tasks.py")]
