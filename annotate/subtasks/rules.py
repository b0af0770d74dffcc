"""Deterministic rule-based decomposition of manipulation instructions (the default backend).

Imperative robot instructions are short and regular: `VERB [particle] OBJECT [PREP PHRASE]...`, clauses
joined by "and", "then" or commas. The rules split clauses where a conjunction is followed by a verb,
expand coordinated objects ("both the X and the Y", "both moka pots", "the knife and the fork"), resolve
pronouns ("it", "them", "inside") against the previous subtask, and merge a bare grasp with the placement
that follows it ("pick up the book and place it in the caddy" is one pick-and-place, one gripper cycle).

Target = the object the gripper manipulates, without location qualifiers ("black bowl", not "black bowl
next to the plate"; the qualifier stays in the subtask text). Destination = the receptacle, surface or
reference object it ends at, or None for a direction ("to the left"), a source ("from the table") or a
verb that places nothing (open, close, turn on).

The words the rules know (verbs, particles, prepositions, directions) and the phrase normalisation are in
`phrases.py`; the parse of a clause into verb, object and phrases is in `clauses.py` (`RuleParseError` is
its error); this module turns parsed clauses into subtasks.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from sam3d.annotate.subtasks.clauses import Clause, RuleParseError, parse_clause, split_clauses, split_objects
from sam3d.annotate.subtasks.phrases import (
    MOTION_PREPS,
    PRONOUNS,
    TOKEN_RE,
    TOOL_VERBS,
    VERBS,
    clean_phrase,
    is_direction,
)
from sam3d.schemas.records import SubtaskSpec

RULES_VERSION = "1"
DEFAULT_MAX_SUBTASKS = 8  # the LLM path's limit too (`output.DEFAULT_MAX_SUBTASKS`)

# The three ways out of an instruction the rules cannot turn into subtasks, named in every such error.
WAYS_OUT = (
    'give every episode an instruction the rules can read with --instruction "pick up the cube and place '
    "it in the box\", map the dataset's task strings to instructions or to explicit subtasks with "
    "--task-map FILE.toml, or let a vision-language model name the targets from the frames with "
    "--llm openai|local (an OpenAI-compatible endpoint: --llm openai --llm-url URL --llm-model NAME "
    "--llm-vision yes)"
)


class NoTargetError(RuleParseError):
    """The rules cannot turn the instruction into subtasks with a target object (no object, no
    manipulation verb, another language, more subtasks than allowed). The message names the instruction
    and the ways out (`WAYS_OUT`); the pipeline adds the episode."""


@dataclass
class _Item:
    spec_text: str
    target: str
    destination: str | None
    kind: str  # the clause kind that produced it ("grasp" items can absorb a following "place it")


def _destination(clause: Clause) -> tuple[list[str] | None, bool]:
    """The destination words (None: no destination) and whether it is a pronoun to resolve."""
    if clause.kind in {"act", "grasp"} and clause.head not in TOOL_VERBS:
        # Act and bare-grasp verbs place nothing, except an explicit motion ("take the cup to the sink").
        for p in clause.phrases:
            if p.prep in MOTION_PREPS and clause.kind != "act":
                return (p.words, False) if p.words else (None, True)
        return None, False
    candidates = [p for p in clause.phrases if p.cls in {"place", "relation"}]
    for p in candidates:
        if not p.words:
            return None, True
        if p.words in (["each", "other"], ["one", "another"]):
            return None, False
        if p.words[0] in {"it", "them"} and len(p.words) == 1:
            return None, True
        if not is_direction(p.words):
            return p.words, False
    if clause.dest_pronoun:
        return None, True
    return None, False


def _text(verb: list[str], obj: str, clause: Clause, dest_override: str | None = None) -> str:
    parts = [*verb, obj, *clause.qualifier]
    for p in clause.phrases:
        words = p.words
        if dest_override is not None and (not words or words in (["it"], ["them"])):
            words = ["the", *dest_override.split()]
        parts.extend([*p.prep, *words])
    named = ["the", *dest_override.split()] if dest_override is not None else None
    if (
        clause.dest_pronoun
        and named is not None
        and all(p.words for p in clause.phrases)
        and not any(p.words == named for p in clause.phrases)
    ):  # "put the cup there": name the place in the text
        parts.extend(["in" if clause.head in {"put", "place", "drop"} else "to", *named])
    parts.extend(clause.trailing)
    parts.extend(clause.tail)
    return " ".join(w for w in parts if w)


def _short(text: str, n: int = 120) -> str:
    text = " ".join(text.split())
    return repr(text if len(text) <= n else text[:n] + f"... ({len(text)} characters)")


def decompose_rules(instruction: str, max_subtasks: int = DEFAULT_MAX_SUBTASKS) -> list[SubtaskSpec]:
    """Split `instruction` into ordered subtasks with the rules (see the module docstring). Raises
    `NoTargetError` when they cannot (its message names the instruction and the ways out)."""
    return decompose_rules_noted(instruction, max_subtasks)[0]


def decompose_rules_noted(
    instruction: str, max_subtasks: int = DEFAULT_MAX_SUBTASKS
) -> tuple[list[SubtaskSpec], list[str]]:
    """`decompose_rules` and its notes: the rules hold the LLM path's limits.

    - A clause without a manipulation verb (`VERBS`) is not a subtask: it is dropped, with a note naming
      it ("rm rf" in `put the bowl on the plate; rm -rf /`). When no clause has one, the text is not an
      instruction the rules can read: `NoTargetError`.
    - Text with no English words (another script: a Chinese instruction) is `NoTargetError`.
    - More than `max_subtasks` subtasks is `NoTargetError` (an LLM answer with as many is rejected too).
    """
    try:
        specs, notes = _decompose(instruction)
    except NoTargetError:
        raise
    except RuleParseError as e:
        raise NoTargetError(f"{e}; {WAYS_OUT}") from None
    if len(specs) > max_subtasks:
        raise NoTargetError(
            f"instruction {_short(instruction)} gives {len(specs)} subtasks, more than the limit of "
            f"{max_subtasks} (--max-subtasks); {WAYS_OUT}"
        )
    return specs, notes


def _decompose(instruction: str) -> tuple[list[SubtaskSpec], list[str]]:
    tokens = TOKEN_RE.findall(instruction.lower())
    if not any(t[0].isalnum() for t in tokens):
        unread = any(c.isalpha() for c in instruction)
        raise NoTargetError(
            f"instruction {_short(instruction)} "
            + ("has no words the rules can read (they read English)" if unread else "has no words")
            + f"; {WAYS_OUT}"
        )
    items: list[_Item] = []
    notes: list[str] = []
    for ctoks in split_clauses(tokens):
        clause = parse_clause(ctoks)
        if clause.head not in VERBS:
            notes.append(f"rules: dropped {' '.join(ctoks)!r}: no manipulation verb")
            continue
        dest_words, dest_is_pronoun = _destination(clause)
        prev = items[-1] if items else None
        dest: str | None = clean_phrase(dest_words) if dest_words else None
        if dest_is_pronoun:
            # "put the cup there" with nothing before it: the place is not named, so there is none.
            dest = prev.target if prev is not None else None
        tool = next((p.words for p in clause.phrases if p.cls == "tool" and p.words), None)
        obj_words = clause.obj
        if clause.head in TOOL_VERBS and tool:
            # "wipe the table with the towel": the gripper holds the towel; the table is where it acts.
            dest, obj_words = clean_phrase(obj_words) or None, tool
        if clause.head == "pour":
            src = next((p.words for p in clause.phrases if p.cls == "source" and p.words), None)
            dest = next(
                (
                    clean_phrase(p.words)
                    for p in clause.phrases
                    if p.cls == "place" and p.words and not is_direction(p.words)
                ),
                None,
            )
            if src:  # "pour the water from the cup into the bowl": the cup is what is held.
                obj_words = src

        pronoun_obj = (
            not obj_words
            or (len(obj_words) == 1 and obj_words[0] in PRONOUNS)
            or (len(obj_words) == 2 and obj_words[0] in {"the", "that"} and obj_words[1] == "one")
        )
        if pronoun_obj:
            if prev is None:
                raise RuleParseError(
                    f"instruction {instruction!r}: no object in {' '.join(ctoks)!r} and nothing before it "
                    "to refer to"
                )
            if prev.kind == "grasp":
                # "pick up the book and place it in the caddy": one pick-and-place. Every object the grasp
                # clause picked ("both ... and ...") gets the destination.
                group = [it for it in items if it.kind == "grasp"]
                clause_text = " ".join([*clause.verb, *ctoks[ctoks.index(clause.head) + len(clause.verb) :]])
                if len(group) > 1:  # each subtask handles one of "them"
                    clause_text = re.sub(r"\bthem\b", "it", clause_text)
                for it in group:
                    it.destination = dest if dest != it.target else None
                    it.spec_text = f"{it.spec_text} and {clause_text}"
                    it.kind = "done"
                continue
            # "close it" after putting something in a drawer closes the drawer, not the bowl.
            ref = (prev.destination or prev.target) if clause.kind == "act" else prev.target
            text_obj = f"the {ref}"
            target = ref
            if dest == target:
                dest = None
            items.append(
                _Item(
                    _text(clause.verb, text_obj, clause, dest if dest_is_pronoun else None),
                    target,
                    dest,
                    clause.kind,
                )
            )
            continue

        objects, duplicate = split_objects(obj_words)
        for k, words in enumerate(objects):
            target = clean_phrase(words)
            if not target:
                raise RuleParseError(f"instruction {instruction!r}: no object in {' '.join(ctoks)!r}")
            if duplicate:
                shown = ("one " if k == 0 else "the other ") + target
            elif len(objects) == 1:
                shown = " ".join(clause.shown)  # as written, even when a tool or source became the target
            else:
                shown = " ".join(words)
            # Mark the subtasks of this clause so a following "place it/them" merges into all of them.
            kind = clause.kind if clause.kind != "grasp" or dest is None else "place"
            items.append(
                _Item(
                    _text(clause.verb, shown, clause, dest if dest_is_pronoun else None), target, dest, kind
                )
            )
        # Only the grasp items of the latest clause may absorb a following placement.
        for it in items[: len(items) - len(objects)]:
            if it.kind == "grasp":
                it.kind = "done"
    if not items:
        raise NoTargetError(
            f"instruction {_short(instruction)} names no manipulation verb the rules know"
            + (f" ({'; '.join(notes)})" if notes else "")
            + f"; {WAYS_OUT}"
        )
    specs = [SubtaskSpec(text=it.spec_text, target=it.target, destination=it.destination) for it in items]
    return specs, notes
