"""Temporal assignment: which subtask each frame of an episode belongs to.

Gripper events first: a close followed by an open is one grasp cycle (a pick-and-place); with as many
cycles that held something as subtasks (and no contact subtask), subtask k covers cycle k and the boundary
lies `boundary` (0.5: half way) between the release of one and the grasp of the next, as before subtasks
had kinds. Otherwise the episode's evidence (`evidence.py`: real grasp cycles, misses, hand-open contacts
from the motion) is aligned to the subtasks' kinds (`align.py`), or the spans a VLM gave are used. The
proportional split remains for an episode with no usable signal, its reason recorded. Spans a dataset
already carries (CALVIN windows, LeRobot 0.6 subtask rows) take precedence. Every assignment names the
evidence that set each boundary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from sam3d.annotate.subtasks.align import align_events, place_boundaries, vlm_spans_off_grasps
from sam3d.annotate.subtasks.evidence import (
    REGRASP_RADIUS,
    Event,
    contact_events,
    finger_width,
    hand_xy,
    held_runs,
    mirrored_fingers,
    transit_signal,
)
from sam3d.schemas.records import Subtask, SubtaskSpec

Method = Literal["gripper_events", "aligned", "vlm", "dataset_spans", "proportional", "single"]
Evidence = Literal["grasp", "release", "contact", "pause", "vlm", "dataset", "proportional"]


@dataclass(frozen=True)
class AssignmentConfig:
    """How frames are assigned to subtasks."""

    gripper: Literal["auto", "action", "state", "none"] = "auto"  # auto: action, else state, whichever fits
    gripper_index: int | None = (
        None  # the gripper's dimension in state/action; None: named "grip*", else last
    )
    polarity: Literal["auto", "closed_high", "closed_low"] = "auto"  # auto: the episode starts open
    min_hold: int = 2  # frames a gripper state must last to count (debounces chatter)
    boundary: float = 0.5  # where, between a release and the next grasp, the next subtask begins (0..1)

    def __post_init__(self) -> None:
        if not 0.0 <= self.boundary <= 1.0:
            raise ValueError(f"boundary must be within [0, 1], got {self.boundary}")
        if self.min_hold < 1:
            raise ValueError(f"min_hold must be >= 1, got {self.min_hold}")


@dataclass(frozen=True)
class GripperEvents:
    closes: tuple[int, ...]  # first frame of each closed run
    opens: tuple[int, ...]  # first frame open again after each closed run

    def cycles(self, length: int) -> list[tuple[int, int]]:
        """(close frame, open frame) per grasp; a grasp still closed at the end opens at `length`."""
        out = []
        for c in self.closes:
            o = next((o for o in self.opens if o > c), length)
            out.append((c, o))
        return out


@dataclass(frozen=True)
class Assignment:
    spans: tuple[tuple[int, int], ...]  # inclusive (start_frame, end_frame) per subtask, tiling the episode
    method: Method
    note: str | None = None
    evidence: tuple[str, ...] = ()  # per boundary (len(spans) - 1 entries): which evidence set it


def gripper_closed(signal: np.ndarray, polarity: str = "auto", min_hold: int = 2) -> np.ndarray:
    """Per-frame closed flag `(T,) bool` from a gripper channel `(T,)`: a width/position (state) or a
    command (action), either polarity. Hysteresis against noise; runs shorter than `min_hold` are absorbed."""
    x = np.asarray(signal, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return np.zeros(0, bool)
    if np.isnan(x).all():
        return np.zeros(x.size, bool)
    # Hold the last valid value over NaNs (a dropped sample is no gripper event).
    idx = np.where(np.isnan(x), 0, np.arange(x.size))
    np.maximum.accumulate(idx, out=idx)
    x = x[idx]
    if np.isnan(x[0]):
        x[: np.argmax(~np.isnan(x))] = x[~np.isnan(x)][0]
    lo, hi = float(x.min()), float(x.max())
    if hi - lo <= 1e-9 * max(1.0, abs(hi)):
        return np.zeros(x.size, bool)
    if polarity == "auto":
        # Episodes start with the gripper open: the level of the first frames is "open", and closing moves
        # the signal away from it (up or down, whichever way it goes further).
        open_level = float(np.median(x[: min(5, x.size)]))
        closed_high = (hi - open_level) >= (open_level - lo)
    elif polarity in ("closed_high", "closed_low"):
        closed_high = polarity == "closed_high"
        open_level = float(np.percentile(x, 5 if closed_high else 95))
    else:
        raise ValueError(f"polarity must be auto, closed_high or closed_low, got {polarity!r}")
    # y: 0 at the open level, 1 at the most closed sample; measured from the open level, so sensor noise
    # around it stays near 0 instead of being stretched by the noisiest extreme.
    dev = (x - open_level) if closed_high else (open_level - x)
    span = float(dev.max())
    if span <= 1e-9 * max(1.0, abs(hi)):
        return np.zeros(x.size, bool)
    y = dev / span
    # Thresholds sit nearer "open" than the midpoint: a hand closed on an object stops part way.
    enter, leave = 0.25, 0.15
    closed = np.zeros(x.size, bool)
    state = bool(y[0] > enter)
    for t, v in enumerate(y):
        if not state and v > enter:
            state = True
        elif state and v < leave:
            state = False
        closed[t] = state
    return _absorb_short_runs(closed, min_hold)


def _absorb_short_runs(flags: np.ndarray, min_hold: int) -> np.ndarray:
    if min_hold <= 1 or flags.size == 0:
        return flags
    flags = flags.copy()
    while True:
        change = np.flatnonzero(np.diff(flags.astype(np.int8))) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [flags.size]])
        short = [
            (s, e) for s, e in zip(starts, ends, strict=True) if e - s < min_hold and s > 0 and e < flags.size
        ]
        if not short:
            return flags
        s, e = short[0]
        flags[s:e] = flags[s - 1]


def detect_gripper_events(signal: np.ndarray, polarity: str = "auto", min_hold: int = 2) -> GripperEvents:
    """Close and open frames of a gripper channel (see `gripper_closed`)."""
    closed = gripper_closed(signal, polarity, min_hold)
    if closed.size == 0:
        return GripperEvents((), ())
    d = np.diff(closed.astype(np.int8))
    closes = [0] if closed[0] else []
    closes += (np.flatnonzero(d == 1) + 1).tolist()
    opens = (np.flatnonzero(d == -1) + 1).tolist()
    return GripperEvents(tuple(int(c) for c in closes), tuple(int(o) for o in opens))


def proportional_spans(n: int, length: int) -> list[tuple[int, int]]:
    """`n` contiguous spans of (nearly) equal length tiling `length` frames."""
    if n < 1 or length < n:
        raise ValueError(f"cannot split {length} frames into {n} non-empty subtasks")
    bounds = np.linspace(0, length, n + 1).round().astype(int)
    return [(int(bounds[i]), int(bounds[i + 1]) - 1) for i in range(n)]


def spans_from_cycles(
    cycles: Sequence[tuple[int, int]], length: int, boundary: float = 0.5
) -> list[tuple[int, int]]:
    """One span per grasp cycle; subtask k+1 starts `boundary` of the way from release k to grasp k+1."""
    starts = [0]
    for (_, release), (grasp, _) in zip(cycles[:-1], cycles[1:], strict=True):
        starts.append(int(np.floor(release + boundary * (grasp - release) + 0.5)))
    ends = [s - 1 for s in starts[1:]] + [length - 1]
    return list(zip(starts, ends, strict=True))


def tile_spans(spans: Sequence[tuple[int, int]], length: int) -> list[tuple[int, int]]:
    """Dataset spans (maybe with gaps or overlaps) -> contiguous spans tiling the episode: each starts
    where the dataset says, frames before the first go to the first, a gap goes to the span before it."""
    starts = sorted({min(max(0, int(s)), length - 1) for s, _ in spans})
    if not starts:
        raise ValueError("no spans")
    starts[0] = 0
    ends = [s - 1 for s in starts[1:]] + [length - 1]
    return list(zip(starts, ends, strict=True))


def gripper_channel(arr: np.ndarray | None, index: int | None = None) -> np.ndarray | None:
    """The gripper channel `(T,)` of a `(T,)` channel or a `(T, D)` state/action (dimension `index`, None:
    the last); None when there is no array or it has no dimension to take."""
    if arr is None:
        return None
    a = np.asarray(arr)
    if a.ndim == 1:
        return a
    if a.ndim != 2 or a.shape[1] == 0:
        return None
    return a[:, -1 if index is None else index]


def assign_frames(
    n_subtasks: int,
    length: int,
    *,
    state: np.ndarray | None = None,
    action: np.ndarray | None = None,
    dataset_spans: Sequence[tuple[int, int]] | None = None,
    config: AssignmentConfig = AssignmentConfig(),
    kinds: Sequence[str | None] | None = None,
    vlm_spans: Sequence[tuple[int, int] | None] | None = None,
    state_full: np.ndarray | None = None,
    state_names: Sequence[str] | None = None,
) -> Assignment:
    """Assign the frames of a `length`-frame episode to `n_subtasks` ordered subtasks.

    `state` / `action`: `(T,)` gripper channels, or `(T, S)` / `(T, A)` arrays whose gripper is dimension
    `config.gripper_index` (default: the last). `state_full` / `state_names`: the whole state (finger
    width, hand motion). `kinds`: per subtask "grasp", "contact" or None. `dataset_spans`: inclusive
    (start, end) frames per subtask from the dataset, used when there is one per subtask. `vlm_spans`: per
    subtask the inclusive span a vision-language model gave (None where it gave none).

    Order: dataset spans; one real grasp cycle per subtask and no contact subtask (gripper_events, as
    before kinds existed); VLM spans for every subtask (kept off held frames); the alignment of grasp
    cycles and contacts to the subtasks' kinds (aligned); else a proportional split, its reason recorded.
    """
    if n_subtasks < 1:
        raise ValueError("no subtasks to assign")
    if length < n_subtasks:
        raise ValueError(f"{length} frames cannot hold {n_subtasks} subtasks")
    kinds = list(kinds) if kinds is not None else [None] * n_subtasks
    if len(kinds) != n_subtasks:
        raise ValueError(f"{len(kinds)} kinds for {n_subtasks} subtasks")
    notes: list[str] = []
    if dataset_spans:
        tiled = tile_spans(dataset_spans, length)
        if len(tiled) == n_subtasks:
            return Assignment(tuple(tiled), "dataset_spans", evidence=("dataset",) * (n_subtasks - 1))
        notes.append(f"the dataset's {len(tiled)} span(s) do not match the {n_subtasks} subtasks")
    if n_subtasks == 1:
        return Assignment(((0, length - 1),), "single", "; ".join(notes) or None)

    full = state_full if state_full is not None else (state if np.ndim(state) == 2 else None)
    full = None if full is None or np.shape(full)[0] != length else np.asarray(full)
    grip_idx = config.gripper_index
    if grip_idx is None and full is not None and state_names is not None:
        grip_idx = next((i for i, nm in enumerate(state_names) if "grip" in str(nm).lower()), None)
    width = finger_width(full, grip_idx) if full is not None else None
    if width is None and state is not None and np.ndim(state) == 1 and np.shape(state)[0] == length:
        width = (np.asarray(state, np.float64), None)

    sources = {"auto": ("action", "state"), "action": ("action",), "state": ("state",), "none": ()}[
        config.gripper
    ]
    tried: list[str] = []
    chosen: tuple[list[tuple[int, int]], list[bool]] | None = None
    for name in sources:
        raw = action if name == "action" else state
        if raw is None and name == "state" and full is not None:
            raw = full
        sig = gripper_channel(raw, config.gripper_index if raw is not full else grip_idx)
        if sig is None:
            tried.append(f"no {name}")
            continue
        if sig.shape[0] != length:
            tried.append(f"{name} has {sig.shape[0]} frames, episode {length}")
            continue
        cycles = detect_gripper_events(sig, config.polarity, config.min_hold).cycles(length)
        held = held_runs(cycles, None if width is None else width[0], None if width is None else width[1])
        real = [c for c, h in zip(cycles, held, strict=True) if h]
        if len(real) == n_subtasks and len(real) == len(cycles) and "contact" not in kinds:
            spans = spans_from_cycles(real, length, config.boundary)
            note = "; ".join(notes) or None
            return Assignment(tuple(spans), "gripper_events", note, ("grasp",) * (n_subtasks - 1))
        where = (
            name
            if np.ndim(raw) == 1
            else f"{name}[{-1 if config.gripper_index is None else config.gripper_index}]"
        )
        missed = len(cycles) - len(real)
        tried.append(
            f"{len(real)} grasp cycle(s) in the {where} gripper channel"
            + (f" (and {missed} closure(s) on nothing)" if missed else "")
        )
        if chosen is None and cycles:
            chosen = (cycles, held)

    held_cycles = [c for c, h in zip(*chosen, strict=True) if h] if chosen else []
    if vlm_spans is not None:
        given = [s for s in vlm_spans if s is not None]
        if len(vlm_spans) == n_subtasks and len(given) == n_subtasks:
            spans, evidence = vlm_spans_off_grasps(list(given), length, held_cycles)
            return Assignment(spans, "vlm", "; ".join(notes) or None, evidence)
        notes.append(f"VLM spans for {len(given)} of {n_subtasks} subtasks: not used")

    events = _events(chosen, length, full, state_names, grip_idx, config)
    if events:
        groups, _ = align_events(kinds, events)
        placed = place_boundaries(groups, length, config.boundary)
        return Assignment(placed.spans, "aligned", "; ".join(notes) or None, placed.evidence)
    reason = ", ".join(tried) if tried else "gripper events disabled"
    if full is None:
        reason += ", no state to read motion from"
    else:
        reason += ", no contact in the motion"
    notes.append(f"proportional split: {reason} for {n_subtasks} subtasks")
    return Assignment(
        tuple(proportional_spans(n_subtasks, length)),
        "proportional",
        "; ".join(notes),
        ("proportional",) * (n_subtasks - 1),
    )


def _events(
    chosen: tuple[list[tuple[int, int]], list[bool]] | None,
    length: int,
    full: np.ndarray | None,
    names: Sequence[str] | None,
    grip_idx: int | None,
    config: AssignmentConfig,
) -> list[Event]:
    """Grasp cycles (regrasps marked), closures on nothing ("miss": a retry, or a press with the fingers
    closed; the alignment decides) and the hand-open contacts between them."""
    events: list[Event] = []
    if chosen is not None:
        xy = hand_xy(full, names)
        last_release: int | None = None
        for (c, o), h in zip(*chosen, strict=True):
            if not h:
                events.append(Event("miss", c, o, core=(c, o)))
                continue
            again = (
                last_release is not None
                and xy is not None
                and float(np.linalg.norm(xy[c] - xy[min(last_release, length - 1)])) < REGRASP_RADIUS
            )
            events.append(Event("grasp", c, o, core=(c, o), regrasp=again))
            last_release = o
    exclude: list[int] = []
    if full is not None and full.ndim == 2:
        pair = mirrored_fingers(full)
        exclude = list(pair) if pair else [full.shape[1] - 1 if grip_idx is None else grip_idx]
    motion = transit_signal(full, names, exclude) if full is not None else None
    if motion is None:
        return events
    transit, moving = motion
    bounds = [(0, False)] + [(e.start, True) for e in events] + [(length, False)]
    ends = [(0, False)] + [(e.end, True) for e in events]
    contacts: list[list[Event]] = []
    grown = list(events)  # each grasp with its approach and the lift after it
    for i in range(len(events) + 1):
        a, before = ends[i]
        b, after = bounds[i + 1]
        found, lift_end, approach_start = contact_events(
            transit, (a, b), grasp_before=before, grasp_after=after, moving=moving
        )
        lo = found[0].start if found else b
        hi = found[-1].end if found else a
        if before and lift_end < lo:
            g = grown[i - 1]
            grown[i - 1] = replace(g, end=max(g.end, lift_end))
        if after and approach_start > hi:
            g = grown[i]
            grown[i] = replace(g, start=min(g.start, approach_start))
        contacts.append(found)
    out: list[Event] = list(contacts[0])
    for g, found in zip(grown, contacts[1:], strict=True):
        out.append(g)
        out.extend(found)
    return out


def to_subtasks(specs: Sequence[SubtaskSpec], assignment: Assignment) -> list[Subtask]:
    """Attach the assigned frame spans to the specs (same order)."""
    if len(specs) != len(assignment.spans):
        raise ValueError(f"{len(specs)} subtasks but {len(assignment.spans)} spans")
    return [
        Subtask(**s.model_dump(), start_frame=a, end_frame=b)
        for s, (a, b) in zip(specs, assignment.spans, strict=True)
    ]


def frame_subtask_index(spans: Sequence[tuple[int, int]], length: int) -> np.ndarray:
    """`(T,) int32`: the subtask index of every frame."""
    out = np.full(length, -1, np.int32)
    for k, (a, b) in enumerate(spans):
        out[a : b + 1] = k
    if (out < 0).any():
        raise ValueError(f"spans {list(spans)} do not cover frames 0..{length - 1}")
    return out
