"""The rule grammar's parse: an instruction's tokens split into clauses, each clause into its verb, its
direct object and its prepositional phrases, and a coordinated object into the objects it names.

`rules.py` turns the parsed clauses into subtasks (targets, destinations, pronouns, merged grasps); the
words both know are in `phrases.py`.
"""

from __future__ import annotations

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
    RELATIVE_MARKERS,
    TRAILING_PARTICLES,
    VERBS,
    match_prep,
    singular,
)
from sam3d.errors import UserError


class RuleParseError(UserError, ValueError):
    """The instruction has no phrasing the rules understand (no object, or an unresolved pronoun): bad
    input, exit 2."""


@dataclass
class Phrase:
    """A prepositional phrase: the preposition, its class (`phrases.match_prep`) and the words after it."""

    prep: tuple[str, ...]
    cls: str
    words: list[str]


@dataclass
class Clause:
    """One parsed clause; `kind` is how the rules treat it: a bare grasp, an act in place, or a placement."""

    verb: list[str]  # the verb and its particle, as written
    head: str  # the verb's base word
    obj: list[str]  # the direct object as written (may hold a coordination or a pronoun)
    phrases: list[Phrase] = field(default_factory=list)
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


def _is_verb_start(tokens: list[str], i: int) -> bool:
    """Does a new clause start at `tokens[i]` (after a conjunction)? Skips fillers like "then"."""
    while i < len(tokens) and tokens[i] in {"then", "also", "finally", "next", "please", "now", "go"}:
        i += 1
    return i < len(tokens) and tokens[i] in VERBS


def split_clauses(tokens: list[str]) -> list[list[str]]:
    """The tokens of each clause: split at sentence punctuation, "then", "after that", and at "and" or a
    comma followed by a verb."""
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


def parse_clause(tokens: list[str]) -> Clause:
    """One clause's tokens -> its verb, direct object, phrases and the words kept for the text only."""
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
    phrases: list[Phrase] = []
    j = 0
    current = obj
    while j < len(rest):
        m = match_prep(rest, j)
        # "of" is no preposition here: "the bottom drawer of the cabinet" is one object.
        if m is not None:
            words, cls = m
            phrases.append(Phrase(prep=words, cls=cls, words=[]))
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
    return Clause(verb, head, obj, phrases, tail, trailing, dest_pronoun, qualifier, shown=indirect + obj)


def split_objects(obj: list[str]) -> tuple[list[list[str]], bool]:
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
