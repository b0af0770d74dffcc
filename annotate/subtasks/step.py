"""The subtasks annotation step: an episode in, its `EpisodeSubtasks` record out.

`SubtaskStep.subtasks(episode)` is the step on its own (the `sam3d subtasks` command, tests);
`run(work)` is the same over the pipeline's work item, counting the LLM answers it asked for.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from sam3d.annotate.pipeline.step import EpisodeWork, StepOutput, step_record
from sam3d.annotate.subtasks.decompose import Decomposer, Decomposition, RuleDecomposer
from sam3d.annotate.subtasks.kinds import subtask_kind
from sam3d.annotate.subtasks.temporal import (
    Assignment,
    AssignmentConfig,
    assign_frames,
    gripper_channel,
    gripper_closed,
    tile_spans,
    to_subtasks,
)
from sam3d.schemas.manifest import StepRecord
from sam3d.schemas.records import EpisodeSubtasks, Subtask, SubtaskSpec


class SpanLike(Protocol):
    start: int  # first frame, inclusive
    end: int  # last frame, inclusive
    text: str


class SubtaskEpisode(Protocol):
    """What the step reads of an episode (`sam3d.annotate.ingest.Episode` has all of it)."""

    episode_index: int
    instruction: str
    state: np.ndarray  # (T, S)
    action: np.ndarray  # (T, A)

    @property
    def length(self) -> int: ...


@dataclass(frozen=True)
class EpisodeInput:
    """A minimal `SubtaskEpisode` for callers that hold bare arrays (tests, the LeRobot reader)."""

    episode_index: int
    instruction: str
    state: np.ndarray | None
    action: np.ndarray | None
    length: int
    spans: tuple[Any, ...] = ()
    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None


def gripper_index(names: Sequence[str] | None, default: int = -1) -> int:
    """The dimension whose name mentions the gripper ("gripper", "grip", "gripper_position"), else `default`."""
    for i, n in enumerate(names or ()):
        if "grip" in str(n).lower():
            return i
    return default


def _gripper_channel(
    arr: np.ndarray | None, names: Sequence[str] | None, config: AssignmentConfig
) -> np.ndarray | None:
    idx = config.gripper_index if config.gripper_index is not None else gripper_index(names)
    return gripper_channel(arr, idx)


@dataclass(frozen=True)
class SubtaskStep:
    """Decompose the episode's instruction, then assign every frame to a subtask.

    Dataset spans (>= 2 of them: CALVIN windows, LeRobot 0.6 subtask rows) take precedence: each span's own
    text is decomposed and the span's frames go to its subtasks. Decompositions are memoised per instruction,
    except for a decomposer that sees the frames (a VLM): it gets the episode and every episode is its own.
    A subtask without a kind gets the one its text implies (`kinds.subtask_kind`); the frame assignment gets
    the whole state (finger width, hand motion) and the VLM's spans when there are some.
    """

    name: ClassVar[str] = "subtasks"
    # "1+2": the pipeline's step version and the stage's, as stores and step caches recorded them while
    # they were two classes ("+2": subtask kinds, the aligned assignment, boundary evidence).
    version: ClassVar[str] = "1+2"
    needs: ClassVar[tuple[str, ...]] = ()
    cached: ClassVar[bool] = True
    decomposer: Decomposer = field(default_factory=RuleDecomposer)
    assignment: AssignmentConfig = field(default_factory=AssignmentConfig)
    model_id: str = "rules"  # the manifest's model id: "rules", "openai:MODEL", "local:PATH"
    _memo: dict[str, Decomposition] = field(default_factory=dict, init=False, repr=False, compare=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_memo", "_lock")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "_memo", {})
        object.__setattr__(self, "_lock", threading.Lock())

    def config(self) -> dict[str, Any]:
        """The step's settings, as recorded in the manifest's StepRecord."""
        return {"decomposer": self.decomposer.describe(), "assignment": dataclasses.asdict(self.assignment)}

    def record(self) -> StepRecord:
        return step_record(self, [self.model_id])

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        return self._decompose(instruction, episode)[0]

    def _decompose(self, instruction: str, episode: Any = None) -> tuple[Decomposition, int]:
        """(the decomposition, LLM answers asked for it: none when memoised or answered from the disk
        cache)."""
        key = instruction.strip()
        if getattr(self.decomposer, "sees_frames", False):
            d = self.decomposer.decompose(key, episode=episode)
            return d, 0 if d.cached else len(d.attempts)
        with self._lock:
            hit = self._memo.get(key)
        if hit is not None:
            return hit, 0
        hit = self.decomposer.decompose(key)
        with self._lock:
            self._memo[key] = hit
        return hit, 0 if hit.cached else len(hit.attempts)

    def subtasks(self, episode: SubtaskEpisode) -> EpisodeSubtasks:
        return self._subtasks(episode)[0]

    def run(self, work: EpisodeWork) -> StepOutput:
        t0 = time.perf_counter()
        value, answers = self._subtasks(work.episode)
        return StepOutput(value, {"llm": answers}, {"llm": time.perf_counter() - t0})

    def dump(self, value: EpisodeSubtasks) -> Any:
        return value.model_dump(mode="json")

    def load(self, obj: Any) -> EpisodeSubtasks:
        return EpisodeSubtasks.model_validate(obj)

    def _subtasks(self, episode: SubtaskEpisode) -> tuple[EpisodeSubtasks, int]:
        length = int(episode.length)
        if length < 1:
            raise ValueError(f"episode {episode.episode_index} has no frames")
        state, action, full, names = self._signals(episode)
        spans = [s for s in (getattr(episode, "spans", None) or ()) if getattr(s, "text", "").strip()]
        if len(spans) >= 2:
            return self._from_spans(episode, spans, state, action, full, names)
        d, answers = self._decompose(episode.instruction, episode)
        return self._assigned(episode, d, state, action, full, names), answers

    def with_subtasks(
        self, episode: SubtaskEpisode, specs: Sequence[SubtaskSpec], backend: str
    ) -> EpisodeSubtasks:
        """The episode's frames assigned to these subtasks (a reviewer's, from an edits file) instead of
        the decomposer's, as the step assigns its own."""
        d = Decomposition(tuple(specs), backend=backend, instruction=", then ".join(s.text for s in specs))
        return self._assigned(episode, d, *self._signals(episode))

    def _signals(self, episode: SubtaskEpisode) -> tuple:
        """(gripper state channel, gripper action channel, whole state, its names) of the episode."""
        cfg = self.assignment
        full, names = _full_state(episode, int(episode.length))
        state = _gripper_channel(getattr(episode, "state", None), getattr(episode, "state_names", None), cfg)
        action = _gripper_channel(
            getattr(episode, "action", None), getattr(episode, "action_names", None), cfg
        )
        return state, action, full, names

    def _assigned(
        self, episode: SubtaskEpisode, d: Decomposition, state, action, full, names
    ) -> EpisodeSubtasks:
        length, cfg = int(episode.length), self.assignment
        specs = with_kinds(d.subtasks)
        notes = [d.note] if d.note else []
        vlm = getattr(d, "spans", None)
        if len(specs) > length:
            notes.append(f"{len(specs)} subtasks for {length} frames: kept the first {length}")
            specs = specs[:length]
            vlm = None if vlm is None else tuple(vlm)[:length]
        a = assign_frames(
            len(specs),
            length,
            state=state,
            action=action,
            config=cfg,
            kinds=[s.kind for s in specs],
            vlm_spans=vlm,
            state_full=full,
            state_names=names,
        )
        if a.note:
            notes.append(a.note)
        instruction, source = _instructions(episode.instruction, d)
        return EpisodeSubtasks(
            episode_index=episode.episode_index,
            instruction=instruction,
            source_instruction=source,
            length=length,
            subtasks=to_subtasks(specs, a),
            backend=d.backend,
            assignment=a.method,
            boundaries=list(a.evidence) if len(specs) > 1 else [],
            note="; ".join(notes) or None,
        )

    def _from_spans(
        self, episode: SubtaskEpisode, spans: list, state, action, full, names
    ) -> tuple[EpisodeSubtasks, int]:
        length = int(episode.length)
        ordered = sorted(spans, key=lambda s: int(s.start))
        tiled = tile_spans([(int(s.start), int(s.end)) for s in ordered], length)
        # tile_spans merges spans that start on the same frame; keep the first text of each start.
        texts: dict[int, str] = {}
        for i, s in enumerate(ordered):
            texts.setdefault(0 if i == 0 else min(max(0, int(s.start)), length - 1), s.text)
        # Closed flags over the whole episode: a span that starts with the hand closed would read its own
        # polarity backwards.
        state, action = (_closed_flags(x, length, self.assignment) for x in (state, action))
        inner_cfg = dataclasses.replace(self.assignment, polarity="closed_high")
        subtasks: list[Subtask] = []
        backends, notes, answers, evidence = [], [], 0, []
        for start, end in tiled:
            d, asked = self._decompose(texts[start], episode)
            answers += asked
            backends.append(d.backend)
            if d.note:
                notes.append(d.note)
            n = min(len(d.subtasks), end - start + 1)
            sl = slice(start, end + 1)
            specs = with_kinds(d.subtasks)[:n]
            inner = assign_frames(
                n,
                end - start + 1,
                state=None if state is None else state[sl],
                action=None if action is None else action[sl],
                config=inner_cfg,
                kinds=[s.kind for s in specs],
                state_full=None if full is None else full[sl],
                state_names=names,
            )
            if inner.note and n > 1:
                notes.append(f"span {start}-{end}: {inner.note}")
            shifted = Assignment(tuple((a + start, b + start) for a, b in inner.spans), inner.method)
            if subtasks:
                evidence.append("dataset")
            evidence.extend(inner.evidence)
            subtasks.extend(to_subtasks(specs, shifted))
        backend = next((b for b in backends if b.endswith("+rules-fallback")), backends[0])
        record = EpisodeSubtasks(
            episode_index=episode.episode_index,
            instruction=episode.instruction,
            length=length,
            subtasks=subtasks,
            backend=backend,
            assignment="dataset_spans",
            boundaries=evidence,
            note="; ".join(notes) or None,
        )
        return record, answers


