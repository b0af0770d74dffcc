"""The grounding step: per subtask and camera, find the subtask's target object on keyframes, carry its
SAM2 mask through the subtask's frames, and map each frame's mask to a token mask on the student grid.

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
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from sam3d.annotate.grounding.detect import Detector
from sam3d.annotate.grounding.instances import (
    Box,
    Detection,
    best_match,
    mask_box,
    normalize_phrase,
    rank_instances,
)
from sam3d.annotate.grounding.segment import FrameSource, Sam2Segmenter, Sam2Track
from sam3d.annotate.grounding.token_mask import token_mask
from sam3d.schemas import codec
from sam3d.schemas.manifest import StepRecord, StudentGrid, TokenMaskRule, config_hash
from sam3d.schemas.records import EpisodeSubtasks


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


@dataclass(frozen=True)
class FrameResult:
    """The grounding of one (frame, camera). `mask_rle` is `sam3d.schemas.codec.rle_encode` of the `H W` mask
    (empty when there is no target); `token_mask` is `L` bool in raster order."""

    episode_index: int
    frame_index: int
    index: int
    camera: str
    subtask_index: int
    has_target: bool
    box: Box | None
    score: float | None
    mask_height: int
    mask_width: int
    mask_rle: list[int]
    token_mask: np.ndarray
    source: Source
    reason: str | None = None  # why there is no target: not_detected | lost | bad_seed

    def mask(self) -> np.ndarray:
        """The `H W` bool mask (all False when there is no target)."""
        if not self.mask_rle:
            return np.zeros((self.mask_height, self.mask_width), dtype=bool)
        return codec.rle_decode(self.mask_rle, (self.mask_height, self.mask_width))

    def to_row(self) -> dict[str, Any]:
        """The `FRAME_ROWS_SCHEMA` fields but `token_offset`/`token_count` (the store writer sets them)."""
        return {
            "episode_index": self.episode_index,
            "frame_index": self.frame_index,
            "index": self.index,
            "camera": self.camera,
            "subtask_index": self.subtask_index,
            "has_target": self.has_target,
            "box": list(self.box) if self.box is not None else None,
            "score": self.score,
            "mask_height": self.mask_height,
            "mask_width": self.mask_width,
            "mask_rle": list(self.mask_rle),
            "token_mask": codec.bitmap_pack(self.token_mask),
        }


@dataclass(frozen=True)
class GroundingEpisode:
    """The step's input: an episode's subtasks and, per camera, its frames (`FrameSource`, e.g. a
    `T H W 3` uint8 array or a lazy decoder). `index_start` is LeRobot's global index of frame 0."""

    episode_index: int
    subtasks: EpisodeSubtasks
    frames: Mapping[str, FrameSource]
    cameras: Sequence[str]
    index_start: int = 0

    def __post_init__(self) -> None:
        if self.subtasks.episode_index != self.episode_index:
            raise ValueError(
                f"episode {self.episode_index}: subtasks are for episode {self.subtasks.episode_index}"
            )
        for cam in self.cameras:
            if cam not in self.frames:
                raise ValueError(f"episode {self.episode_index}: no frames for camera {cam}")
            if len(self.frames[cam]) != self.subtasks.length:
                raise ValueError(
                    f"episode {self.episode_index} camera {cam}: {len(self.frames[cam])} frames, "
                    f"subtasks cover {self.subtasks.length}"
                )


class EpisodeCamera:
    """A `FrameSource` over one camera of an ingest `sam3d.annotate.ingest.Episode` (anything with
    `length` and `frames(camera, indices)`): slices decode on demand, ascending, in one decoder pass."""

    def __init__(self, episode: Any, camera: str):
        self.episode, self.camera = episode, camera

    def __len__(self) -> int:
        return int(self.episode.length)

    def __getitem__(self, index: slice) -> np.ndarray:
        if not isinstance(index, slice):
            raise TypeError("EpisodeCamera takes slices: source[a:b]")
        idx = range(*index.indices(len(self)))
        if not idx:
            raise IndexError(f"empty frame range {index} of episode {self.episode.episode_index}")
        return np.stack(list(self.episode.frames(self.camera, list(idx))))


def grounding_episode(
    episode: Any,
    subtasks: EpisodeSubtasks,
    cameras: Sequence[str] | None = None,
    index_start: int | None = None,
) -> GroundingEpisode:
    """The step's input from an ingest `Episode` and its subtasks. `index_start` defaults to the
    episode's `info["dataset_from_index"]` (LeRobot sources), else 0."""
    cams = list(cameras if cameras is not None else episode.camera_keys)
    start = index_start if index_start is not None else int(episode.info.get("dataset_from_index", 0))
    return GroundingEpisode(
        episode_index=int(episode.episode_index),
        subtasks=subtasks,
        frames={c: EpisodeCamera(episode, c) for c in cams},
        cameras=cams,
        index_start=start,
    )


