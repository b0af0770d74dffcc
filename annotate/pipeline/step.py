"""The one step abstraction: what every annotation step is, and the one work item it runs over.

A step is a frozen dataclass in its stage's folder (`sam3d.annotate.subtasks.step.SubtaskStep`,
`sam3d.annotate.grounding.step.GroundingStep`, `sam3d.annotate.teacher.step.TeacherStep`) with its model
injected, `name` and `version` class attributes, the settings the manifest records (`config()`,
`record()`), and one method over an episode, `run(work) -> StepOutput`. A cached step also says how its
output becomes JSON (`dump`/`load`) and which part of its config keys the cache (`cache_config`).
`build.build_steps` makes the list of steps the pipeline runs; nothing here imports an executor's engine.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from sam3d.schemas.manifest import StepRecord, config_hash

KINDS = ("llm", "detector", "segmenter", "teacher")  # model kinds the summary counts calls of


@dataclass
class EpisodeWork:
    """One episode in flight: the source's episode (small arrays), its decoded frames, and the outputs of
    the steps that ran before, by step name."""

    episode: Any  # annotate.ingest.Episode
    frames: Mapping[str, np.ndarray]  # camera -> `T H W 3` uint8 RGB
    cameras: tuple[str, ...]
    index_start: int  # LeRobot's global index of frame 0
    outputs: dict[str, Any] = field(default_factory=dict)
    # An edited episode re-annotated (`annotate --edits`): its subtasks, grounding and rows as the store
    # had them (`annotate.review.apply.Previous`), for the steps to take what the edit left as it was.
    previous: Any = None

    @property
    def episode_index(self) -> int:
        return int(self.episode.episode_index)


@dataclass(frozen=True)
class StepOutput:
    value: Any
    # model kind -> invocations (a batch counts once per frame in it), and -> wall seconds
    calls: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Previous:
    """An edited episode as the store has it before `annotate --edits` re-annotates it."""

    subtasks: Any  # schemas.records.EpisodeSubtasks
    rows: list[dict[str, Any]]  # the store's frame rows, (frame, camera) order
    tokens: list[np.ndarray] | None  # per row, its stored targets (None: not to be reused, e.g. int8)
    grounding: Any = None  # the grounding step's output for `subtasks` (from the step cache), if kept


class Step(Protocol):
    name: ClassVar[str]
    # As the manifest records it and the step cache's folder names it: changing it invalidates both.
    version: ClassVar[str]
    needs: ClassVar[tuple[str, ...]]  # steps whose outputs `run` reads
    cached: ClassVar[bool]  # cached steps also have dump(value), load(obj) and cache_config()

    def config(self) -> dict[str, Any]:
        """The step's settings as the manifest records them (hashed into `record().config_hash`)."""
        ...

    def record(self) -> StepRecord: ...

    def run(self, work: EpisodeWork) -> StepOutput: ...


def step_record(
    step: Step, model_ids: Iterable[str], weight_hashes: Mapping[str, str] | None = None
) -> StepRecord:
    """A step's line in the manifest (`Manifest.steps`)."""
    cfg = step.config()
    return StepRecord(
        name=step.name,
        version=step.version,
        config=cfg,
        config_hash=config_hash(cfg),
        model_ids=list(model_ids),
        weight_hashes=dict(weight_hashes or {}),
    )


def step_key(step: Step) -> str:
    """The cache folder of a step: name, version and the hash of the config and weights its outputs
    depend on."""
    rec = step.record()
    cfg = step.cache_config() if hasattr(step, "cache_config") else rec.config
    return f"{step.name}-v{rec.version}-{config_hash({'config': cfg, 'weights': rec.weight_hashes})}"
