"""The task suite as a whole: the paper's names, variation counts and templates, and the CLI list.
What every task must do (the task protocol) is in test_task_protocol.py."""
import json
import pytest
from click.testing import CliRunner

from peract_cli.main import cli
from peract_data.tasks import PAPER_TASK_ORDER, TASKS, paper_keyframes_row, paper_success_row

# The paper's Table (tables/task_desc.tex): variations and template words for the tasks we have.
PAPER = {
    "open_drawer": (3, "open the"),
    "slide_block_to_color_target": (4, "slide the block to"),
    "meat_off_grill": (2, "off the grill"),
    "turn_tap": (2, "tap"),
    "put_item_in_drawer": (3, "put the item in the"),
    "push_buttons": (50, "push the"),
    "stack_blocks": (60, "stack"),
}


def test_first_seven_tasks_with_paper_variation_counts():
    for name, (variations, _) in PAPER.items():
        assert name in TASKS, f"missing task {name}"
        assert TASKS[name].num_variations == variations


@pytest.mark.parametrize("name", sorted(PAPER))
def test_goals_use_the_papers_words(name):
    # Goals filled in, distinct per variation, out-of-range variations refused: test_task_protocol.py.
    task = TASKS[name]()
    assert PAPER[name][1] in task.template
    for v in range(task.num_variations):
        assert PAPER[name][1] in task.goal(v)


def test_peract_tasks_lists_every_task():
    r = CliRunner().invoke(cli, ["tasks", "--json"])
    assert r.exit_code == 0
    rows = {row["name"]: row for row in json.loads(r.output[r.output.index("["):])}
    assert set(rows) == set(TASKS)
    for name, (variations, _) in PAPER.items():
        assert rows[name]["variations"] == variations


def test_the_papers_numbers_are_on_the_tasks():
    assert len(PAPER_TASK_ORDER) == 18 and set(PAPER_TASK_ORDER) <= set(TASKS)
    success, keyframes = paper_success_row(), paper_keyframes_row()
    assert list(success) == list(keyframes) == list(PAPER_TASK_ORDER)  # Table 1's column order
    assert success["open_drawer"] == TASKS["open_drawer"].paper_success_10_demos == 68
    assert success["insert_onto_square_peg"] == 4 and keyframes["stack_blocks"] == 14.6
