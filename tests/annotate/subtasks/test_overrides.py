"""Instruction overrides: --instruction and --task-map (the TOML form of issue 13), validated with errors
naming the file and key, recorded in the subtasks step's config (and only there)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sam3d.annotate.subtasks.decompose import RuleDecomposer
from sam3d.annotate.subtasks.overrides import (
    TASK_MAP_BACKEND,
    OverrideDecomposer,
    TaskMapError,
    load_task_map,
    with_overrides,
)
from sam3d.annotate.subtasks.rules import NoTargetError
from sam3d.annotate.subtasks.step import SubtaskStep
from sam3d.errors import EXIT_BAD_INPUT, exit_code_of

ISSUE_MAP = """
[tasks]
"pick and place" = "pick up the cube and place it in the box"   # task string -> instruction
[tasks."wipe"]                                                   # task string -> explicit subtasks
subtasks = [{ text = "pick up the towel", target = "towel" },
            { text = "wipe the table with the towel", target = "towel", destination = "table" }]
"""


def _map(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tasks.toml"
    path.write_text(text)
    return path


def test_the_issues_task_map(tmp_path):
    tm = load_task_map(_map(tmp_path, ISSUE_MAP))
    assert tm.tasks["pick and place"] == "pick up the cube and place it in the box"
    wipe = tm.tasks["wipe"]
    assert [(s.text, s.target, s.destination) for s in wipe] == [
        ("pick up the towel", "towel", None),
        ("wipe the table with the towel", "towel", "table"),
    ]
    dec = with_overrides(RuleDecomposer(), None, tm.path)
    d = dec.decompose("pick and place")
    assert d.instruction == "pick up the cube and place it in the box" and d.backend == "rules"
    assert [(s.target, s.destination) for s in d.subtasks] == [("cube", "box")]
    d = dec.decompose("wipe")
    assert d.backend == TASK_MAP_BACKEND and [s.target for s in d.subtasks] == ["towel", "towel"]
    assert d.instruction == "pick up the towel, then wipe the table with the towel"
    # A task the map does not name keeps its own text (and its decomposition is the rules' own).
    d = dec.decompose("put the bowl on the plate")
    assert d.instruction is None and [(s.target, s.destination) for s in d.subtasks] == [("bowl", "plate")]
    # Whitespace in task strings does not matter.
    assert dec.decompose("  pick   and place ").instruction == "pick up the cube and place it in the box"


@pytest.mark.parametrize(
    "text,says",
    [
        ("[tasks\n", "not valid TOML"),
        ('tasks = "x"\n', "needs a [tasks] table"),
        ('[other]\na = "b"\n', "unknown key 'other'"),
        ('[tasks]\n"pick and place" = 3\n', 'tasks."pick and place": expected an instruction'),
        ('[tasks]\n"pick and place" = "  "\n', 'tasks."pick and place": empty instruction'),
        ('[tasks."wipe"]\nsubtask = []\n', 'tasks."wipe".subtask: unknown key'),
        ('[tasks."wipe"]\nsubtasks = []\n', 'tasks."wipe".subtasks: expected a non-empty list'),
        (
            '[tasks."wipe"]\nsubtasks = [{ text = "wipe it" }]\n',
            r'tasks."wipe".subtasks[0].target: required',
        ),
        (
            '[tasks."wipe"]\nsubtasks = [{ text = "wipe", target = "towel", colour = "red" }]\n',
            r'tasks."wipe".subtasks[0].colour: unknown key',
        ),
        (
            '[tasks."wipe"]\nsubtasks = [{ text = "wipe", target = "towel", destination = 1 }]\n',
            r'tasks."wipe".subtasks[0].destination',
        ),
        ('[tasks."wipe"]\nsubtasks = [{ text = "wipe", target = "the" }]\n', "names no object"),
    ],
)
def test_bad_task_maps_name_the_file_and_key(tmp_path, text, says):
    path = _map(tmp_path, text)
    with pytest.raises(TaskMapError, match=re.escape(says)) as err:
        load_task_map(path)
    assert str(path) in str(err.value) and exit_code_of(err.value) == EXIT_BAD_INPUT


def test_instruction_override_and_its_errors(tmp_path):
    dec = with_overrides(RuleDecomposer(), "pick up the cube and place it in the box", None)
    for task in ("pick and place", "anything at all"):
        d = dec.decompose(task)
        assert d.instruction == "pick up the cube and place it in the box"
        assert [(s.target, s.destination) for s in d.subtasks] == [("cube", "box")]
    with pytest.raises(TaskMapError, match="not both"):
        with_overrides(RuleDecomposer(), "x", _map(tmp_path, ISSUE_MAP))
    with pytest.raises(TaskMapError, match="no such file"):
        with_overrides(RuleDecomposer(), None, tmp_path / "nope.toml")
    # An override the rules cannot read is the same exit 2, naming the override's text.
    with pytest.raises(NoTargetError, match="'task 1'"):
        with_overrides(RuleDecomposer(), "task 1", None).decompose("pick and place")


def test_overrides_are_in_the_subtasks_step_config_only_when_given(tmp_path):
    plain = SubtaskStep(decomposer=RuleDecomposer())
    assert with_overrides(RuleDecomposer(), None, None) == RuleDecomposer()
    a = SubtaskStep(
        decomposer=with_overrides(RuleDecomposer(), "pick up the cube and place it in the box", None)
    )
    b = SubtaskStep(
        decomposer=with_overrides(RuleDecomposer(), "pick up the cube and place it in the bin", None)
    )
    c = SubtaskStep(decomposer=with_overrides(RuleDecomposer(), None, _map(tmp_path, ISSUE_MAP)))
    hashes = {s.record().config_hash for s in (plain, a, b, c)}
    assert len(hashes) == 4
    assert c.config()["decomposer"]["override"]["task_map"]["pick and place"].startswith("pick up the cube")
    # The map's content is recorded, not its path: the same map elsewhere keys the same cache.
    other = tmp_path / "elsewhere"
    other.mkdir()
    c2 = SubtaskStep(decomposer=with_overrides(RuleDecomposer(), None, _map(other, ISSUE_MAP)))
    assert c2.record().config_hash == c.record().config_hash
    assert isinstance(c.decomposer, OverrideDecomposer) and not c.decomposer.sees_frames
