"""The words the subtask rules know, and the normalisation of a phrase into a detector phrase.

Shared by the rule grammar (`clauses.py`, `rules.py`: clauses, objects, destinations) and the check of
LLM answers (`output.py`), so a target is normalised the same way whichever backend produced it.
"""

from __future__ import annotations

import re

# --- vocabulary -------------------------------------------------------------------------------------


def _words(text: str) -> set[str]:
    return set(text.split())


GRASP_VERBS = _words("pick grab grasp take lift hold raise get fetch remove unstack retrieve collect seize")
# Verbs that act on an object in place: prepositional phrases after them qualify, never place.
ACT_VERBS = _words(
    """
    open close shut turn switch press toggle rotate flip fold unfold twist knock tip wipe clean sweep
    scrub stir use unplug uncover tilt spin squeeze unzip zip pour shake erase dust brush tap hit touch
    point wave unscrew screw lock unlock start stop activate
    """
)
# Verbs that move the object somewhere: their (first) destination phrase is the destination.
PLACE_VERBS = _words(
    """
    put place move stack set drop insert hang push pull slide transfer bring lay throw toss carry drag
    return position rest relocate shift deposit load stand lean plug cover arrange rearrange hand give
    sort store fit dump empty fill nudge poke roll swap replace
    """
)
VERBS = GRASP_VERBS | ACT_VERBS | PLACE_VERBS
# Verbs whose "with" phrase names the held tool: "wipe the table with the towel" holds the towel.
TOOL_VERBS = _words("wipe clean sweep scrub stir dust brush scoop hit tap cover")

PHRASAL = {
    tuple(p.split())
    for p in """
    pick up, pick out, put down, set down, lift up, turn on, turn off, switch on, switch off, take out,
    pull out, put away, put back, knock over, tip over, turn over, push down, pull up, pull open, push
    open, push close, push shut, lay down, place down, hand over
    """.replace("\n", " ").split(", ")
}
# Words that can end a clause as the second half of a phrasal verb: "turn the stove on".
TRAILING_PARTICLES = _words("on off up down over out away open")

FILLERS = _words(
    """
    please now first firstly next then finally lastly also and robot kindly afterwards after that can
    you could would go try to just carefully gently slowly quickly immediately
    """
)

DETERMINERS = _words(
    """
    the a an some both its their your my our his her one other another all each every two three any
    """
)
PRONOUNS = _words("it them this that these those one")
# Words that describe a direction or region rather than an object.
DIRECTION_WORDS = _words(
    """
    left right front back side sides top bottom center centre middle up down forward forwards backward
    backwards upright upside clockwise counterclockwise anticlockwise counter away aside half edge
    corner far near rear degrees degree ninety 90 180 slightly bit little more further open closed shut
    flat over around out halfway all way horizontally vertically straight upwards downwards upward
    downward sideways leftward leftwards rightward rightwards inward inwards outward outwards somewhat
    gently slowly carefully quickly again please
    """
)
# A reduced relative clause inside an object ends the detector phrase: "the pink block lying in the drawer".
RELATIVE_MARKERS = _words(
    """
    lying sitting standing resting located placed positioned kept found that which who currently already
    """
)
# An indirect object after "hand"/"give"/"bring": "hand me the apple".
INDIRECT_OBJECTS = _words("me us him her")

# Prepositions, longest first. Class: source (never a destination), tool, relation (a reference object
# the destination is relative to), place (a receptacle or surface).
PREPOSITIONS: list[tuple[tuple[str, ...], str]] = sorted(
    [
        (tuple(p.split()), cls)
        for cls, ps in {
            "source": ["from", "off", "off of", "out of", "away from"],
            "tool": ["with", "using"],
            "relation": [
                "to the left of",
                "to the right of",
                "to the front of",
                "to the back of",
                "to the side of",
                "to the left side of",
                "to the right side of",
                "on the left of",
                "on the right of",
                "on the left side of",
                "on the right side of",
                "at the left of",
                "at the right of",
                "left of",
                "right of",
                "in front of",
                "in back of",
                "behind",
                "next to",
                "close to",
                "beside",
                "besides",
                "near",
                "nearby",
                "by",
                "between",
                "in between",
                "under",
                "underneath",
                "below",
                "beneath",
                "above",
                "over",
                "against",
                "along",
                "around",
                "across",
                "alongside",
                "toward",
                "towards",
                "in the direction of",
            ],
            "place": [
                "in",
                "into",
                "inside",
                "inside of",
                "on",
                "onto",
                "on to",
                "upon",
                "on top of",
                "at the top of",
                "on the top of",
                "atop",
                "to",
                "at",
                "within",
                "through",
                "in to",
            ],
        }.items()
        for p in ps
    ],
    key=lambda pc: -len(pc[0]),
)
MOTION_PREPS = {("into",), ("onto",), ("on", "to"), ("in", "to"), ("to",), ("toward",), ("towards",)}
CLAUSE_STOPS = {"so", "until", "without", "while", "before", "when", "because", "if", "unless", "as"}
TOKEN_RE = re.compile(r"[a-z0-9]+(?:['\-][a-z0-9]+)*|[,;.:!?]")


def match_prep(tokens: list[str], i: int) -> tuple[tuple[str, ...], str] | None:
    """The longest preposition starting at `tokens[i]` and its class, or None."""
    for words, cls in PREPOSITIONS:
        if tuple(tokens[i : i + len(words)]) == words:
            return words, cls
    return None


# --- phrase normalisation ----------------------------------------------------------------------------


def clean_phrase(words: list[str] | str) -> str:
    """A detector phrase: lowercase, no leading determiners, no trailing direction words."""
    ws = words.split() if isinstance(words, str) else list(words)
    ws = [w for w in ws if w not in {",", ";", ".", ":", "!", "?"}]
    while ws and ws[0] in DETERMINERS:
        ws = ws[1:]
    # "the door all the way": trailing adverbials, possibly with determiners inside them.
    while len(ws) > 1 and (ws[-1] in DIRECTION_WORDS or ws[-1] in DETERMINERS):
        ws = ws[:-1]
    return " ".join(ws)


def is_direction(words: list[str]) -> bool:
    """Do the words name a direction or region ("to the left", "all the way") rather than an object?"""
    content = [w for w in words if w not in DETERMINERS and w not in {"of", "the", "side"}]
    return not content or all(w in DIRECTION_WORDS for w in content)


def singular(word: str) -> str:
    """English plural -> singular for object nouns ("knives" -> "knife"); other words unchanged."""
    irregular = {"knives": "knife", "leaves": "leaf", "loaves": "loaf", "mice": "mouse", "feet": "foot"}
    if word in irregular:
        return irregular[word]
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if re.search(r"(ch|sh|ss|x|z)es$", word) or word.endswith("oes"):
        return word[:-2]
    if word.endswith("s") and not word.endswith("ss") and len(word) > 2:
        return word[:-1]
    return word
