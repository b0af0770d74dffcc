"""Per-episode and per-frame records of the store, and the completion journal.

Subtasks are small and nested: one JSON file per episode (`EpisodeSubtasks`). Frame rows are many and
flat: one parquet file per episode whose schema is `FRAME_ROWS_SCHEMA`; `FrameRow` is the same row as a
pydantic model, for validation and JSON Schema export.
"""

from __future__ import annotations

from typing import Literal

import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field, model_validator

AssignmentMethod = Literal["gripper_events", "aligned", "vlm", "dataset_spans", "proportional", "single"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SubtaskSpec(_Model):
    """One step of an instruction, as an LLM or the rules decompose it."""

    text: str = Field(min_length=1, description="The subtask in words, e.g. 'pick up the black bowl'.")
    target: str = Field(min_length=1, description="The manipulated object, a phrase a detector can ground.")
    destination: str | None = Field(None, description="The place or receptacle, when there is one.")
    kind: Literal["grasp", "contact"] | None = Field(
        None,
        description="grasp: the object is held (pick, place, put, stack, move); contact: the hand acts on it "
        "without holding it (push, close, turn, press); None: either, or unknown ('open the drawer').",
    )


class Subtask(SubtaskSpec):
    """A subtask with the frames it covers (inclusive)."""

    start_frame: int = Field(ge=0)
    end_frame: int = Field(ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> Subtask:
        if self.end_frame < self.start_frame:
            raise ValueError(
                f"subtask {self.text!r}: end_frame {self.end_frame} < start_frame {self.start_frame}"
            )
        return self


class EpisodeSubtasks(_Model):
    """An episode's instruction split into ordered subtasks that tile its frames."""

    episode_index: int = Field(ge=0)
    instruction: str = Field(description="The instruction decomposed: the episode's own, or its override.")
    source_instruction: str | None = Field(
        None, description="The dataset's own instruction, when --instruction or --task-map replaced it."
    )
    length: int = Field(ge=1, description="Frames in the episode.")
    subtasks: list[Subtask] = Field(min_length=1)
    backend: str = Field(
        description="Decomposer that produced the subtasks: rules, openai:<model>, local:<path>, "
        "or '<backend>+rules-fallback' when the rules replaced an invalid LLM answer."
    )
    assignment: AssignmentMethod = Field(
        description="How frames were assigned to subtasks: gripper_events (one grasp cycle per subtask), "
        "aligned (grasp cycles and hand-open contacts aligned to the subtasks' kinds), vlm (the spans a "
        "vision-language model gave), dataset_spans, proportional (no usable signal; the note says why), "
        "single (one subtask)."
    )
    boundaries: list[str] | None = Field(
        None,
        description="Per boundary between consecutive subtasks, the evidence that set it: grasp, release, "
        "contact, vlm, dataset, proportional. None in stores written before it was recorded.",
    )
    note: str | None = Field(None, description="Why a fallback was taken, when one was.")

    @model_validator(mode="after")
    def _tiles_frames(self) -> EpisodeSubtasks:
        expected = 0
        for s in self.subtasks:
            if s.start_frame != expected:
                raise ValueError(
                    f"episode {self.episode_index}: subtask {s.text!r} starts at frame {s.start_frame}, "
                    f"expected {expected} (subtasks must tile the episode in order)"
                )
            expected = s.end_frame + 1
        if expected != self.length:
            raise ValueError(
                f"episode {self.episode_index}: subtasks end at frame {expected - 1}, length is {self.length}"
            )
        if self.boundaries is not None and len(self.boundaries) != len(self.subtasks) - 1:
            raise ValueError(
                f"episode {self.episode_index}: {len(self.boundaries)} boundary evidence entries for "
                f"{len(self.subtasks)} subtasks (expected {len(self.subtasks) - 1})"
            )
        return self

    def subtask_of_frame(self, frame_index: int) -> int:
        for i, s in enumerate(self.subtasks):
            if s.start_frame <= frame_index <= s.end_frame:
                return i
        raise IndexError(f"episode {self.episode_index}: frame {frame_index} outside 0..{self.length - 1}")


class MaskRLE(_Model):
    """Uncompressed COCO-style run-length encoding: column-major (Fortran) order, counts start with a run
    of zeros (possibly empty)."""

    size: tuple[int, int] = Field(description="(height, width) of the mask.")
    counts: list[int]


class FrameRow(_Model):
    """One (episode, frame, camera) annotation. `token_offset`/`token_count` index the episode's token pack;
    `token_count` equals the popcount of `token_mask`."""

    episode_index: int = Field(ge=0)
    frame_index: int = Field(ge=0)
    index: int = Field(ge=0, description="LeRobot's global frame index.")
    camera: str
    subtask_index: int = Field(ge=-1, description="-1: no subtask (never written by annotate; reserved).")
    has_target: bool = Field(description="False: the target object was not found; the token mask is empty.")
    box: tuple[float, float, float, float] | None = Field(
        None, description="xyxy pixels in the stored frame."
    )
    score: float | None = None
    mask_height: int = Field(ge=0)
    mask_width: int = Field(ge=0)
    mask_rle: list[int] = Field(description="MaskRLE counts (empty list when there is no mask).")
    token_mask: bytes = Field(
        description="ceil(grid_h*grid_w/8) bytes, LSB-first bit order (numpy 'little')."
    )
    token_offset: int = Field(ge=0)
    token_count: int = Field(ge=0)


FRAME_ROWS_SCHEMA = pa.schema(
    [
        pa.field("episode_index", pa.int64(), nullable=False),
        pa.field("frame_index", pa.int64(), nullable=False),
        pa.field("index", pa.int64(), nullable=False),
        pa.field("camera", pa.string(), nullable=False),
        pa.field("subtask_index", pa.int32(), nullable=False),
        pa.field("has_target", pa.bool_(), nullable=False),
        pa.field("box", pa.list_(pa.float32(), 4), nullable=True),
        pa.field("score", pa.float32(), nullable=True),
        pa.field("mask_height", pa.int32(), nullable=False),
        pa.field("mask_width", pa.int32(), nullable=False),
        pa.field("mask_rle", pa.list_(pa.int32()), nullable=False),
        pa.field("token_mask", pa.binary(), nullable=False),
        pa.field("token_offset", pa.int64(), nullable=False),
        pa.field("token_count", pa.int32(), nullable=False),
    ]
)


class JournalEntry(_Model):
    """One line of `journal.jsonl`. An episode is done only when its `done` line, listing every file with
    its sha256, is in the journal; a `started` line without a `done` marks work a rerun redoes. A
    `rejected` line marks a done episode a reviewer rejected (`sam3d annotate --edits`): it stays in the
    store and is not trained on."""

    event: Literal["started", "done", "rejected"]
    episode_index: int = Field(ge=0)
    files: dict[str, str] = Field(
        default_factory=dict, description="Store-relative path -> sha256 (done only)."
    )
    frames: int = Field(0, ge=0)
    rows: int = Field(0, ge=0)
    tokens: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _done_has_files(self) -> JournalEntry:
        if self.event == "done" and not self.files:
            raise ValueError(f"journal: episode {self.episode_index} is done but lists no files")
        return self
