"""Align an episode's interactions (grasp cycles, contacts) to its ordered subtasks, and place boundaries.

Every event goes to one subtask, in order (a monotone assignment, found by dynamic programming over
(event, subtask)); a subtask may take several events (a regrasp, a push in two strokes) or none. The costs
say what a subtask's kind expects: a grasp subtask one grasp cycle, a contact subtask hand-open work and no
grasp, an unknown kind ("open the drawer") either. The boundary between two subtasks lies in the travel
between the last event of one and the first of the next, `boundary` of the way (0.5: half way, as between
a release and the next grasp), so frames while an object is held always belong to that object's subtask,
a contact between two grasps lies between the release and the next grasp, and so on. Subtasks that got no
event share the travel around them evenly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sam3d.annotate.subtasks.evidence import Event

# Cost of giving a subtask of a kind (grasp, contact, None) an event of a kind, or none. A "miss" (the
# hand closed on nothing) is free in a contact subtask (a press with the fingers closed) and in a grasp
# subtask only as the retry of a grasp after it in the same subtask.
_COST = {
    ("grasp", "grasp"): 0.0,
    ("grasp", "contact"): 1.0,  # a stray low stretch next to a grasp
    ("grasp", "miss"): 0.0,
    ("contact", "grasp"): 3.0,
    ("contact", "contact"): 0.0,
    ("contact", "miss"): 0.0,
    (None, "grasp"): 0.0,
    (None, "contact"): 0.2,
    (None, "miss"): 0.2,
}
_EMPTY = {"grasp": 4.0, "contact": 2.0, None: 2.0}
_EXTRA_GRASP = 2.0  # a second grasp cycle in one subtask that is no regrasp of the first
_EXTRA_REGRASP = 0.2  # the same object grasped again where it was let go (a slip, a drop)
_SPLIT_REGRASP = 1.0  # a regrasp opening a subtask: it belongs to the object grasped before it
_MISS_AFTER = 0.6  # a closure on nothing after a grasp subtask's last grasp: no grasp left to retry (above a
# contact subtask's second stroke, which is what a press after a release more likely is)
_MISS_ALONE = 3.0  # a grasp subtask whose only closures held nothing
_EXTRA_CONTACT = 0.3


def _group_cost(kind: str | None, events: Sequence[Event]) -> float:
    if not events:
        return _EMPTY[kind]
    cost = sum(_COST[(kind, e.kind)] for e in events)
    grasps = [e for e in events if e.kind == "grasp"]
    contacts = sum(e.kind == "contact" for e in events)
    cost += sum(_EXTRA_REGRASP if e.regrasp else _EXTRA_GRASP for e in grasps[1:])
    if events[0].kind == "grasp" and events[0].regrasp:
        cost += _SPLIT_REGRASP
    if kind == "grasp":
        last = max((i for i, e in enumerate(events) if e.kind == "grasp"), default=-1)
        if last < 0 and any(e.kind == "miss" for e in events):
            cost += _MISS_ALONE
        cost += _MISS_AFTER * sum(e.kind == "miss" for e in events[last + 1 :]) if last >= 0 else 0.0
    if kind == "contact" or (kind is None and not grasps):
        presses = contacts + sum(e.kind == "miss" for e in events)
        cost += _EXTRA_CONTACT * max(0, presses - 1)
    return cost


def align_events(kinds: Sequence[str | None], events: Sequence[Event]) -> tuple[list[list[Event]], float]:
    """Split `events` (in time order) into len(kinds) consecutive groups of least total cost."""
    n, m = len(kinds), len(events)
    inf = float("inf")
    dp = [[inf] * (m + 1) for _ in range(n + 1)]
    back = [[0] * (m + 1) for _ in range(n + 1)]
    dp[0][0] = 0.0
    for k in range(n):
        for i in range(m + 1):
            if dp[k][i] == inf:
                continue
            for j in range(i, m + 1):
                c = dp[k][i] + _group_cost(kinds[k], events[i:j])
                if c < dp[k + 1][j]:
                    dp[k + 1][j], back[k + 1][j] = c, i
    groups: list[list[Event]] = []
    j = m
    for k in range(n, 0, -1):
        i = back[k][j]
        groups.append(list(events[i:j]))
        j = i
    groups.reverse()
    return groups, dp[n][m]


@dataclass(frozen=True)
class Placed:
    spans: tuple[tuple[int, int], ...]
    evidence: tuple[str, ...]


def place_boundaries(groups: Sequence[Sequence[Event]], length: int, boundary: float = 0.5) -> Placed:
    """Spans tiling `length` frames from the aligned groups (at least one group holds an event)."""
    n = len(groups)
    starts: list[int | None] = [None] * n
    labels: list[str] = [""] * n  # labels[k]: the evidence of the boundary before subtask k
    cores = [(g[0].start, g[-1].end, g[0].kind, g[-1].kind) if g else None for g in groups]
    # Where a grasp's own frames begin and end (its approach and lift excluded), for the travel that
    # subtasks without an event of their own share.
    inner = [
        ((g[0].core or (g[0].start,))[0], (g[-1].core or (0, g[-1].end))[1]) if g else None for g in groups
    ]
    starts[0] = 0
    k = 0
    prev_end, prev_kind, prev_inner = None, None, None  # the end of the last core seen
    while k < n:
        if cores[k] is not None:
            s, e, first_kind, last_kind = cores[k]
            if k > 0 and starts[k] is None:
                starts[k] = _mix(prev_end, s, boundary)
                labels[k] = (
                    "grasp" if first_kind == "grasp" else "release" if prev_kind == "grasp" else "contact"
                )
            prev_end, prev_kind, prev_inner = e, last_kind, inner[k][1]
            k += 1
            continue
        # A run of subtasks with no event, k .. j-1, in the travel [lo, hi) between the core before it
        # and the core after it: that travel is shared evenly among them and the cores' own subtasks.
        j = k
        while j < n and cores[j] is None:
            j += 1
        lo = 0 if prev_inner is None else prev_inner
        hi = length if j == n else inner[j][0]
        before, after = prev_end is not None, j < n
        parts = (j - k) + before + after
        owners = list(range(k, j)) + ([j] if after else [])  # the subtasks whose start is a cut
        if not before:
            owners = owners[1:]  # subtask 0 starts at frame 0
        for i, owner in enumerate(owners):
            starts[owner] = lo + round((i + 1) * (hi - lo) / parts)
            if i == 0 and before:
                labels[owner] = "release" if prev_kind == "grasp" else "contact"
            elif owner == j:
                labels[owner] = "grasp" if cores[j][2] == "grasp" else "contact"
            else:
                labels[owner] = "proportional"
        k = j
    fixed = _monotone([int(s) for s in starts], length)
    ends = [s - 1 for s in fixed[1:]] + [length - 1]
    return Placed(tuple(zip(fixed, ends, strict=True)), tuple(labels[1:]))


def _mix(a: int, b: int, f: float) -> int:
    return int(a + f * (b - a) + 0.5) if b > a else int(b)


def _monotone(starts: list[int], length: int) -> list[int]:
    """Strictly increasing starts from 0, each subtask at least one frame, the last ending by `length`."""
    n = len(starts)
    out = list(starts)
    out[0] = 0
    for i in range(1, n):
        out[i] = min(max(out[i], out[i - 1] + 1), length - (n - i))
    return out


def vlm_spans_off_grasps(
    given: list[tuple[int, int]], length: int, held: Sequence[tuple[int, int]]
) -> tuple[tuple[tuple[int, int], ...], tuple[str, ...]]:
    """Tile the VLM's spans; a boundary inside a held grasp moves to the nearer end of that grasp."""
    starts = [min(max(0, int(a)), length - 1) for a, _ in given]
    starts = sorted(starts)
    starts[0] = 0
    evidence = []
    for k in range(1, len(starts)):
        b, label = starts[k], "vlm"
        for c, o in held:
            if c < b < o:
                b, label = (c, "grasp") if b - c <= o - b else (o, "release")
                break
        starts[k] = b
        evidence.append(label)
    fixed = [0]
    for k in range(1, len(starts)):
        fixed.append(min(max(starts[k], fixed[-1] + 1), length - (len(starts) - k)))
    ends = [s - 1 for s in fixed[1:]] + [length - 1]
    return tuple(zip(fixed, ends, strict=True)), tuple(evidence)
