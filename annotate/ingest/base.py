"""The one interface every input format is read through: a `Source` yields `Episode`s lazily.

    from sam3d.annotate.ingest import open_source
    source = open_source("path/to/dataset_or_bag", mapping="m.toml")   # mapping only for bags / MCAP
    for ep in source.episodes():                  # one episode at a time, in order
        ep.state, ep.action                       # (T, S), (T, A) float32, already time-synced
        for rgb in ep.frames("observation.images.front"):   # H W 3 uint8 RGB, decoded on demand
            ...
    source.skipped                                # episodes left out by skip_bad_episodes, with reasons

An `Episode` holds only its small per-frame arrays; images are decoded when `frames()` is iterated, so a
consumer's memory is bounded by one episode's working set whatever the file's length. Frames come in the
dataset's stored orientation (no flips: LIBERO's LeRobot copies stay rotated as stored). An episode stays
readable after the source has moved on (`frames()` reopens what it needs), so episodes can be handed to
workers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sam3d.errors import UserError


class IngestError(UserError):
    """Bad input. The message names the file, topic, episode and message index where they are known;
    the CLI prints it and exits non-zero (`exit_code`)."""

    exit_code = 2

    def __init__(
        self,
        message: str,
        *,
        file: object = None,
        topic: str | None = None,
        episode: int | None = None,
        index: int | None = None,
    ):
        self.reason = message
        self.file = None if file is None else str(file)
        self.topic = topic
        self.episode = episode
        self.index = index
        where = [
            f"{name} {value}"
            for name, value in (
                ("file", self.file),
                ("topic", topic),
                ("episode", episode),
                ("message", index),
            )
            if value is not None
        ]
        super().__init__(("[" + ", ".join(where) + "] " if where else "") + message)

    def located(self, **kw: Any) -> IngestError:
        """The same error with missing location fields filled in (file, topic, episode, index)."""
        fields = {"file": self.file, "topic": self.topic, "episode": self.episode, "index": self.index}
        fields.update({k: v for k, v in kw.items() if fields.get(k) is None})
        return IngestError(self.reason, **fields)


@dataclass(frozen=True)
class Span:
    """A labelled frame range of an episode, found in the data itself (not inferred): a CALVIN language
    window, a LeRobot 0.6 `language_persistent` subtask, a change of task within an episode."""

    start: int  # first frame, inclusive
    end: int  # last frame, inclusive
    text: str
    kind: str  # "calvin_window" | "subtask" | "task"
    label: str | None = None  # e.g. CALVIN's task id ("rotate_red_block_right")


@dataclass(frozen=True)
class SkippedEpisode:
    """An episode left out because `skip_bad_episodes` was set, with the error that caused it."""

    episode_index: int
    reason: str
    file: str | None = None
    topic: str | None = None
    index: int | None = None

    @classmethod
    def from_error(cls, episode_index: int, err: IngestError) -> SkippedEpisode:
        return cls(episode_index, str(err), err.file, err.topic, err.index)


# (camera key, frame indices sorted ascending, repeats allowed) -> one H W 3 uint8 RGB array per index
FrameReader = Callable[[str, Sequence[int]], Iterator[np.ndarray]]
# (frame indices sorted ascending) -> {camera key: H W 3 uint8 RGB} per index, all cameras in one pass
FrameSetReader = Callable[[Sequence[int]], Iterator[dict[str, np.ndarray]]]


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode, time-synced onto one clock. Arrays are per frame `T`; images decode on demand."""

    episode_index: int
    instruction: str
    fps: float
    camera_keys: tuple[str, ...]
    state: np.ndarray  # (T, S) float32
    action: np.ndarray  # (T, A) float32
    timestamps: np.ndarray  # (T,) float64 seconds since the episode's first frame
    read_frames: FrameReader = field(repr=False)
    spans: tuple[Span, ...] = ()
    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None
    origin: str = ""  # where it came from (file or dataset root), for messages
    info: Mapping[str, Any] = field(default_factory=dict)  # provenance: sync counts, source episode, topics
    read_frame_sets: FrameSetReader | None = field(default=None, repr=False)  # optional one-pass reader

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    def frame_sets(self, indices: Sequence[int] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Yield `{camera: H W 3 uint8 RGB}` for each (ascending) index: every camera's frame together, in
        one pass over the data where the source supports it (bags, MCAP), else camera streams in step."""
        idx = self._check(list(range(self.length)) if indices is None else [int(i) for i in indices])
        if any(a > b for a, b in zip(idx, idx[1:], strict=False)):
            raise ValueError("frame_sets needs ascending indices")
        if self.read_frame_sets is not None:
            return self.read_frame_sets(idx)
        return self._in_step(idx)

    def _in_step(self, idx: list[int]) -> Iterator[dict[str, np.ndarray]]:
        streams = {cam: self.read_frames(cam, idx) for cam in self.camera_keys}
        for _ in idx:
            yield {cam: next(it) for cam, it in streams.items()}

    def _check(self, idx: list[int]) -> list[int]:
        if any(i < 0 or i >= self.length for i in idx):
            bad = next(i for i in idx if i < 0 or i >= self.length)
            raise IndexError(
                f"frame {bad} out of range for episode {self.episode_index} of length {self.length}"
            )
        return idx

    def frames(self, camera: str, indices: Sequence[int] | None = None) -> Iterator[np.ndarray]:
        """Yield `H W 3` uint8 RGB frames of `camera`, one per index (all frames when `indices` is None).
        Ascending indices stream with one decoder pass; any other order is served by decoding the
        distinct indices in order and holding them until their turn."""
        if camera not in self.camera_keys:
            raise KeyError(
                f"episode {self.episode_index} has no camera {camera!r}; cameras: {self.camera_keys}"
            )
        idx = self._check(list(range(self.length)) if indices is None else [int(i) for i in indices])
        if all(a <= b for a, b in zip(idx, idx[1:], strict=False)):
            return self.read_frames(camera, idx)
        return self._unordered(camera, idx)

    def _unordered(self, camera: str, idx: list[int]) -> Iterator[np.ndarray]:
        wanted = sorted(set(idx))
        decoded = dict(zip(wanted, self.read_frames(camera, wanted), strict=True))
        for i in idx:
            yield decoded[i]

    def frame(self, camera: str, index: int) -> np.ndarray:
        """One frame, `H W 3` uint8 RGB."""
        return next(iter(self.frames(camera, [index])))


@runtime_checkable
class Source(Protocol):
    """Anything that yields episodes. `episodes()` may be called more than once (each call starts over).
    With `skip_bad_episodes`, a bad episode is left out and recorded in `skipped` instead of raising."""

    origin: str
    skipped: list[SkippedEpisode]

    def episodes(self) -> Iterator[Episode]: ...


def check_finite(values: np.ndarray, what: str, **where: Any) -> None:
    """Raise an `IngestError` naming the first non-finite entry (row = message/frame index)."""
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise IngestError(
            f"{what} has a NaN or infinite value (row {row}: {values[row].tolist()})", index=row, **where
        )
