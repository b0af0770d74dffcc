"""The annotation steps as the pipeline composes them.

Each stage's own step lives with its stage (`sam3d.annotate.subtasks.step.SubtaskStep`,
`sam3d.annotate.grounding.step.GroundingStep`, `sam3d.annotate.teacher.TeacherStep`); the classes here are the thin,
uniform face the executor sees: a frozen dataclass with `name`, `version`, the stage's step or model
injected, and one method over an episode, `run(work) -> StepOutput`. A step that is cached also says how
its output becomes JSON (`dump`/`load`) and which part of its config keys the cache (`cache_config`).
Nothing here imports an executor's engine.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from sam3d.schemas import codec
from sam3d.schemas.manifest import StepRecord, StudentGrid, TokenMaskRule, config_hash
from sam3d.schemas.records import EpisodeSubtasks

KINDS = ("llm", "detector", "segmenter", "teacher")  # model kinds the summary counts calls of


@dataclass
class EpisodeWork:
    """One episode in flight: the source's episode (small arrays), its decoded frames, and the outputs of
    the steps that ran before."""

    episode: Any  # annotate.ingest.Episode
    frames: Mapping[str, np.ndarray]  # camera -> `T H W 3` uint8 RGB
    cameras: tuple[str, ...]
    index_start: int  # LeRobot's global index of frame 0
    outputs: dict[str, Any] = field(default_factory=dict)

    @property
    def episode_index(self) -> int:
        return int(self.episode.episode_index)


@dataclass(frozen=True)
class StepOutput:
    value: Any
    # model kind -> invocations (a batch counts once per frame in it), and -> wall seconds
    calls: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Step(Protocol):
    name: ClassVar[str]
    version: ClassVar[str]
    needs: ClassVar[tuple[str, ...]]  # steps whose outputs `run` reads
    cached: ClassVar[bool]

    def record(self) -> StepRecord: ...

    def run(self, work: EpisodeWork) -> StepOutput: ...


def step_key(step: Step) -> str:
    """The cache folder of a step: name, version (this adapter's + the stage step's) and the hash of the
    config and weights its outputs depend on."""
    rec = step.record()
    cfg = step.cache_config() if hasattr(step, "cache_config") else rec.config
    return f"{step.name}-v{rec.version}-{config_hash({'config': cfg, 'weights': rec.weight_hashes})}"


# ---------------------------------------------------------------------------------------------------
# subtasks


@dataclass
class _CountingDecomposer:
    """Wraps a decomposer to count LLM answers asked (the step memoises per instruction, so only new
    instructions reach it; a disk-cached answer counts none)."""

    inner: Any
    answers: int = 0

    @property
    def label(self) -> str:
        return self.inner.label

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()

    def decompose(self, instruction: str):
        d = self.inner.decompose(instruction)
        if not d.cached:
            self.answers += len(d.attempts)
        return d


@dataclass(frozen=True)
class Subtasks:
    name: ClassVar[str] = "subtasks"
    version: ClassVar[str] = "1"
    needs: ClassVar[tuple[str, ...]] = ()
    cached: ClassVar[bool] = True

    step: Any  # annotate.subtasks.step.SubtaskStep (its decomposer wrapped by `make`)
    model_id: str = "rules"

    @classmethod
    def make(cls, decomposer, assignment, model_id: str) -> Subtasks:
        from sam3d.annotate.subtasks.step import SubtaskStep

        return cls(SubtaskStep(decomposer=_CountingDecomposer(decomposer), assignment=assignment), model_id)

    def record(self) -> StepRecord:
        cfg = self.step.config()
        return StepRecord(
            name=self.name,
            version=f"{self.version}+{self.step.version}",
            config=cfg,
            config_hash=config_hash(cfg),
            model_ids=[self.model_id],
        )

    def run(self, work: EpisodeWork) -> StepOutput:
        counter = self.step.decomposer
        before = counter.answers
        t0 = time.perf_counter()
        value = self.step.run(work.episode)
        return StepOutput(value, {"llm": counter.answers - before}, {"llm": time.perf_counter() - t0})

    def dump(self, value: EpisodeSubtasks) -> Any:
        return value.model_dump(mode="json")

    def load(self, obj: Any) -> EpisodeSubtasks:
        return EpisodeSubtasks.model_validate(obj)


# ---------------------------------------------------------------------------------------------------
# grounding: boxes and masks (cached), token masks (recomputed from the masks: cheap, and a changed tau
# or dilation then re-runs no detector or SAM2)


@dataclass(frozen=True)
class Grounded:
    """Per (frame, camera) row, in frame then camera order: the store row without token offsets, the
    `L` bool token mask, and why there is no target (None when there is one)."""

    rows: list[dict[str, Any]]
    token_masks: np.ndarray  # R L bool
    reasons: list[str | None]


_TOKEN_KEYS = ("token_mask", "grid")


@dataclass(frozen=True)
class Grounding:
    name: ClassVar[str] = "grounding"
    version: ClassVar[str] = "1"
    needs: ClassVar[tuple[str, ...]] = ("subtasks",)
    cached: ClassVar[bool] = True

    step: Any  # annotate.grounding.step.GroundingStep

    @property
    def rule(self) -> TokenMaskRule:
        return self.step.config.token_mask

    @property
    def grid(self) -> StudentGrid:
        return self.step.config.grid

    def record(self) -> StepRecord:
        rec = self.step.record()
        return rec.model_copy(update={"version": f"{self.version}+{self.step.version}"})

    def cache_config(self) -> dict[str, Any]:
        return {k: v for k, v in self.step.record().config.items() if k not in _TOKEN_KEYS}

    def run(self, work: EpisodeWork) -> StepOutput:
        from sam3d.annotate.grounding.step import GroundingEpisode

        ep = GroundingEpisode(
            episode_index=work.episode_index,
            subtasks=work.outputs["subtasks"],
            frames=work.frames,
            cameras=work.cameras,
            index_start=work.index_start,
        )
        out = self.step.run(ep)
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

    def dump(self, value: Grounded) -> Any:
        return {"rows": value.rows, "reasons": value.reasons}

    def load(self, obj: Any) -> Grounded:
        from sam3d.annotate.grounding.token_mask import token_mask

        masks = []
        for row in obj["rows"]:
            shape = (row["mask_height"], row["mask_width"])
            mask = codec.rle_decode(row["mask_rle"], shape) if row["has_target"] else None
            masks.append(token_mask(mask, self.rule, self.grid, frame_shape=shape))
        return Grounded(obj["rows"], np.stack(masks), obj["reasons"])


# ---------------------------------------------------------------------------------------------------
# teacher: the targets (not cached: they are the store's token packs)


@dataclass(frozen=True)
class TeacherTokens:
    tokens: list[np.ndarray]  # per row, k_i D_T float32
    token_masks: np.ndarray  # R L bool (crop mode may drop cells outside the crop window)


class _DecodedFrames:
    """A `FramesEpisode` over frames already decoded (the teacher step would otherwise decode again)."""

    def __init__(self, work: EpisodeWork):
        self.episode_index = work.episode_index
        self.camera_keys = tuple(work.cameras)
        self.length = len(next(iter(work.frames.values())))
        self._frames = work.frames

    def frames(self, camera: str, indices=None):
        video = self._frames[camera]
        return iter(video if indices is None else (video[i] for i in indices))


@dataclass(frozen=True)
class Teacher:
    name: ClassVar[str] = "teacher"
    version: ClassVar[str] = "1"
    needs: ClassVar[tuple[str, ...]] = ("grounding",)
    cached: ClassVar[bool] = False

    step: Any  # annotate.teacher.TeacherStep

    @property
    def teacher(self):
        return self.step.teacher

    def spec(self):
        return self.step.spec()

    def record(self) -> StepRecord:
        cfg = self.step.config()
        return StepRecord(
            name=self.name,
            version=f"{self.version}+{self.step.version}",
            config=cfg,
            config_hash=config_hash(cfg),
            model_ids=[self.teacher.info.name],
            weight_hashes={self.teacher.info.name: self.teacher.weights_sha256},
        )

    def run(self, work: EpisodeWork) -> StepOutput:
        g: Grounded = work.outputs["grounding"]
        cams, n_v = tuple(work.cameras), len(work.cameras)
        per_cam = g.token_masks.reshape(-1, n_v, g.token_masks.shape[-1])  # T V L: rows are (frame, camera)
        token_masks = {c: per_cam[:, v] for v, c in enumerate(cams)}
        masks = None
        if self.step.target_config.input_mode == "crop":
            masks = {c: [None] * len(per_cam) for c in cams}
            for row in g.rows:
                if row["has_target"]:
                    masks[row["camera"]][row["frame_index"]] = codec.rle_decode(
                        row["mask_rle"], (row["mask_height"], row["mask_width"])
                    )
        t0 = time.perf_counter()
        out = self.step.run(_DecodedFrames(work), token_masks, masks, cams)
        seconds = time.perf_counter() - t0
        ran = int(g.token_masks.any(axis=1).sum())  # frames without object tokens never reach the network
        tokens = TeacherTokens(out.row_tokens, out.token_mask.reshape(-1, out.token_mask.shape[-1]))
        return StepOutput(tokens, {"teacher": ran}, {"teacher": seconds})
