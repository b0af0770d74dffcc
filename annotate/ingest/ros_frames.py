"""Frames of a bag / MCAP episode, decoded on demand: each read reopens the recording and makes one pass over
the episode's log-time window, so an `Episode` stays readable (and picklable) after its source moved on."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.images import decode_image_message
from sam3d.annotate.ingest.message_log import MessageLog
from sam3d.annotate.ingest.messages import open_log


@dataclass(frozen=True)
class WindowFrames:
    """The camera messages of one episode: `frames` is its `Episode.read_frames`, `frame_sets` its
    `read_frame_sets`."""

    rec: tuple[Path, ...]  # the recording's files
    cams: dict[str, str]  # camera key -> topic
    window: tuple[int, int | None]  # log-time [start, stop) of the episode; None: to the end
    frame_index: dict[str, np.ndarray]  # camera key -> message ordinal within the window, per frame
    shapes: dict[str, tuple[int, ...]]  # camera key -> the frame shape the episode was read with
    episode: int

    def frames(self, camera: str, indices: Sequence[int]) -> Iterator[np.ndarray]:
        """Decode the frames `indices` of `camera`: one pass over the episode's window of that topic."""
        topic = self.cams[camera]
        wanted = self.frame_index[camera][list(indices)]  # message ordinal within the window, non-decreasing
        pos, n = 0, len(wanted)
        if not n:
            return
        with open_log(self.rec) as log:
            for ordinal, (_, _, raw) in enumerate(log.raw([topic], *self.window)):
                if ordinal < wanted[pos]:
                    continue
                img = self._decode(log, topic, raw, self.shapes[camera], ordinal)
                for frame in _repeats(img, wanted, pos, ordinal):
                    yield frame
                    pos += 1
                if pos == n:
                    return
        raise IngestError(
            f"camera has fewer messages than when the episode was read ({pos} of {n} frames)",
            file=self.rec[0],
            topic=topic,
            episode=self.episode,
        )

    def frame_sets(self, indices: Sequence[int]) -> Iterator[dict[str, np.ndarray]]:
        """Every camera's frames `indices` in one time-ordered pass over the window (one open, one read of
        each chunk); a camera ahead of the others is held only until the others catch up."""
        cams = self.cams
        n = len(indices)
        if not n:
            return
        by_topic = {t: k for k, t in cams.items()}
        wanted = {k: self.frame_index[k][list(indices)] for k in cams}
        filled = dict.fromkeys(cams, 0)  # positions of `indices` decoded so far, per camera
        seen = dict.fromkeys(cams, 0)  # messages of each camera passed so far (the ordinal of the next one)
        ready: dict[str, deque] = {k: deque() for k in cams}
        emitted = 0
        with open_log(self.rec) as log:
            for topic, _, raw in log.raw(list(cams.values()), *self.window):
                key = by_topic[topic]
                ordinal = seen[key]
                seen[key] += 1
                pos = filled[key]
                if pos == n or wanted[key][pos] != ordinal:
                    continue
                img = self._decode(log, topic, raw, self.shapes[key], ordinal)
                copies = list(_repeats(img, wanted[key], pos, ordinal))
                ready[key].extend(copies)
                filled[key] = pos + len(copies)
                while all(ready[k] for k in cams):
                    yield {k: ready[k].popleft() for k in cams}
                    emitted += 1
                    if emitted == n:
                        return
        short = [cams[k] for k in cams if filled[k] < n]
        raise IngestError(
            f"cameras have fewer messages than when the episode was read: {short}",
            file=self.rec[0],
            episode=self.episode,
        )

    def _decode(self, log: MessageLog, topic: str, raw, shape: tuple[int, ...], ordinal: int) -> np.ndarray:
        """Decode one camera message, located (file, topic, episode, message index) on failure; the frame
        size must stay the one the episode was read with."""
        try:
            img = decode_image_message(log.decode(topic, raw), topic=topic)
        except IngestError as err:
            raise err.located(file=log.name, episode=self.episode, index=ordinal) from None
        if img.shape != shape:
            raise IngestError(
                f"frame size changes within the episode: {img.shape} after {shape}",
                file=log.name,
                topic=topic,
                episode=self.episode,
                index=ordinal,
            )
        return img


def _repeats(img: np.ndarray, wanted: np.ndarray, pos: int, ordinal: int) -> Iterator[np.ndarray]:
    """The frame of message `ordinal` once for each position from `pos` on that asks for it (repeated
    indices): the decoded array first, then copies, so no two frames share memory."""
    first = True
    while pos < len(wanted) and wanted[pos] == ordinal:
        yield img if first else img.copy()
        first = False
        pos += 1
