"""Validation of untrusted LLM answers (parsed as data, never evaluated)."""

from __future__ import annotations

import json

import pytest

from sam3d.annotate.subtasks.output import SubtaskOutputError, parse_subtasks, subtasks_json_schema
from sam3d.annotate.subtasks.prompt import load_prompt


def _answer(*subtasks) -> str:
    return json.dumps(
        {"subtasks": [dict(zip(("text", "target", "destination"), s, strict=True)) for s in subtasks]}
    )


def test_good_answer_is_normalised_like_the_rules():
    specs = parse_subtasks(
        _answer(
            ("Put  the bowl\non the plate", "The Black Bowl", "the plate"), ("close it", "drawer", "none")
        )
    )
    assert [(s.text, s.target, s.destination) for s in specs] == [
        ("Put the bowl on the plate", "black bowl", "plate"),
        ("close it", "drawer", None),
    ]


def test_code_fences_and_trailing_prose_are_tolerated():
    raw = _answer(("pick up the cup", "cup", None))
    assert parse_subtasks(f"```json\n{raw}\n```")[0].target == "cup"
    assert parse_subtasks(f"Sure! {raw} Hope this helps.")[0].target == "cup"


@pytest.mark.parametrize(
    "raw, reason",
    [
        ("", "no JSON object"),
        ("[1, 2]", "no JSON object"),
        ('{"subtasks": [', "invalid JSON"),
        ('{"steps": []}', "schema"),
        ('{"subtasks": [{"text": "x", "target": "cup", "destination": null, "code": "rm -rf /"}]}', "schema"),
        ('{"subtasks": [{"text": "x", "target": 3, "destination": null}]}', "schema"),
        ('{"subtasks": [{"text": "x", "target": "the", "destination": null}]}', "no target"),
        (_answer(*[("x", "cup", None)] * 9), "more than the limit of 8"),
    ],
)
def test_invalid_answers_name_the_reason(raw, reason):
    with pytest.raises(SubtaskOutputError, match=reason):
        parse_subtasks(raw)


def test_schema_is_strict_mode_compatible():
    schema = subtasks_json_schema(5)
    item = schema["properties"]["subtasks"]["items"]
    assert schema["additionalProperties"] is False and item["additionalProperties"] is False
    assert set(item["required"]) == set(item["properties"]) == {"text", "target", "destination"}
    assert schema["properties"]["subtasks"]["maxItems"] == 5


def test_prompt_is_packaged_versioned_and_fills_the_instruction():
    p = load_prompt()
    assert p.name == "decompose-v1" and p.version.startswith("decompose-v1+")
    msgs = p.messages("  open the drawer ")
    assert msgs[0]["role"] == "system" and "JSON only" in msgs[0]["content"]
    assert msgs[1]["content"].startswith("Instruction: open the drawer")
    with pytest.raises(
        ValueError, match="unknown prompt 'nope'; packaged prompts: \\['decompose-v1', 'vlm-decompose-v1'\\]"
    ):
        load_prompt("nope")


def test_phrases_the_instruction_never_names_are_rejected():
    instruction = "put both moka pots on the stove"
    ok = parse_subtasks(
        _answer(("put a moka pot on the stove", "moka pot", "stove")), instruction=instruction
    )
    assert ok[0].target == "moka pot"  # "pots" -> "pot" is the same word
    with pytest.raises(SubtaskOutputError, match="target 'robot arm' is not named in the instruction"):
        parse_subtasks(_answer(("move the arm", "robot arm", "stove")), instruction=instruction)
    with pytest.raises(SubtaskOutputError, match="destination 'kitchen table' is not named"):
        parse_subtasks(_answer(("put it down", "moka pot", "kitchen table")), instruction=instruction)
