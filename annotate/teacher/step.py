"""The teacher annotation step: an episode's frames and token masks in, its store rows' targets out."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from sam3d.annotate.teacher.teacher import TargetConfig, Teacher, TeacherInputError
from sam3d.schemas.manifest import StudentGrid, TeacherSpec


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
class TeacherStep:
    """Run the teacher over every (frame, camera) of an episode that has object tokens, `batch_size`
    images per forward, decoding frames as they are needed (one pass per camera)."""

    name: ClassVar[str] = "teacher"
    version: ClassVar[str] = "1"
    teacher: Teacher
    target_config: TargetConfig = field(default_factory=TargetConfig)
    grid: StudentGrid = field(default_factory=StudentGrid)

    def config(self) -> dict[str, Any]:
        """The step's settings, as recorded in the manifest's StepRecord."""
        return {
            "targets": dataclasses.asdict(self.target_config),
            "grid": self.grid.model_dump(),
            "teacher": self.teacher.info.name,
            "weights_sha256": self.teacher.weights_sha256,
        }

    def spec(self) -> TeacherSpec:
        return self.teacher.spec(self.target_config)

    def run(
        self,
        episode: FramesEpisode,
        token_masks: Mapping[str, np.ndarray],
        masks: Mapping[str, Sequence[np.ndarray | None]] | None = None,
        cameras: Sequence[str] | None = None,
    ) -> EpisodeTargets:
        """token_masks: camera -> `T L` bool; masks: camera -> T pixel masks `H W` (crop mode); cameras: the
        student's order (default: the episode's)."""
        cams = tuple(cameras or episode.camera_keys)
        n_t, n_v, n_l = int(episode.length), len(cams), self.grid.tokens_per_camera
        tm = {}
        for c in cams:
            if c not in token_masks:
                raise TeacherInputError(f"episode {episode.episode_index}: no token masks for camera {c}")
            tm[c] = np.asarray(token_masks[c], dtype=bool)
            if tm[c].shape != (n_t, n_l):
                raise TeacherInputError(
                    f"episode {episode.episode_index} camera {c}: token masks {tm[c].shape}, "
                    f"expected ({n_t}, {n_l})"
                )
        need = [(t, v) for t in range(n_t) for v, c in enumerate(cams) if tm[c][t].any()]
        # One ascending decode per camera, consumed in (frame, camera) order as batches fill.
        streams = {c: episode.frames(c, [t for t, v in need if cams[v] == c]) for c in cams}
        row_tokens = [np.zeros((0, self.teacher.dim), np.float32) for _ in range(n_t * n_v)]
        out_mask = np.zeros((n_t, n_v, n_l), bool)
        windows: list[tuple[int, int, int, int] | None] = [None] * (n_t * n_v)
        bs = self.target_config.batch_size
        for s in range(0, len(need), bs):
            chunk = need[s : s + bs]
            frames = [next(streams[cams[v]]) for t, v in chunk]
            chunk_masks = None if masks is None else [masks[cams[v]][t] for t, v in chunk]
            names = [f"episode {episode.episode_index} frame {t} camera {cams[v]}" for t, v in chunk]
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
        return EpisodeTargets(episode.episode_index, cams, row_tokens, out_mask, windows)
