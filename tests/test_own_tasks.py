"""A task of the user's own, outside the package: the example of docs/tasks.md ("Write your own
task") generates demos through `peract generate --task-module`, and the same registry finds tasks
through the `peract.tasks` entry points and PERACT_TASK_MODULES."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from peract_cli.main import cli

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