@dataclass
class Calls:
    """Model invocations of one episode. `detector`: frames the detector ran on (a batch counts once per
    frame); `segmenter_image`: Sam2Model box prompts; `segmenter_video`: Sam2VideoModel frame steps
    (seeds included). `per_camera` has the same keys per camera."""

    detector: int = 0
    detector_batches: int = 0
    segmenter_image: int = 0
    segmenter_video: int = 0
    per_camera: dict[str, dict[str, int]] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=lambda: {"detector": 0.0, "segmenter": 0.0})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class EpisodeGrounding:
    """The step's output: one `FrameResult` per (frame, camera), in frame order and, within a frame,
    the episode's camera order (the order `StoreWriter.write_episode` wants), and the model calls."""

    episode_index: int
    results: list[FrameResult]
    calls: Calls

    def rows(self) -> list[dict[str, Any]]:
        return [r.to_row() for r in self.results]

    def frames_without_target(self) -> int:
        return sum(not r.has_target for r in self.results)


@dataclass
class _Frame:
    mask: np.ndarray | None
    box: Box | None
    score: float | None
    source: Source
    reason: str | None = None


class _SpanTracker:
    """Steps 1-6 of the module docstring for one (subtask, camera)."""

    def __init__(
        self,
        step: GroundingStep,
        frames: FrameSource,
        start: int,
        stop: int,
        phrase: str,
        placed: list[Box | None],
    ):
        self.step, self.cfg = step, step.config
        self.frames, self.start, self.n = frames, start, stop - start
        self.phrase, self.placed = phrase, placed
        self.budget = self.cfg.loss_redetect_budget
        self._seed_cache: dict[tuple[int, Box], np.ndarray | None] = {}

    def _image(self, t: int) -> np.ndarray:
        return np.asarray(self.frames[self.start + t : self.start + t + 1])[0]

    def _detect(self, local: list[int]) -> list[list[Detection]]:
        hits = self.step.detector.detect(
            [self._image(t) for t in local],
            self.phrase,
            box_threshold=self.cfg.box_threshold,
            text_threshold=self.cfg.text_threshold,
        )
        return [rank_instances(h, self.placed, self.cfg.placed_iou) for h in hits]

    def _seed_mask(self, t: int, det: Detection) -> np.ndarray | None:
        key = (t, det.box)
        if key not in self._seed_cache:
            res = self.step.segmenter.box_masks(
                [self._image(t)], [det.box], mask_threshold=self.cfg.mask_threshold
            )[0]
            area = int(res.mask.sum())
            ok = self.cfg.min_mask_pixels <= area <= self.cfg.max_area_fraction * res.mask.size
            self._seed_cache[key] = res.mask if ok else None
        return self._seed_cache[key]

    def _lost(self, mask: np.ndarray, logit: float, ref_area: int) -> bool:
        area = int(mask.sum())
        return (
            logit < self.cfg.lost_score
            or area < self.cfg.min_mask_pixels
            or area < self.cfg.min_area_ratio * ref_area
            or area > self.cfg.max_area_fraction * mask.size
        )

    def run(self) -> list[_Frame]:
        keyframes = list(range(0, self.n, self.cfg.redetect_every))
        hits = dict(zip(keyframes, self._detect(keyframes), strict=True))
        seed_t, seed = None, None
        for t in keyframes:
            if hits[t] and (mask := self._seed_mask(t, hits[t][0])) is not None:
                seed_t, seed = t, (hits[t][0], mask)
                break
        if seed is None:
            reason = "bad_seed" if any(hits.values()) else "not_detected"
            return [_Frame(None, None, None, "none", reason) for _ in range(self.n)]

        det, mask = seed
        out: list[_Frame | None] = [None] * self.n
        track = self.step.segmenter.open_track(self.frames, self.start, self.start + self.n)
        track.plan([seed_t, *range(seed_t + 1, self.n), *range(seed_t - 1, -1, -1)])
        track.seed(seed_t, mask)
        out[seed_t] = _Frame(mask, det.box, det.score, "detection")
        # Forwards to the subtask's end, then backwards from the seed to its start.
        for reverse, span in ((False, range(seed_t + 1, self.n)), (True, range(seed_t - 1, -1, -1))):
            ref_area, in_lost_run = int(mask.sum()), False
            for t in span:
                frame = self._track_frame(track, t, reverse, hits.get(t), ref_area, in_lost_run)
                if frame.source == "detection":
                    ref_area = int(frame.mask.sum())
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
    ) -> _Frame:
        mask, logit = track.step(t, reverse=reverse)
        lost = self._lost(mask, logit, ref_area)
        hits = keyframe_hits
        if hits is None and lost and not in_lost_run and self.budget > 0:
            self.budget -= 1
            hits = self._detect([t])[0]
        if hits:
            tracked_box = None if lost else mask_box(mask)
            confirmed = tracked_box is not None and best_match(hits, tracked_box)[1] >= self.cfg.match_iou
            if not confirmed and (seed := self._seed_mask(t, hits[0])) is not None:
                track.seed(t, seed)
                return _Frame(seed, hits[0].box, hits[0].score, "detection")
        if lost:
            return _Frame(None, None, None, "none", "lost")
        return _Frame(mask, mask_box(mask), 1.0 / (1.0 + math.exp(-logit)), "track")


