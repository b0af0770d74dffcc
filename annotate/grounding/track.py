"""Grounding one subtask on one camera: find the subtask's target object on keyframes and carry its SAM2
mask through the subtask's frames (`SpanTracker`, the settings in `GroundingConfig`).

Per (subtask, camera), with n frames and K = `redetect_every`:
1. The detector runs on the keyframes 0, K, 2K, ... of the subtask in one batch. The instance rule of
   `sam3d.annotate.grounding.instances` ranks each keyframe's hits.
2. The first keyframe with a hit whose Sam2Model mask is usable (`min_mask_pixels` <= area <=
   `max_area_fraction` of the frame) seeds the track. No such keyframe: every frame of the subtask on
   this camera is recorded as having no target.
3. Sam2VideoModel tracks forwards to the subtask's end, then backwards from the seed to its start (so a
   first good detection in mid-subtask still covers the frames before it).
4. A tracked frame is *lost* when its object-score logit is below `lost_score` (SAM2 sees no object), its
   mask area falls under `min_area_ratio` of the last seed's area (collapse) or under `min_mask_pixels`,
   or it covers more than `max_area_fraction` of the frame (SAM2's lost-track full-frame mask).
5. At a later keyframe the scheduled detection is compared with the track: when the track is lost, or
   hits exist but none overlaps the tracked box by IoU >= `match_iou` (drift or an identity switch), the
   best-ranked hit re-seeds the track there. On a lost non-keyframe the detector is run on that frame
   (once per lost run, at most `loss_redetect_budget` times per subtask and camera), so the detector runs
   at most ceil(n / K) + `loss_redetect_budget` times per subtask and camera.
6. A lost frame that no detection rescues is recorded as no target (empty mask, empty token mask); nothing
   is ever carried over or guessed.

Recorded per frame: `box` and `score` are the detector's on frames where a detection seeded the mask, and
the mask's tight box with the tracker's presence probability sigmoid(object-score logit) on tracked frames.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from sam3d.annotate.grounding.detect import Detector
from sam3d.annotate.grounding.instances import Box, Detection, best_match, rank_instances
from sam3d.annotate.grounding.segment import FrameSource, Sam2Segmenter, Sam2Track, TrackedMask
from sam3d.annotate.grounding.tensors import mask_stats
from sam3d.schemas.manifest import StudentGrid, TokenMaskRule


@dataclass(frozen=True)
class GroundingConfig:
    """Every setting of the step (hashed into the manifest's step record)."""

    box_threshold: float = 0.35  # Grounding DINO: best token probability of a kept box
    text_threshold: float = 0.25  # Grounding DINO: a phrase word piece must exceed this
    redetect_every: int = 25  # K: keyframe spacing within a subtask
    loss_redetect_budget: int = 1  # extra detector calls on lost frames, per subtask and camera
    lost_score: float = 0.0  # object-score logit below this: SAM2 sees no object
    min_area_ratio: float = 0.2  # mask area below this x the last seed's area: collapse
    min_mask_pixels: int = 4  # smaller masks are no mask
    max_area_fraction: float = 0.9  # larger masks are SAM2's lost-track full-frame answer
    match_iou: float = 0.3  # a keyframe hit this close to the tracked box confirms the track
    placed_iou: float = 0.5  # the instance rule's "already placed" overlap
    mask_threshold: float = 0.0  # SAM2 mask logit threshold
    token_mask: TokenMaskRule = TokenMaskRule()
    grid: StudentGrid = StudentGrid()

    def __post_init__(self) -> None:
        if self.redetect_every < 1:
            raise ValueError(f"redetect_every must be >= 1, got {self.redetect_every}")
        if self.loss_redetect_budget < 0:
            raise ValueError(f"loss_redetect_budget must be >= 0, got {self.loss_redetect_budget}")
        if not 0.0 < self.max_area_fraction <= 1.0:
            raise ValueError(f"max_area_fraction must be in (0, 1], got {self.max_area_fraction}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["token_mask"] = self.token_mask.model_dump()
        d["grid"] = self.grid.model_dump()
        return d


Source = Literal["detection", "track", "none"]


@dataclass
class TrackedFrame:
    """One frame of a span. `mask`: `H W` bool tensor on the segmenter's device (None: no target)."""

    mask: Any
    box: Box | None
    score: float | None
    source: Source
    reason: str | None = None
    area: int = 0


@dataclass(frozen=True)
class Seed:
    mask: Any  # H W bool tensor on the segmenter's device
    area: int


class SpanTracker:
    """Steps 1-6 of the module docstring for one (subtask, camera)."""

    def __init__(
        self,
        detector: Detector,
        segmenter: Sam2Segmenter,
        config: GroundingConfig,
        frames: FrameSource,
        start: int,
        stop: int,
        phrase: str,
        placed: list[Box | None],
    ):
        self.detector, self.segmenter, self.cfg = detector, segmenter, config
        self.frames, self.start, self.n = frames, start, stop - start
        self.phrase, self.placed = phrase, placed
        self.budget = self.cfg.loss_redetect_budget
        self._seed_cache: dict[tuple[int, Box], Seed | None] = {}

    def _image(self, t: int) -> np.ndarray:
        return np.asarray(self.frames[self.start + t : self.start + t + 1])[0]

    def _detect(self, local: list[int]) -> list[list[Detection]]:
        hits = self.detector.detect(
            [self._image(t) for t in local],
            self.phrase,
            box_threshold=self.cfg.box_threshold,
            text_threshold=self.cfg.text_threshold,
        )
        return [rank_instances(h, self.placed, self.cfg.placed_iou) for h in hits]

    def _seed_mask(self, t: int, det: Detection) -> Seed | None:
        key = (t, det.box)
        if key not in self._seed_cache:
            mask, _, _ = self.segmenter.box_masks_on_device(
                [self._image(t)], [det.box], mask_threshold=self.cfg.mask_threshold
            )[0]
            area = mask_stats(mask[None])[0][0]
            ok = self.cfg.min_mask_pixels <= area <= self.cfg.max_area_fraction * mask.numel()
            self._seed_cache[key] = Seed(mask, area) if ok else None
        return self._seed_cache[key]

    def _lost(self, m: TrackedMask, ref_area: int) -> bool:
        return (
            m.logit < self.cfg.lost_score
            or m.area < self.cfg.min_mask_pixels
            or m.area < self.cfg.min_area_ratio * ref_area
            or m.area > self.cfg.max_area_fraction * m.mask.numel()
        )

    def run(self) -> list[TrackedFrame]:
        keyframes = list(range(0, self.n, self.cfg.redetect_every))
        hits = dict(zip(keyframes, self._detect(keyframes), strict=True))
        seed_t, seed = None, None
        for t in keyframes:
            if hits[t] and (mask := self._seed_mask(t, hits[t][0])) is not None:
                seed_t, seed = t, (hits[t][0], mask)
                break
        if seed is None:
            reason = "bad_seed" if any(hits.values()) else "not_detected"
            return [TrackedFrame(None, None, None, "none", reason) for _ in range(self.n)]

        det, first = seed
        out: list[TrackedFrame | None] = [None] * self.n
        track = self.segmenter.open_track(self.frames, self.start, self.start + self.n)
        track.plan([seed_t, *range(seed_t + 1, self.n), *range(seed_t - 1, -1, -1)])
        track.seed(seed_t, first.mask)
        out[seed_t] = TrackedFrame(first.mask, det.box, det.score, "detection", area=first.area)
        # Forwards to the subtask's end, then backwards from the seed to its start.
        for reverse, span in ((False, range(seed_t + 1, self.n)), (True, range(seed_t - 1, -1, -1))):
            ref_area, in_lost_run = first.area, False
            for t in span:
                frame = self._track_frame(track, t, reverse, hits.get(t), ref_area, in_lost_run)
                if frame.source == "detection":
                    ref_area = frame.area
                in_lost_run = frame.source == "none"
                out[t] = frame
        return out  # type: ignore[return-value]

    def _track_frame(
        self,
        track: Sam2Track,
        t: int,
        reverse: bool,
        keyframe_hits: list[Detection] | None,
        ref_area: int,
        in_lost_run: bool,
    ) -> TrackedFrame:
        m = track.step_on_device(t, reverse=reverse)
        lost = self._lost(m, ref_area)
        hits = keyframe_hits
        if hits is None and lost and not in_lost_run and self.budget > 0:
            self.budget -= 1
            hits = self._detect([t])[0]
        if hits:
            tracked_box = None if lost else m.box
            confirmed = tracked_box is not None and best_match(hits, tracked_box)[1] >= self.cfg.match_iou
            if not confirmed and (seed := self._seed_mask(t, hits[0])) is not None:
                track.seed(t, seed.mask)
                return TrackedFrame(seed.mask, hits[0].box, hits[0].score, "detection", area=seed.area)
        if lost:
            return TrackedFrame(None, None, None, "none", "lost")
        return TrackedFrame(m.mask, m.box, 1.0 / (1.0 + math.exp(-m.logit)), "track", area=m.area)
