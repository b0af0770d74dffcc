"""A subtask's kind: does the hand hold the object (grasp) or act on it without holding it (contact)?

The kind tells the frame assignment which evidence a subtask owns: a grasp subtask owns a grasp cycle (the
fingers closed on something, then opened); a contact subtask owns motion with the hand open (a push, a
turn, a press) and lies between grasps. The leading verb decides, with two refinements:

- a tool phrase ("wipe the table with the towel", "push the plate with the spatula") means the tool is
  held: grasp;
- "open" (and "pull", "drag") can be either: a jar or a bottle is held to open it, a drawer or a door may
  be pulled by its handle or pushed open. Such a subtask is None unless its object makes it clear, and the
  assignment lets the evidence decide.

Text the rules cannot read (another language, no known verb) is None as well.
"""

from __future__ import annotations

import re
from typing import Literal

from sam3d.annotate.subtasks.phrases import FILLERS

Kind = Literal["grasp", "contact"]


def _words(text: str) -> frozenset[str]:
    return frozenset(text.split())


_GRASP = _words("""
    pick grab grasp take lift hold raise get fetch remove unstack retrieve collect seize put place move
    stack set drop insert hang transfer bring lay throw toss carry return position relocate deposit load
    hand give store fit dump empty fill pour plug unplug arrange rearrange sort replace swap shake squeeze
    fold unfold twist unscrew screw stir scoop use rest stand
    """)
_CONTACT = _words("""
    push close shut turn switch press toggle rotate flip knock tip slide nudge poke roll tap hit touch
    point wave wipe clean sweep scrub dust brush erase tilt spin lean activate start stop lock unlock
    """)
_EITHER = _words("open pull drag")
# Phrasal verbs whose particle changes the kind.
_PHRASAL: dict[tuple[str, str], Kind | None] = {
    ("pull", "out"): "grasp",  # "pull out the tray"
    ("take", "out"): "grasp",
    ("push", "open"): "contact",
    ("push", "close"): "contact",
    ("push", "shut"): "contact",
    ("pull", "open"): None,
}
# Objects that are held to open them.
_HELD_TO_OPEN = _words("jar bottle lid cap can tube packet bag pouch container box carton jug")
_HANDS = _words("hand hands gripper fingers finger arm robot")
_SKIP = FILLERS | _words("please then first next finally now also")
_WORD = re.compile(r"[a-z]+")


def subtask_kind(text: str, target: str | None = None) -> Kind | None:
    """The kind of a subtask from its text (and target): "grasp", "contact", or None (either / unknown)."""
    words = _WORD.findall(str(text).lower())
    i = 0
    while i < len(words) and words[i] in _SKIP and words[i] not in _GRASP | _CONTACT | _EITHER:
        i += 1
    if i >= len(words):
        return None
    verb = words[i]
    nxt = words[i + 1] if i + 1 < len(words) else ""
    if (verb, nxt) in _PHRASAL:
        return _PHRASAL[(verb, nxt)]
    if verb in _CONTACT or verb in _EITHER:
        tool = _tool(words[i + 1 :])
        if tool:
            return "grasp"
    if verb in _GRASP:
        return "grasp"
    if verb in _CONTACT:
        return "contact"
    if verb in _EITHER:
        objects = set(words[i + 1 :]) | set(_WORD.findall(str(target or "").lower()))
        if verb == "open" and objects & _HELD_TO_OPEN:
            return "grasp"
        return None
    return None


def _tool(rest: list[str]) -> bool:
    """Does the clause hold a tool: "... with the towel" (not "with the hand", "with the gripper open")?"""
    for k, w in enumerate(rest):
        if w == "with":
            after = [x for x in rest[k + 1 : k + 4] if x not in {"the", "a", "an", "its", "your", "my"}]
            return bool(after) and after[0] not in _HANDS and after[0] not in {"open", "closed"}
    return False