@dataclass(frozen=True)
class GroundingStep:
    """Detection + SAM2 masks + token masks over an episode. `run(episode)` -> `EpisodeGrounding`."""

    name: ClassVar[str] = "grounding"
    version: ClassVar[str] = "1"

    detector: Detector
    segmenter: Sam2Segmenter
    config: GroundingConfig = GroundingConfig()

    def record(self) -> StepRecord:
        """This step's line in the manifest (`Manifest.steps`)."""
        cfg = self.config.to_dict()
        return StepRecord(
            name=self.name,
            version=self.version,
            config=cfg,
            config_hash=config_hash(cfg),
            model_ids=[self.detector.model_id, self.segmenter.model_id],
            weight_hashes={
                self.detector.model_id: self.detector.weights_sha256,
                self.segmenter.model_id: self.segmenter.weights_sha256,
            },
        )

    def run(self, episode: GroundingEpisode) -> EpisodeGrounding:
        per_cam: dict[str, list[FrameResult]] = {}
        calls = Calls()
        det, seg = self.detector, self.segmenter
        for cam in episode.cameras:
            before = (det.stats.frames, det.stats.batches, seg.image_stats.frames, seg.video_stats.frames)
            secs = (det.stats.seconds, seg.image_stats.seconds + seg.video_stats.seconds)
            per_cam[cam] = self._camera(episode, cam)
            after = (det.stats.frames, det.stats.batches, seg.image_stats.frames, seg.video_stats.frames)
            keys = ("detector", "detector_batches", "segmenter_image", "segmenter_video")
            counts = {k: a - b for k, a, b in zip(keys, after, before, strict=True)}
            calls.per_camera[cam] = counts
            for key, value in counts.items():
                setattr(calls, key, getattr(calls, key) + value)
            calls.seconds["detector"] += det.stats.seconds - secs[0]
            calls.seconds["segmenter"] += seg.image_stats.seconds + seg.video_stats.seconds - secs[1]
        results = [per_cam[cam][t] for t in range(episode.subtasks.length) for cam in episode.cameras]
        return EpisodeGrounding(episode_index=episode.episode_index, results=results, calls=calls)

    def _camera(self, episode: GroundingEpisode, cam: str) -> list[FrameResult]:
        cfg, frames = self.config, episode.frames[cam]
        h, w = np.asarray(frames[0:1]).shape[1:3]
        placed_by_phrase: dict[str, list[Box | None]] = {}
        out: list[FrameResult] = []
        for sub_idx, sub in enumerate(episode.subtasks.subtasks):
            placed = placed_by_phrase.setdefault(normalize_phrase(sub.target), [])
            span = _SpanTracker(
                self, frames, sub.start_frame, sub.end_frame + 1, sub.target, list(placed)
            ).run()
            # Where this subtask left its object: what a later subtask with the same phrase skips.
            placed.append(next((f.box for f in reversed(span) if f.mask is not None), None))
            for t, f in enumerate(span, start=sub.start_frame):
                has = f.mask is not None
                # Encoded at once: an episode's full-resolution masks are never all held.
                out.append(
                    FrameResult(
                        episode_index=episode.episode_index,
                        frame_index=t,
                        index=episode.index_start + t,
                        camera=cam,
                        subtask_index=sub_idx,
                        has_target=has,
                        box=f.box if has else None,
                        score=f.score if has else None,
                        mask_height=int(h),
                        mask_width=int(w),
                        mask_rle=codec.rle_encode(f.mask) if has else [],
                        token_mask=token_mask(f.mask, cfg.token_mask, cfg.grid, frame_shape=(h, w)),
                        source=f.source,
                        reason=f.reason,
                    )
                )
        return out
