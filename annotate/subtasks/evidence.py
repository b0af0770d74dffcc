"""Evidence for the frame assignment, read from an episode's state and action.

- **Grasp cycles that held something.** A closed run of the gripper (from the command in the action, else
  from the state) is a grasp only if the fingers stopped part way: a hand that closes fully on nothing is a
  miss. The finger width comes from the state: LIBERO's two mirrored finger joints (dims 6, 7 of its 8-D
  state) are summed; otherwise the gripper dimension (named "grip*", else the last) is the width. Where the
  fully-closed width is known (mirrored finger joints: 0) a run that reaches it is a miss; otherwise a run
  is a miss only when it closes clearly further than another run that stopped on an object (a single
  channel whose every closure reads the same gives no way to tell, so all count, as before).
- **Closures on nothing** are their own events ("miss"): a retry of the grasp that follows, or a press
  made with the fingers closed (the alignment decides, by the subtasks' kinds). A grasp that closes where
  the grasp before it released is a **regrasp** of the same object (it slipped, or was set down and taken
  again), which stays in that object's subtask.
- **Interactions with the hand open** (a push, a turn, a press): the hand comes down to the object and works
  slowly, then leaves. `transit` is high while the hand travels (high and fast) and low while it works;
  between two grasps, a low stretch that is not the approach to the next grasp or the lift after the last
  release is a contact. Height is the end-effector z when the state has one (LIBERO: dim 2, or a dim named
  "z"); otherwise only the speed over the non-gripper dimensions (each scaled to its range) is used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Event:
    """An interaction: frames [start, end) (end: first frame after it)."""

    kind: str  # "grasp" (a cycle that held something), "miss" (a closure on nothing) or "contact"
    start: int
    end: int
    misses: int = 0  # missed closures before a grasp that belong to it (retries)
    # A grasp's own frames (first close .. release) before its approach and lift were added: subtasks that
    # found no event of their own share the travel from here.
    core: tuple[int, int] | None = None
    # A grasp that closes where the grasp before it released (within `REGRASP_RADIUS`): the same object
    # picked up again after a slip or a drop, not the next subtask's.
    regrasp: bool = False


REGRASP_RADIUS = 0.05  # metres, in the hand's xy: where a dropped object lies after it slipped


def hand_xy(state: np.ndarray | None, names: Sequence[str] | None = None) -> np.ndarray | None:
    """`(T, 2)` hand position in the horizontal plane (metres) when the state says where the hand is in
    Cartesian terms (dims named x/y/z, or LIBERO's layout); None otherwise (joint space: no distances)."""
    if state is None or np.ndim(state) != 2 or state.shape[0] < 2:
        return None
    s = np.asarray(state, dtype=np.float64)
    dims, z = _position_dims(s, names, set())
    if z is None:
        return None
    xy = [i for i in dims if i != z][:2]
    if len(xy) < 2:
        return None
    return np.stack([_fill_nan(s[:, i]) for i in xy], axis=1)


def _fill_nan(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64).copy()
    if x.size == 0 or not np.isnan(x).any():
        return x
    good = ~np.isnan(x)
    if not good.any():
        return np.zeros_like(x)
    idx = np.arange(x.size)
    return np.interp(idx, idx[good], x[good])


def _smooth(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or x.size < 3:
        return x
    w = min(w, x.size)
    k = np.ones(w) / w
    pad = np.pad(x, (w // 2, w - 1 - w // 2), mode="edge")
    return np.convolve(pad, k, mode="valid")


def mirrored_fingers(state: np.ndarray | None) -> tuple[int, int] | None:
    """The two finger-joint dims of a LIBERO-layout state (8-D: pos 3, axis-angle 3, fingers 2), when the
    last two dims move as a pair: equal magnitudes (LIBERO: +w/2 and -w/2; either sign), each keeping its
    sign (up to a hair past zero); else None."""
    if state is None or np.ndim(state) != 2 or state.shape[1] < 2 or state.shape[0] < 2:
        return None
    a, b = _fill_nan(state[:, -2]), _fill_nan(state[:, -1])
    if np.ptp(a) <= 1e-9 and np.ptp(b) <= 1e-9:
        return None
    top = max(float(np.abs(a).max()), float(np.abs(b).max()))
    tol = max(1e-3 * max(1.0, top), 0.05 * top)  # a closed finger may read a little past zero
    if not all((x >= -tol).all() or (x <= tol).all() for x in (a, b)):
        return None
    # Equal magnitudes up to a tenth of the opening: a real hand closed on nothing reads a few mm on one
    # finger and about zero (or just past it) on the other (LIBERO's Panda: 0.0036 and +0.0009).
    scale = float(np.maximum(np.abs(a), np.abs(b)).max())
    if (np.abs(np.abs(a) - np.abs(b)) <= 0.1 * scale + 1e-4).mean() < 0.9:
        return None
    d = state.shape[1]
    return d - 2, d - 1


def finger_width(
    state: np.ndarray | None, gripper_index: int | None
) -> tuple[np.ndarray, float | None] | None:
    """(width `(T,)`, its fully-closed value or None when unknown), or None without a usable state."""
    if state is None:
        return None
    s = np.asarray(state, dtype=np.float64)
    if s.ndim == 1:
        return _fill_nan(s), None
    if s.ndim != 2 or s.shape[1] == 0:
        return None
    last_two = (-1, -2, s.shape[1] - 1, s.shape[1] - 2)  # either finger named as the gripper (LIBERO's names)
    pair = mirrored_fingers(s) if gripper_index is None or gripper_index in last_two else None
    if pair is not None:
        return np.abs(_fill_nan(s[:, pair[0]])) + np.abs(_fill_nan(s[:, pair[1]])), 0.0
    return _fill_nan(s[:, -1 if gripper_index is None else gripper_index]), None


def held_runs(
    closed_runs: Sequence[tuple[int, int]],
    width: np.ndarray | None,
    full_closed: float | None,
    miss_depth: float = 0.9,
) -> list[bool]:
    """Per closed run [close, open): did it hold something (True) or close on nothing (False)?"""
    if width is None or not closed_runs:
        return [True] * len(closed_runs)
    w = width
    closed = np.zeros(w.size, bool)
    for c, o in closed_runs:
        closed[c:o] = True
    open_frames = w[~closed]
    if open_frames.size == 0:
        return [True] * len(closed_runs)
    open_level = float(np.median(open_frames))
    levels = []
    for c, o in closed_runs:
        seg = w[c + (o - c) // 2 : o] if o - c >= 2 else w[c:o]
        levels.append(float(np.median(seg)) if seg.size else open_level)
    dev = [abs(open_level - lv) for lv in levels]
    deepest = max(dev)
    if deepest <= 1e-9 or max(dev) - min(dev) <= 0.1 * deepest:
        return [True] * len(closed_runs)  # every closure reads the same: no way to tell a miss
    if full_closed is None and all(lv * open_level >= 0 and abs(lv) <= abs(open_level) for lv in levels):
        full_closed = 0.0  # a width that closes towards 0: fully closed is 0
    if full_closed is not None:
        travel = abs(open_level - full_closed)
        if travel <= 1e-9:
            return [True] * len(closed_runs)
        return [abs(open_level - lv) / travel < miss_depth for lv in levels]
    # Unknown fully-closed value: a run is a miss only when it closes clearly further than a run that
    # stopped on something.
    depth = [d / deepest for d in dev]
    if min(depth) > 0.6:
        return [True] * len(closed_runs)
    return [d < 0.95 for d in depth]


def _position_dims(
    state: np.ndarray, names: Sequence[str] | None, exclude: set[int]
) -> tuple[list[int], int | None]:
    """(dims that describe where the hand is, the height dim or None)."""
    d = state.shape[1]
    lowered = [str(n).lower() for n in (names or ())]
    if len(lowered) == d:
        xyz = [
            i
            for i, n in enumerate(lowered)
            if n in {"x", "y", "z"} or n.endswith(("_x", "_y", "_z", ".x", ".y", ".z"))
        ]
        if len(xyz) >= 2:
            z = next((i for i in xyz if lowered[i].endswith("z")), None)
            return xyz, z
    if d == 8 and (mirrored_fingers(state) is not None or not lowered):
        return [0, 1, 2], 2  # LIBERO's layout: end-effector position first
    return [i for i in range(d) if i not in exclude], None


def transit_signal(
    state: np.ndarray | None, names: Sequence[str] | None = None, exclude: Sequence[int] = ()
) -> tuple[np.ndarray, np.ndarray] | None:
    """(transit, moving): `(T,)` in [0, 1], high while the hand travels and low while it works on
    something, and `(T,) bool`, the hand in motion; None without a state to read."""
    if state is None or np.ndim(state) != 2 or state.shape[0] < 5:
        return None
    s = np.asarray(state, dtype=np.float64)
    ex = {i % s.shape[1] for i in exclude}
    dims, z = _position_dims(s, names, ex)
    if not dims:
        return None
    p = np.stack([_fill_nan(s[:, i]) for i in dims], axis=1)
    t = p.shape[0]
    w = max(3, t // 60)
    if z is None:
        # Joint space or unknown layout: each dim on its own range.
        rng = np.ptp(p, axis=0)
        rng[rng <= 1e-9] = 1.0
        p = p / rng
    v = np.linalg.norm(np.diff(p, axis=0), axis=1)
    v = _smooth(np.concatenate([v[:1], v]), w)
    hi = float(np.percentile(v, 90))
    if hi <= 1e-12:
        return None  # the hand never moves: no motion evidence
    speed = np.clip(v / hi, 0.0, 1.0)
    moving = speed > 0.1
    if z is None:
        return speed, moving
    h = _smooth(p[:, dims.index(z)], w)
    lo5, hi95 = np.percentile(h, [5, 95])
    if hi95 - lo5 <= 1e-9:
        return speed, moving
    height = np.clip((h - lo5) / (hi95 - lo5), 0.0, 1.0)
    return 0.75 * height + 0.25 * speed, moving


def contact_events(
    transit: np.ndarray,
    free: tuple[int, int],
    *,
    grasp_before: bool,
    grasp_after: bool,
    min_frames: int = 3,
    prominence: float = 0.2,
    moving: np.ndarray | None = None,
) -> tuple[list[Event], int, int]:
    """(contacts, lift end, approach start) inside the hand-open stretch `free` = [a, b). Contacts: low
    stretches of `transit` that are neither the lift after a grasp before it nor the approach to a grasp
    after it; lift end / approach start: where those two end and begin (a / b when there is none)."""
    a, b = free
    if b - a < 2 * min_frames + 1:
        return [], a, b
    x = transit[a:b]
    lo, hi = float(x.min()), float(x.max())
    if hi - lo < prominence:
        return [], a, b
    thr = lo + 0.5 * (hi - lo)
    low = x < thr
    runs = []
    t = 0
    while t < low.size:
        if low[t]:
            u = t
            while u < low.size and low[u]:
                u += 1
            runs.append((t, u))
            t = u
        else:
            t += 1
    out = []
    lift_end, approach_start = a, b
    for s, e in runs:
        if s == 0 and grasp_before or e == low.size and grasp_after:
            # the lift after a release, the approach to a grasp
            if s == 0 and grasp_before:
                lift_end = a + e
            if e == low.size and grasp_after:
                approach_start = a + s
            continue
        if e - s < min_frames or x[s:e].min() > lo + 0.25 * (hi - lo):
            continue  # too short, or a dip on the way (a pause between two moves), not a visit
        if moving is not None and not moving[a + s : a + e].any():
            continue  # the hand at rest (start or end of the episode) is no interaction
        out.append(Event("contact", a + s, a + e))
    return out, lift_end, approach_start
