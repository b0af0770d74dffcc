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
`phrases.py`; this module is the grammar over them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from sam3d.annotate.subtasks.phrases import (
    ACT_VERBS,
    CLAUSE_STOPS,
    DETERMINERS,
    DIRECTION_WORDS,
    FILLERS,
    GRASP_VERBS,
    INDIRECT_OBJECTS,
    MOTION_PREPS,
    PHRASAL,
    PRONOUNS,
    RELATIVE_MARKERS,
    TOKEN_RE,
    TOOL_VERBS,
    TRAILING_PARTICLES,
    VERBS,
    clean_phrase,
    is_direction,
    match_prep,
    singular,
)
from sam3d.errors import UserError
from sam3d.schemas.records import SubtaskSpec

RULES_VERSION = "1"
DEFAULT_MAX_SUBTASKS = 8  # the LLM path's limit too (`output.DEFAULT_MAX_SUBTASKS`)

# The three ways out of an instruction the rules cannot turn into subtasks, named in every such error.
WAYS_OUT = (
    'give every episode an instruction the rules can read with --instruction "pick up the cube and place '
    "it in the box\", map the dataset's task strings to instructions or to explicit subtasks with "
    "--task-map FILE.toml, or let a vision-language model name the targets from the frames with "
    "--llm openai|local"
)


class RuleParseError(UserError, ValueError):
    """The instruction has no phrasing the rules understand (no object, or an unresolved pronoun): bad
    input, exit 2."""


class NoTargetError(RuleParseError):
    """The rules cannot turn the instruction into subtasks with a target object (no object, no
    manipulation verb, another language, more subtasks than allowed). The message names the instruction
    and the ways out (`WAYS_OUT`); the pipeline adds the episode."""


# --- data -------------------------------------------------------------------------------------------


@dataclass
class _Phrase:
    prep: tuple[str, ...]
    cls: str
    words: list[str]


@dataclass
class _Clause:
    verb: list[str]  # the verb and its particle, as written
    head: str  # the verb's base word
    obj: list[str]  # the direct object as written (may hold a coordination or a pronoun)
    phrases: list[_Phrase] = field(default_factory=list)
    tail: list[str] = field(default_factory=list)  # a purpose/adverbial clause kept for the text only
    trailing: list[str] = field(default_factory=list)  # a trailing particle/adverb ("on", "upright")
    dest_pronoun: bool = False  # "there" / a bare "inside"
    qualifier: list[str] = field(default_factory=list)  # "lying" in "the block lying in the drawer"
    shown: list[str] = field(default_factory=list)  # the object as the subtask text shows it

    @property
    def kind(self) -> str:
        if self.head in GRASP_VERBS and not any(p.prep in MOTION_PREPS for p in self.phrases):
            return "grasp"
        if self.head in ACT_VERBS:
            return "act"
        return "place"


@dataclass
class _Item:
    spec_text: str
    target: str
    destination: str | None
    kind: str  # the clause kind that produced it ("grasp" items can absorb a following "place it")


# --- parsing ------------------------------------------------------------------------------------------


def _is_verb_start(tokens: list[str], i: int) -> bool:
    """Does a new clause start at `tokens[i]` (after a conjunction)? Skips fillers like "then"."""
    while i < len(tokens) and tokens[i] in {"then", "also", "finally", "next", "please", "now", "go"}:
        i += 1
    return i < len(tokens) and tokens[i] in VERBS


def _split_clauses(tokens: list[str]) -> list[list[str]]:
    clauses: list[list[str]] = [[]]
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if (
            tok in {";", ".", "!", "?", ":"}
            or tok == "then"
            and clauses[-1]
            or tok == "and"
            and (_is_verb_start(tokens, i + 1) or tokens[i + 1 : i + 2] == ["then"])
        ):
            clauses.append([])
        elif tok == ",":
            j = i + 1
            if j < len(tokens) and tokens[j] == "and":
                j += 1
            if _is_verb_start(tokens, j) or tokens[j : j + 1] == ["then"]:
                clauses.append([])
                i = j - 1 if tokens[j - 1] == "and" and j - 1 > i else i
            else:
                clauses[-1].append(tok)
        elif tok in {"after", "afterwards"} and clauses[-1] and tokens[i + 1 : i + 2] in (["that"], ["this"]):
            clauses.append([])
            i += 1
        else:
            clauses[-1].append(tok)
        i += 1
    return [c for c in clauses if c]


