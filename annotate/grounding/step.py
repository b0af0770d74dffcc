"""The grounding step: per subtask and camera, the subtask's target object found and its SAM2 mask carried
through the subtask's frames (`sam3d.annotate.grounding.track`, where the rule is), then each frame's mask
mapped to a token mask on the student grid (`sam3d.schemas.grid.token_mask`: a cell is an object token
when the mask covers at least `tau` of it, grown by `dilation` cells, never onto letterbox padding).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from sam3d.annotate.grounding.detect import Detector
from sam3d.annotate.grounding.instances import Box, normalize_phrase
from sam3d.annotate.grounding.segment import FrameSource, Sam2Segmenter
from sam3d.annotate.grounding.tensors import rle_encode_batch
from sam3d.annotate.grounding.track import GroundingConfig, Source, SpanTracker
from sam3d.annotate.pipeline.step import EpisodeWork, StepOutput, step_record
from sam3d.schemas import codec, grid
from sam3d.schemas.manifest import StepRecord
from sam3d.schemas.records import EpisodeSubtasks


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


@dataclass(frozen=True)
class Grounded:
    """`GroundingStep.run`'s value, per (frame, camera) row in frame then camera order: the store row without
    token offsets and token mask, the `L` bool token mask, and why there is no target (None when there is).
    What the step cache keeps is rows and reasons: the token masks are remade from the masks on load
    (cheap, and a changed tau or dilation then re-runs no detector or SAM2)."""

    rows: list[dict[str, Any]]
    token_masks: np.ndarray  # R L bool
    reasons: list[str | None]


_TOKEN_KEYS = ("token_mask", "grid")  # config the cached rows do not depend on
_ROW_FIELDS = ("episode_index", "frame_index", "index", "camera", "has_target", "score", "mask_height")
_ROW_FIELDS += ("mask_width", "mask_rle")


@dataclass(frozen=True)
class GroundingStep:
    """Detection + SAM2 masks + token masks over an episode: `ground(GroundingEpisode)` ->
    `EpisodeGrounding`, or over the pipeline's work item `run(work)` -> `Grounded`."""

    name: ClassVar[str] = "grounding"
    # "1+1": the pipeline's step version and the stage's, as stores and step caches recorded them while
    # they were two classes.
    version: ClassVar[str] = "1+1"
    needs: ClassVar[tuple[str, ...]] = ("subtasks",)
    cached: ClassVar[bool] = True

    detector: Detector
    segmenter: Sam2Segmenter
    settings: GroundingConfig = GroundingConfig()

    def config(self) -> dict[str, Any]:
        return self.settings.to_dict()

    def record(self) -> StepRecord:
        det, seg = self.detector, self.segmenter
        return step_record(
            self,
            [det.model_id, seg.model_id],
            {det.model_id: det.weights_sha256, seg.model_id: seg.weights_sha256},
        )

    def cache_config(self) -> dict[str, Any]:
        return {k: v for k, v in self.config().items() if k not in _TOKEN_KEYS}

    def run(self, work: EpisodeWork) -> StepOutput:
        episode = GroundingEpisode(
            episode_index=work.episode_index,
            subtasks=work.outputs["subtasks"],
            frames=work.frames,
            cameras=work.cameras,
            index_start=work.index_start,
        )
        out = self.ground(episode, self._reusable(work))
        c = out.calls
        rows = [r.to_row() for r in out.results]
        for row in rows:
            del row["token_mask"]
        value = Grounded(rows, np.stack([r.token_mask for r in out.results]), [r.reason for r in out.results])
        return StepOutput(
            value,
            {"detector": c.detector, "segmenter": c.segmenter_image + c.segmenter_video},
            {"detector": c.seconds["detector"], "segmenter": c.seconds["segmenter"]},
        )

    def _reusable(self, work: EpisodeWork) -> dict[tuple[str, int], list[FrameResult]]:
        """(camera, subtask) -> the results an edited episode's previous grounding already has for that
        subtask: the same target phrase over the same frames, after the same earlier subtasks of that
        phrase (whose objects the tracker skips), so its tracking would come out the same."""
        prev = work.previous
        old = getattr(prev, "grounding", None)
        n_cam = len(work.cameras)
        if old is None or len(old.rows) != prev.subtasks.length * n_cam:
            return {}
        new_subs, old_subs = work.outputs["subtasks"].subtasks, prev.subtasks.subtasks

        def chain(subs, k):
            phrase = normalize_phrase(subs[k].target)
            return [
                (s.start_frame, s.end_frame) for s in subs[: k + 1] if normalize_phrase(s.target) == phrase
            ]

        out = {}
        for k, s in enumerate(new_subs):
            j = next(
                (
                    j
                    for j, o in enumerate(old_subs)
                    if normalize_phrase(o.target) == normalize_phrase(s.target)
                    and chain(old_subs, j) == chain(new_subs, k)
                ),
                None,
            )
            if j is None:
                continue
            for c, cam in enumerate(work.cameras):
                rows = [
                    (t * n_cam + c, old.rows[t * n_cam + c]) for t in range(s.start_frame, s.end_frame + 1)
                ]
                if any(r["camera"] != cam for _, r in rows):
                    return {}
                out[(cam, k)] = [
                    FrameResult(
                        **{f: r[f] for f in _ROW_FIELDS},
                        box=tuple(r["box"]) if r["box"] is not None else None,
                        subtask_index=k,
                        token_mask=old.token_masks[i],
                        source="track" if r["has_target"] else "none",
                        reason=old.reasons[i],
                    )
                    for i, r in rows
                ]
        return out

    def dump(self, value: Grounded) -> Any:
        return {"rows": value.rows, "reasons": value.reasons}

    def load(self, obj: Any) -> Grounded:
        masks = []
        for row in obj["rows"]:
            shape = (row["mask_height"], row["mask_width"])
            mask = codec.rle_decode(row["mask_rle"], shape) if row["has_target"] else None
            masks.append(self._token_mask(mask))
        return Grounded(obj["rows"], np.stack(masks), obj["reasons"])

    def _token_mask(self, mask: np.ndarray | None) -> np.ndarray:
        """`H W` bool mask -> `L` bool token mask; no target (None) -> no object token."""
        if mask is None:
            return np.zeros(self.settings.grid.tokens_per_camera, dtype=bool)
        return grid.token_mask(mask, self.settings.grid, self.settings.token_mask)

    def ground(
        self, episode: GroundingEpisode, reuse: Mapping[tuple[str, int], list[FrameResult]] | None = None
    ) -> EpisodeGrounding:
        """`reuse`: (camera, subtask) -> results taken as they are instead of tracking that subtask."""
        per_cam: dict[str, list[FrameResult]] = {}
        calls = Calls()
        det, seg = self.detector, self.segmenter
        for cam in episode.cameras:
            before = (det.stats.frames, det.stats.batches, seg.image_stats.frames, seg.video_stats.frames)
            secs = (det.stats.seconds, seg.image_stats.seconds + seg.video_stats.seconds)
            per_cam[cam] = self._camera(episode, cam, reuse or {})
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

    def _camera(self, episode: GroundingEpisode, cam: str, reuse) -> list[FrameResult]:
        frames = episode.frames[cam]
        h, w = np.asarray(frames[0:1]).shape[1:3]
        placed_by_phrase: dict[str, list[Box | None]] = {}
        out: list[FrameResult] = []
        for sub_idx, sub in enumerate(episode.subtasks.subtasks):
            placed = placed_by_phrase.setdefault(normalize_phrase(sub.target), [])
            if (cam, sub_idx) in reuse:
                done = reuse[(cam, sub_idx)]
                placed.append(next((f.box for f in reversed(done) if f.has_target), None))
                out.extend(done)
                continue
            span = SpanTracker(
                self.detector,
                self.segmenter,
                self.settings,
                frames,
                sub.start_frame,
                sub.end_frame + 1,
                sub.target,
                list(placed),
            ).run()
            # Where this subtask left its object: what a later subtask with the same phrase skips.
            placed.append(next((f.box for f in reversed(span) if f.mask is not None), None))
            for t, f, rle, tokens in zip(
                range(sub.start_frame, sub.end_frame + 1), span, *self._encode(span, (h, w)), strict=True
            ):
                has = f.mask is not None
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
                        mask_rle=rle,
                        token_mask=tokens,
                        source=f.source,
                        reason=f.reason,
                    )
                )
        return out

    ENCODE_BATCH: ClassVar[int] = 32  # masks RLE-encoded per device pass

    def _encode(self, span: Sequence[Any], shape: tuple[int, int]) -> tuple[list, list]:
        """A span's masks (`H W` bool tensors on the segmenter's device, None: no target) -> their RLE
        (`codec.rle_encode`), computed on the device in batches so only the run lengths cross to the host,
        and their token masks (`schemas.grid.token_mask`, from the host mask: the CPU tensor itself, or
        the RLE decoded, as `load` remakes them from a cached step)."""
        import torch

        rles: list[list[int]] = [[] for _ in span]
        tokens = [self._token_mask(None) for _ in span]
        idx = [i for i, f in enumerate(span) if f.mask is not None]
        for start in range(0, len(idx), self.ENCODE_BATCH):
            part = idx[start : start + self.ENCODE_BATCH]
            masks = torch.stack([span[i].mask for i in part])
            for i, rle, mask in zip(part, rle_encode_batch(masks), masks, strict=True):
                rles[i] = rle
                host = mask.numpy() if mask.device.type == "cpu" else codec.rle_decode(rle, shape)
                tokens[i] = self._token_mask(host)
        return rles, tokens
