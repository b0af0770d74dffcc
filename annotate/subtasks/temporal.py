"""Temporal assignment: which subtask each frame of an episode belongs to.

Default: gripper events. A close followed by an open is one grasp cycle (a pick-and-place); with as many
cycles as subtasks, subtask k covers cycle k, and the boundary between two subtasks lies between the
release of one and the grasp of the next (`boundary` = 0.5: half way). When the counts differ, or the
episode has no usable gripper channel, the frames are split proportionally and the reason recorded.
Spans a dataset already carries (CALVIN windows, LeRobot 0.6 subtask rows) take precedence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sam3d.schemas.records import Subtask, SubtaskSpec

Method = Literal["gripper_events", "proportional", "dataset_spans", "single"]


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
) -> Assignment:
    """Assign the frames of a `length`-frame episode to `n_subtasks` ordered subtasks.

    `state` / `action`: `(T,)` gripper channels, or `(T, S)` / `(T, A)` arrays whose gripper is dimension
    `config.gripper_index` (default: the last). `dataset_spans`:
    inclusive (start, end) frames per subtask from the dataset, used when there is one per subtask.
    """
    if n_subtasks < 1:
        raise ValueError("no subtasks to assign")
    if length < n_subtasks:
        raise ValueError(f"{length} frames cannot hold {n_subtasks} subtasks")
    notes: list[str] = []
    if dataset_spans:
        tiled = tile_spans(dataset_spans, length)
        if len(tiled) == n_subtasks:
            return Assignment(tuple(tiled), "dataset_spans")
        notes.append(f"the dataset's {len(tiled)} span(s) do not match the {n_subtasks} subtasks")
    if n_subtasks == 1:
        return Assignment(((0, length - 1),), "single", "; ".join(notes) or None)

    sources = {"auto": ("action", "state"), "action": ("action",), "state": ("state",), "none": ()}[
        config.gripper
    ]
    tried: list[str] = []
    for name in sources:
        raw = action if name == "action" else state
        sig = gripper_channel(raw, config.gripper_index)
        if sig is None:
            tried.append(f"no {name}")
            continue
        if sig.shape[0] != length:
            tried.append(f"{name} has {sig.shape[0]} frames, episode {length}")
            continue
        cycles = detect_gripper_events(sig, config.polarity, config.min_hold).cycles(length)
        if len(cycles) == n_subtasks:
            spans = spans_from_cycles(cycles, length, config.boundary)
            note = "; ".join(notes) or None
            return Assignment(tuple(spans), "gripper_events", note)
        where = (
            name
            if np.ndim(raw) == 1
            else f"{name}[{-1 if config.gripper_index is None else config.gripper_index}]"
        )
        tried.append(f"{len(cycles)} grasp cycle(s) in the {where} gripper channel")
    reason = ", ".join(tried) if tried else "gripper events disabled"
    notes.append(f"proportional split: {reason} for {n_subtasks} subtasks")
    return Assignment(tuple(proportional_spans(n_subtasks, length)), "proportional", "; ".join(notes))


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