def _parse_clause(tokens: list[str]) -> _Clause:
    i = 0
    # Leading fillers ("please", "go", "first", "then", "and") unless the filler is itself the verb.
    while i < len(tokens) - 1 and tokens[i] in FILLERS and tokens[i] not in VERBS:
        i += 1
    if i < len(tokens) - 1 and tokens[i] == "go" and tokens[i + 1] in VERBS:
        i += 1
    if i >= len(tokens):
        raise RuleParseError("empty clause")
    head = tokens[i]
    verb = [head]
    i += 1
    if i < len(tokens) and (head, tokens[i]) in PHRASAL:
        # "pick up the cup" / "turn on the stove": the particle sits right after the verb, unless it is
        # followed by nothing (then it is a trailing particle, handled below).
        verb.append(tokens[i])
        i += 1
    rest = tokens[i:]
    trailing: list[str] = []
    # "turn the stove on", "pick the cup up": a phrasal particle at the very end.
    if len(verb) == 1 and rest and (head, rest[-1]) in PHRASAL and rest[-1] in TRAILING_PARTICLES:
        trailing = [rest[-1]]
        rest = rest[:-1]

    tail: list[str] = []
    for j, w in enumerate(rest):
        # A purpose clause ("to open the drawer") or an adverbial clause ends the parse.
        if (w == "to" and j + 1 < len(rest) and rest[j + 1] in VERBS) or w in CLAUSE_STOPS:
            tail = rest[j:]
            rest = rest[:j]
            break

    obj: list[str] = []
    phrases: list[_Phrase] = []
    j = 0
    current = obj
    while j < len(rest):
        m = match_prep(rest, j)
        # "of" is no preposition here: "the bottom drawer of the cabinet" is one object.
        if m is not None:
            words, cls = m
            phrases.append(_Phrase(prep=words, cls=cls, words=[]))
            current = phrases[-1].words
            j += len(words)
            continue
        current.append(rest[j])
        j += 1
    indirect: list[str] = []
    if len(obj) > 1 and obj[0] in INDIRECT_OBJECTS:
        indirect, obj = obj[:1], obj[1:]
    qualifier: list[str] = []
    for k, w in enumerate(obj):
        if k > 0 and w in RELATIVE_MARKERS:
            qualifier = obj[k:]
            obj = obj[:k]
            break
    # Trailing adverbs ("rotate it left", "move the door all the way") are kept for the text only.
    while len(obj) > 1 and (obj[-1] in DIRECTION_WORDS or (obj[-1] in DETERMINERS and trailing)):
        trailing.insert(0, obj.pop())
    dest_pronoun = False
    if obj and obj[-1] in {"there", "here"}:
        obj = obj[:-1]
        dest_pronoun = True
    # "put the bowl inside": a place preposition with no object refers back to the previous subtask.
    for p in list(phrases):
        if not p.words and p.cls == "place":
            dest_pronoun = True
        if p.words in (["there"], ["here"]):
            p.words = []
            dest_pronoun = True
    # The locals are named and ordered as the fields.
    return _Clause(verb, head, obj, phrases, tail, trailing, dest_pronoun, qualifier, shown=indirect + obj)


def _split_objects(obj: list[str]) -> tuple[list[list[str]], bool]:
    """Coordinated objects -> list of objects; the flag says whether "both" asked for a duplicate."""
    words = [w for w in obj if w != ","] if "both" in obj else obj
    if words[:1] == ["both"] or (len(words) > 1 and words[0] in {"the", "all"} and words[1] == "both"):
        words = words[words.index("both") + 1 :]
        if "and" in words:
            k = words.index("and")
            return [words[:k], words[k + 1 :]], False
        # "both moka pots": two of the same kind, in the singular.
        return [words[:-1] + [singular(words[-1])]] * 2, True
    parts: list[list[str]] = [[]]
    for k, w in enumerate(words):
        nxt = words[k + 1] if k + 1 < len(words) else ""
        # Split "the knife and the fork" / "the cup, the plate" but keep "the yellow and white mug".
        if w in {"and", ","} and nxt in {"the", "a", "an", "some"} and parts[-1]:
            parts.append([])
        elif w == "and" and parts[-1] and parts[-1][-1] == ",":
            parts[-1].pop()
            parts.append([])
        else:
            parts[-1].append(w)
    parts = [[w for w in p if w != ","] for p in parts]
    return [p for p in parts if p], False


def _destination(clause: _Clause) -> tuple[list[str] | None, bool]:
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


def _text(verb: list[str], obj: str, clause: _Clause, dest_override: str | None = None) -> str:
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
    for ctoks in _split_clauses(tokens):
        clause = _parse_clause(ctoks)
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

        objects, duplicate = _split_objects(obj_words)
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
