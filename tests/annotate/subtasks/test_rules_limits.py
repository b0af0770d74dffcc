"""The rules hold the LLM path's limits: at most --max-subtasks, a clause without a manipulation verb is
no subtask (dropped, with a note), and text they cannot read is bad input pointing to --llm and the
overrides. The cases are issue 13's, tried as a new user would."""

from __future__ import annotations

import pytest

from sam3d.annotate.subtasks.decompose import RuleDecomposer
from sam3d.annotate.subtasks.rules import NoTargetError, decompose_rules, decompose_rules_noted
from sam3d.errors import EXIT_BAD_INPUT, exit_code_of

WAYS_OUT = ("--instruction", "--task-map", "--llm")


def _ways_out(err: BaseException) -> None:
    assert exit_code_of(err) == EXIT_BAD_INPUT
    for flag in WAYS_OUT:
        assert flag in str(err), f"{flag} not in {err}"


def test_ten_thousand_characters_is_refused_over_max_subtasks():
    text = ("pick up the cube and place it in the box, then " * 250)[:10_000]
    assert len(text) == 10_000
    with pytest.raises(NoTargetError, match=r"gives \d+ subtasks, more than the limit of 8") as err:
        decompose_rules(text)
    _ways_out(err.value)
    assert "10000 characters" in str(err.value) and len(str(err.value)) < 1000  # the text is not echoed
    # The limit is the option's: 3 of them fit under --max-subtasks 3.
    three = "put the cup on the plate, put the fork on the plate and put the knife in the drawer"
    assert len(decompose_rules(three, max_subtasks=3)) == 3
    with pytest.raises(NoTargetError, match="more than the limit of 2"):
        RuleDecomposer(max_subtasks=2).decompose(three)


def test_shell_injection_keeps_the_subtask_and_drops_the_clause_without_a_verb():
    specs, notes = decompose_rules_noted('put the "bowl" on the {plate}; rm -rf /')
    assert [(s.target, s.destination) for s in specs] == [("bowl", "plate")]
    assert notes == ["rules: dropped 'rm rf': no manipulation verb"]
    d = RuleDecomposer().decompose('put the "bowl" on the {plate}; rm -rf /')
    assert d.backend == "rules" and "rm rf" in d.note and len(d.subtasks) == 1


@pytest.mark.parametrize(
    "instruction,says",
    [
        ("把红色的杯子放到盘子上", "no words the rules can read"),
        ("ls -la && echo hello", "names no manipulation verb"),
        ("task 1", "names no manipulation verb"),
        ("pick and place", "no object in 'pick'"),
        ("", "has no words"),
    ],
)
def test_unreadable_text_points_to_llm_and_overrides(instruction, says):
    with pytest.raises(NoTargetError, match=says) as err:
        RuleDecomposer().decompose(instruction)
    _ways_out(err.value)


def test_limits_keep_ordinary_instructions_unchanged():
    d = RuleDecomposer().decompose("pick up the book and place it in the back compartment of the caddy")
    assert d.note is None
    assert [(s.target, s.destination) for s in d.subtasks] == [("book", "back compartment of the caddy")]
    assert RuleDecomposer().describe() == {"backend": "rules", "rules_version": "1"}  # config hash as before