def with_kinds(specs: Sequence[SubtaskSpec]) -> list[SubtaskSpec]:
    """The specs, each with a kind: the decomposer's, else the one its text implies (None: either)."""
    return [
        s if s.kind is not None else s.model_copy(update={"kind": subtask_kind(s.text, s.target)})
        for s in specs
    ]


def _closed_flags(channel: np.ndarray | None, length: int, cfg: AssignmentConfig) -> np.ndarray | None:
    """A gripper channel as 0/1 closed flags read over the whole episode (unchanged if it cannot be)."""
    if channel is None or np.ndim(channel) != 1 or np.shape(channel)[0] != length:
        return channel
    return gripper_closed(channel, cfg.polarity, cfg.min_hold).astype(np.float32)


def _full_state(episode: Any, length: int) -> tuple[np.ndarray | None, tuple[str, ...] | None]:
    """The episode's whole `(T, S)` state and its names, when it has one of the right length."""
    st = getattr(episode, "state", None)
    if st is None or np.ndim(st) != 2 or np.shape(st)[0] != length:
        return None, None
    names = getattr(episode, "state_names", None)
    names = tuple(str(n) for n in names) if names is not None and len(names) == np.shape(st)[1] else None
    return np.asarray(st), names


def _instructions(own: str, d: Decomposition) -> tuple[str, str | None]:
    """(the instruction decomposed, the episode's own when an override replaced it)."""
    effective = getattr(d, "instruction", None)
    if effective is None or effective == own:
        return own, None
    return effective, own
