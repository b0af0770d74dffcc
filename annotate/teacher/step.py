"""The teacher annotation step: an episode's frames and token masks in, its store rows' targets out.

`TeacherStep.targets(episode, token_masks, masks)` is the step on its own; `run(work)` is the same over the
pipeline's work item, reading the grounding step's output and the frames the executor already decoded.
The targets are not cached: they are the store's token packs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from sam3d.annotate.pipeline.step import EpisodeWork, StepOutput, step_record
from sam3d.annotate.teacher.config import TargetConfig
from sam3d.annotate.teacher.teacher import Teacher, TeacherInputError
from sam3d.schemas import codec
from sam3d.schemas.manifest import StepRecord, StudentGrid, TeacherSpec

# camera, ascending frame indices -> those frames, `H W 3` uint8 RGB, in order
FrameReader = Callable[[str, Sequence[int]], Iterator[np.ndarray]]


class FramesEpisode(Protocol):
    """What the step reads of an episode (`sam3d.annotate.ingest.Episode` has all of it)."""

    episode_index: int
    camera_keys: tuple[str, ...]

    @property
    def length(self) -> int: ...

    def frames(self, camera: str, indices: Sequence[int] | None = None) -> Iterator[np.ndarray]: ...


@dataclass(frozen=True)
class EpisodeTargets:
    """One episode's targets, rows in (frame, camera) order: exactly `StoreWriter.write_episode`'s
    `row_tokens`, with the token mask each row must be stored with."""

    episode_index: int
    cameras: tuple[str, ...]
    row_tokens: list[np.ndarray]  # T*V arrays k x D_T float32
    token_mask: np.ndarray  # T V L bool
    windows: list[tuple[int, int, int, int] | None]  # T*V teacher windows (xyxy frame pixels), None: not run

    def row(self, frame_index: int, camera: str) -> int:
        return frame_index * len(self.cameras) + self.cameras.index(camera)


@dataclass(frozen=True)
class TeacherTokens:
    """`run`'s value: per store row (frame, camera order) its `k_i D_T` float32 targets, and the `R L` bool
    token masks the rows are stored with (the grounding step's: every object cell gets a target)."""

    tokens: list[np.ndarray]
    token_masks: np.ndarray


@dataclass(frozen=True)
class TeacherStep:
    """Run the teacher over every (frame, camera) of an episode that has object tokens, `batch_size`
    images per forward, decoding frames as they are needed (one pass per camera)."""

    name: ClassVar[str] = "teacher"
    # "1+1": the pipeline's step version and the stage's, as stores recorded them while they were two
    # classes.
    version: ClassVar[str] = "1+1"
    needs: ClassVar[tuple[str, ...]] = ("grounding",)
    cached: ClassVar[bool] = False
    teacher: Teacher
    target_config: TargetConfig = field(default_factory=TargetConfig)
    grid: StudentGrid = field(default_factory=StudentGrid)

    def config(self) -> dict[str, Any]:
        """The step's settings, as recorded in the manifest's StepRecord."""
        targets = dataclasses.asdict(self.target_config)
        # Keys added after format 1.0 are left out at the values every 1.0 store had (the image alone, no
        # preset), so a run with 1.0's settings records 1.0's config and hash.
        if targets["inputs"] == "image":
            del targets["inputs"]
        if targets["preset"] is None:
            del targets["preset"]
        return {
            "targets": targets,
            "grid": self.grid.model_dump(),
            "teacher": self.teacher.info.name,
            "weights_sha256": self.teacher.weights_sha256,
        }

    def spec(self) -> TeacherSpec:
        return self.teacher.spec(self.target_config)

    def record(self) -> StepRecord:
        info = self.teacher.info
        return step_record(self, [info.name], {info.name: self.teacher.weights_sha256})

    def run(self, work: EpisodeWork) -> StepOutput:
        g = work.outputs["grounding"]  # annotate.grounding.step.Grounded
        cams, n_v = tuple(work.cameras), len(work.cameras)
        per_cam = g.token_masks.reshape(-1, n_v, g.token_masks.shape[-1])  # T V L: rows are (frame, camera)
        token_masks = {c: per_cam[:, v] for v, c in enumerate(cams)}
        masks = None
        if self.target_config.needs_masks:
            masks = {c: [None] * len(per_cam) for c in cams}
            for row in g.rows:
                if row["has_target"]:
                    masks[row["camera"]][row["frame_index"]] = codec.rle_decode(
                        row["mask_rle"], (row["mask_height"], row["mask_width"])
                    )

        def decoded(camera: str, indices: Sequence[int]) -> Iterator[np.ndarray]:
            video = work.frames[camera]
            return (video[i] for i in indices)

        t0 = time.perf_counter()
        n_t = len(work.frames[cams[0]])
        known = _unchanged(g.rows, g.token_masks, work.previous)
        out = self._targets(work.episode_index, n_t, cams, decoded, token_masks, masks, known)
        seconds = time.perf_counter() - t0
        # frames without object tokens never reach the network, nor rows an edit left as they were
        ran = int(g.token_masks.any(axis=1).sum()) - sum(1 for i in known if g.token_masks[i].any())
        tokens = TeacherTokens(out.row_tokens, out.token_mask.reshape(-1, out.token_mask.shape[-1]))
        return StepOutput(tokens, {"teacher": ran}, {"teacher": seconds})

    def targets(
        self,
        episode: FramesEpisode,
        token_masks: Mapping[str, np.ndarray],
        masks: Mapping[str, Sequence[np.ndarray | None]] | None = None,
        cameras: Sequence[str] | None = None,
    ) -> EpisodeTargets:
        """token_masks: camera -> `T L` bool; masks: camera -> T pixel masks `H W` (crop mode, image+mask); cameras: the
        student's order (default: the episode's). Frames are decoded as they are needed."""
        cams = tuple(cameras or episode.camera_keys)
        return self._targets(
            episode.episode_index, int(episode.length), cams, episode.frames, token_masks, masks
        )

    def _targets(
        self,
        episode_index: int,
        n_t: int,
        cams: tuple[str, ...],
        frames: FrameReader,
        token_masks: Mapping[str, np.ndarray],
        masks: Mapping[str, Sequence[np.ndarray | None]] | None,
        known: Mapping[int, np.ndarray] | None = None,
    ) -> EpisodeTargets:
        """`known`: row (frame * V + camera) -> its targets, already made (an edit left the row as it was)."""
        known = known or {}
        n_v, n_l = len(cams), self.grid.tokens_per_camera
        tm = {}
        for c in cams:
            if c not in token_masks:
                raise TeacherInputError(f"episode {episode_index}: no token masks for camera {c}")
            tm[c] = np.asarray(token_masks[c], dtype=bool)
            if tm[c].shape != (n_t, n_l):
                raise TeacherInputError(
                    f"episode {episode_index} camera {c}: token masks {tm[c].shape}, expected ({n_t}, {n_l})"
                )
        need = [
            (t, v)
            for t in range(n_t)
            for v, c in enumerate(cams)
            if tm[c][t].any() and t * n_v + v not in known
        ]
        # One ascending pass per camera, consumed in (frame, camera) order as batches fill.
        streams = {c: frames(c, [t for t, v in need if cams[v] == c]) for c in cams}
        d = self.teacher.target_dim(self.target_config)
        row_tokens = [np.zeros((0, d), np.float32) for _ in range(n_t * n_v)]
        out_mask = np.zeros((n_t, n_v, n_l), bool)
        windows: list[tuple[int, int, int, int] | None] = [None] * (n_t * n_v)
        for i, tokens in known.items():
            row_tokens[i] = tokens
            out_mask[i // n_v, i % n_v] = tm[cams[i % n_v]][i // n_v]
        bs = self.target_config.batch_size
        for s in range(0, len(need), bs):
            chunk = need[s : s + bs]
            frames = [next(streams[cams[v]]) for t, v in chunk]
            chunk_masks = None if masks is None else [masks[cams[v]][t] for t, v in chunk]
            names = [f"episode {episode_index} frame {t} camera {cams[v]}" for t, v in chunk]
            out = self.teacher.targets(
                frames,
                np.stack([tm[cams[v]][t] for t, v in chunk]),
                self.grid,
                self.target_config,
                chunk_masks,
                names,
            )
            for j, (t, v) in enumerate(chunk):
                row_tokens[t * n_v + v] = out.tokens[j]
                out_mask[t, v] = out.token_mask[j]
                windows[t * n_v + v] = out.windows[j].box
        return EpisodeTargets(episode_index, cams, row_tokens, out_mask, windows)


def _unchanged(rows: Sequence[dict], token_masks: np.ndarray, previous: Any) -> dict[int, np.ndarray]:
    """Rows of an edited episode whose mask, box and token mask are what the store has (`previous`, see
    `annotate.pipeline.step.EpisodeWork`): row -> the store's targets for it, which the teacher would
    make again from the same frame and mask."""
    old_rows, old_tokens = getattr(previous, "rows", None), getattr(previous, "tokens", None)
    if old_rows is None or old_tokens is None or len(old_rows) != len(rows):
        return {}
    keys = ("frame_index", "camera", "has_target", "mask_height", "mask_width")
    out = {}
    for i, (new, old) in enumerate(zip(rows, old_rows, strict=True)):
        same = all(new[k] == old[k] for k in keys) and list(new["mask_rle"]) == list(old["mask_rle"])
        same = same and _same_box(new["box"], old["box"])
        if same and codec.bitmap_pack(token_masks[i]) == old["token_mask"]:
            out[i] = old_tokens[i]
    return out


def _same_box(a: Any, b: Any) -> bool:
    """The same box (or both none), the stored one being float32."""
    if a is None or b is None:
        return a is None and b is None
    return bool(np.allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0, atol=1e-3))
