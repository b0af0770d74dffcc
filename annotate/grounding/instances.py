"""Detections, and which instance a subtask means when several match its phrase.

The rule ("both moka pots"): subtasks are visited in episode order; the k-th subtask whose target phrase
was already named by k earlier subtasks takes, among the detections that pass the thresholds, **the
highest-scoring instance not already placed**. An instance is *placed* when its box overlaps
(IoU >= `placed_iou`) the last box an earlier subtask with the same phrase left on that camera: that
subtask moved it there. When an earlier subtask left no box on the camera (its object was not found at
its end), the top-ranked remaining detection is skipped in its stead, so the k-th subtask still takes the
k-th instance. When no instance remains, the frame has no target; the placed instance is never reused.

Phrases are compared after `normalize_phrase` (lowercase, articles and punctuation dropped).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Box = tuple[float, float, float, float]  # x0 y0 x1 y1, pixels of the stored frame


@dataclass(frozen=True)
class Detection:
    """One detector hit: an xyxy pixel box, its score in [0, 1] and the matched text."""

    box: Box
    score: float
    label: str = ""


_ARTICLES = {"a", "an", "the"}


def normalize_phrase(phrase: str) -> str:
    words = re.sub(r"[^\w\s-]", " ", phrase.lower()).split()
    return " ".join(w for w in words if w not in _ARTICLES)


def box_iou(a: Box, b: Box) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def mask_box(mask: np.ndarray) -> Box | None:
    """Tight xyxy box of a bool mask (pixel edges, so a single pixel at (x, y) is (x, y, x+1, y+1))."""
    ys = np.flatnonzero(mask.any(axis=1))
    if ys.size == 0:
        return None
    xs = np.flatnonzero(mask.any(axis=0))
    return (float(xs[0]), float(ys[0]), float(xs[-1] + 1), float(ys[-1] + 1))


def rank_instances(
    detections: Sequence[Detection],
    placed: Sequence[Box | None] = (),
    placed_iou: float = 0.5,
) -> list[Detection]:
    """The detections this subtask may take, best first (the rule in the module docstring).

    `placed`: for each earlier subtask with the same phrase, the last box it left on this camera, or None
    when it left none."""
    ranked = sorted(detections, key=lambda d: (-d.score, d.box))
    known = [b for b in placed if b is not None]
    free = [d for d in ranked if all(box_iou(d.box, b) < placed_iou for b in known)]
    unknown = sum(b is None for b in placed)
    return free[unknown:]


def best_match(detections: Sequence[Detection], box: Box) -> tuple[Detection | None, float]:
    """The detection overlapping `box` most, and that IoU (ties: the higher score)."""
    best, best_iou = None, 0.0
    for d in sorted(detections, key=lambda d: -d.score):
        iou = box_iou(d.box, box)
        if iou > best_iou:
            best, best_iou = d, iou
    return best, best_iou
