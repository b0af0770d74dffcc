"""The rule-based decomposer: LIBERO-Long exactly, the synthetic tasks, and held-out phrasing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sam3d.annotate.subtasks.decompose import RuleDecomposer
from sam3d.annotate.subtasks.phrases import is_direction, match_prep, singular
from sam3d.annotate.subtasks.rules import NoTargetError, RuleParseError, clean_phrase, decompose_rules
from sam3d.errors import exit_code_of

DATA = Path(__file__).parent / "data"

# LIBERO-Long (LIBERO-10): instruction -> [(target, destination), ...]
LIBERO_LONG = {
    "turn on the stove and put the moka pot on it": [("stove", None), ("moka pot", "stove")],
    "put the black bowl in the bottom drawer of the cabinet and close it": [
        ("black bowl", "bottom drawer of the cabinet"),
        ("bottom drawer of the cabinet", None),
    ],
    "put the yellow and white mug in the microwave and close it": [
        ("yellow and white mug", "microwave"),
        ("microwave", None),
    ],
    "put both moka pots on the stove": [("moka pot", "stove"), ("moka pot", "stove")],
    "put both the alphabet soup and the cream cheese box in the basket": [
        ("alphabet soup", "basket"),
        ("cream cheese box", "basket"),
    ],
    "put both the alphabet soup and the tomato sauce in the basket": [
        ("alphabet soup", "basket"),
        ("tomato sauce", "basket"),
    ],
    "put both the cream cheese box and the butter in the basket": [
        ("cream cheese box", "basket"),
        ("butter", "basket"),
    ],
    "put the white mug on the left plate and put the yellow and white mug on the right plate": [
        ("white mug", "left plate"),
        ("yellow and white mug", "right plate"),
    ],
    "put the white mug on the plate and put the chocolate pudding to the right of the plate": [
        ("white mug", "plate"),
        ("chocolate pudding", "plate"),
    ],
    "pick up the book and place it in the back compartment of the caddy": [
        ("book", "back compartment of the caddy")
    ],
}


@pytest.mark.parametrize("instruction", list(LIBERO_LONG))
def test_libero_long_targets_and_destinations_exact(instruction):
    got = [(s.target, s.destination) for s in decompose_rules(instruction)]
    assert got == LIBERO_LONG[instruction]


def test_libero_long_subtask_texts_resolve_pronouns():
    texts = {i: [s.text for s in decompose_rules(i)] for i in LIBERO_LONG}
    assert texts["turn on the stove and put the moka pot on it"] == [
        "turn on the stove",
        "put the moka pot on the stove",
    ]
    assert texts["put the black bowl in the bottom drawer of the cabinet and close it"][1] == (
        "close the bottom drawer of the cabinet"
    )
    assert texts["put both moka pots on the stove"] == [
        "put one moka pot on the stove",
        "put the other moka pot on the stove",
    ]
    assert texts["pick up the book and place it in the back compartment of the caddy"] == [
        "pick up the book and place it in the back compartment of the caddy"
    ]


def test_synthetic_sample_tasks():
    from sam3d.demo.sample import TASKS

    for instruction, pairs in TASKS:
        assert [(s.target, s.destination) for s in decompose_rules(instruction)] == [tuple(p) for p in pairs]


def _accuracy(name: str) -> tuple[float, float, list[str]]:
    """(instruction-level exact accuracy, subtask-level accuracy, misses) on a labelled set."""
    items = json.loads((DATA / name).read_text())["items"]
    exact, sub_ok, sub_total, misses = 0, 0, 0, []
    for it in items:
        expected = [tuple(e) for e in it["expected"]]
        try:
            got = [(s.target, s.destination) for s in decompose_rules(it["instruction"])]
        except RuleParseError as e:
            got = [("<error>", str(e))]
        exact += got == expected
        sub_total += len(expected)
        sub_ok += sum(g == e for g, e in zip(got, expected, strict=False)) if len(got) == len(expected) else 0
        if got != expected:
            misses.append(f"{it['instruction']!r}: got {got}, expected {expected}")
    return exact / len(items), sub_ok / sub_total, misses


@pytest.mark.parametrize(
    "name, minimum", [("heldout_instructions.json", 0.9), ("blind_instructions.json", 0.85)]
)
def test_held_out_phrasing_accuracy(name, minimum):
    """Instructions from CALVIN, LIBERO-Spatial/Object/Goal/90, BridgeData, DROID, RT-1 and Open-X style
    teleoperation, labelled by hand before the rules ran on them (see the files' "about")."""
    exact, per_subtask, misses = _accuracy(name)
    assert exact >= minimum, f"{name}: exact accuracy {exact:.2%} < {minimum:.0%}; misses:\n" + "\n".join(
        misses
    )
    assert per_subtask >= minimum


def test_held_out_sets_are_large_and_diverse():
    for name, n_min in (("heldout_instructions.json", 40), ("blind_instructions.json", 30)):
        items = json.loads((DATA / name).read_text())["items"]
        assert len(items) >= n_min
        assert len({it["source"] for it in items}) >= 4
        assert len({it["instruction"] for it in items}) == len(items)


@pytest.mark.parametrize(
    "instruction, expected",
    [
        ("Pick up the cup.", [("cup", None)]),
        ("turn the stove on", [("stove", None)]),
        ("pick the cup up and put it in the sink", [("cup", "sink")]),
        ("put the bowl on the plate; then open the drawer", [("bowl", "plate"), ("drawer", None)]),
        (
            "first open the drawer, then put the cup inside and close it",
            [("drawer", None), ("cup", "drawer"), ("drawer", None)],
        ),
        ("pick up both cups and put them in the sink", [("cup", "sink"), ("cup", "sink")]),
        (
            "put the cup, the spoon and the plate in the sink",
            [("cup", "sink"), ("spoon", "sink"), ("plate", "sink")],
        ),
        ("please put the cup there", [("cup", None)]),
    ],
)
def test_common_phrasing(instruction, expected):
    assert [(s.target, s.destination) for s in decompose_rules(instruction)] == expected


@pytest.mark.parametrize("instruction", ["", "...", "put it in the box", "open"])
def test_unparseable_instructions_are_clear_errors(instruction):
    with pytest.raises(RuleParseError):
        decompose_rules(instruction)
    with pytest.raises(NoTargetError, match="--instruction") as err:  # bad input: exit 2, the ways out
        RuleDecomposer().decompose(instruction)
    assert exit_code_of(err.value) == 2


def test_rules_are_deterministic_and_recorded_as_rules():
    d1 = RuleDecomposer().decompose("put both moka pots on the stove")
    d2 = RuleDecomposer().decompose("put both moka pots on the stove")
    assert d1 == d2 and d1.backend == "rules" and d1.note is None


def test_clean_phrase():
    assert clean_phrase("the bottom drawer of the cabinet") == "bottom drawer of the cabinet"
    assert clean_phrase("both the red block left") == "red block"
    assert clean_phrase("The Black Bowl".lower()) == "black bowl"


def test_phrase_vocabulary_and_normalisation():
    tokens = ["to", "the", "left", "of", "the", "plate"]
    assert match_prep(tokens, 0) == (("to", "the", "left", "of"), "relation")  # the longest one wins
    assert match_prep(tokens, 1) is None and match_prep(["into"], 0) == (("into",), "place")
    assert is_direction(["the", "left", "side"]) and is_direction(["all", "the", "way"])
    assert not is_direction(["the", "plate"])
    words = ("knives", "cherries", "boxes", "pots", "glass")
    assert [singular(w) for w in words] == ["knife", "cherry", "box", "pot", "glass"]
