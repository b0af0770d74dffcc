"""ROS 1 / ROS 2 bags and MCAP files as a `Source`, driven by a mapping file (see `mapping.py`).

A path is one recording (a `.bag`, a bare `.db3` / `.mcap`, a ROS 2 bag folder, split files included) or a
folder of recordings: with `split = "file"` each is one episode, otherwise they are merged in time and cut
by marker or gap. Each episode is read in one pass for its timestamps, state, action and instruction;
images are decoded later, when `Episode.frames()` is iterated, by a fresh read of the episode's window
(`ros_frames.py`). The mapped fields of a message are read by `fields.py`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, check_finite
from sam3d.annotate.ingest.fields import header_stamp_ns, text_of, vector_of
from sam3d.annotate.ingest.images import decode_image_message
from sam3d.annotate.ingest.mapping import Mapping, VectorMap
from sam3d.annotate.ingest.message_log import MessageLog
from sam3d.annotate.ingest.messages import is_bag_path, open_log
from sam3d.annotate.ingest.ros_frames import WindowFrames
from sam3d.annotate.ingest.sync import check_monotonic, median_rate, reconcile, synchronise


@dataclass
class _Stream:
    log_ns: list[int] = field(default_factory=list)
    header_ns: list[int | None] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def header(self) -> np.ndarray | None:
        if not self.header_ns or any(h is None for h in self.header_ns):
            return None
        return np.asarray(self.header_ns, np.int64)


class RosSource:
    """Bags / MCAP through a `Mapping`. `episodes()` is lazy; `skipped` lists what `skip_bad_episodes`
    left out."""

    def __init__(self, path: str | Path, mapping: Mapping, skip_bad_episodes: bool = False):
        self.path = Path(path)
        self.mapping = mapping
        self.skip_bad_episodes = skip_bad_episodes
        self.origin = str(self.path)
        self.skipped: list[SkippedEpisode] = []
        self.recordings = self._recordings()
        self._fps: int | None = mapping.sync.fps

    def _recordings(self) -> list[list[Path]]:
        p = self.path
        if not p.exists():
            raise IngestError("no such file or folder", file=p)
        if p.is_file() or (p / "metadata.yaml").exists():
            return [[p]]
        children = sorted(c for c in p.iterdir() if is_bag_path(c))
        if not children:
            raise IngestError(
                "folder holds no bag or MCAP file (.bag, .db3, .mcap, ROS 2 bag folder)", file=p
            )
        if self.mapping.episodes.split == "file":
            return [[c] for c in children]
        return [children]

    def episodes(self) -> Iterator[Episode]:
        self.skipped = []
        index = 0
        per_file = self.mapping.episodes.split == "file"
        for rec in self.recordings:
            try:
                log = open_log(rec)
            except IngestError as err:
                if not (self.skip_bad_episodes and per_file):
                    raise
                self.skipped.append(SkippedEpisode.from_error(index, err.located(episode=index)))
                index += 1
                continue
            with log:
                try:
                    log.require(self.mapping.topics())
                    windows = self._windows(log)
                except IngestError as err:
                    if not (self.skip_bad_episodes and per_file):
                        raise err.located(file=log.name) from None
                    self.skipped.append(
                        SkippedEpisode.from_error(index, err.located(file=log.name, episode=index))
                    )
                    index += 1
                    continue
                carried = None  # an instruction persists into the next episodes until a new one is published
                for window in windows:
                    try:
                        ep, carried = self._episode(log, rec, window, index, carried)
                    except IngestError as err:
                        err = err.located(file=log.name, episode=index)
                        if not self.skip_bad_episodes:
                            raise err from None
                        self.skipped.append(SkippedEpisode.from_error(index, err))
                    else:
                        yield ep
                    index += 1

    # -- episode boundaries

    def _windows(self, log: MessageLog) -> list[tuple[int, int | None]]:
        """Log-time windows [start, stop) of the episodes of one recording; the last one is open-ended (None),
        so in a truncated file it is the one that runs into the cut."""
        split = self.mapping.episodes
        end = None
        if split.split == "file":
            return [(log.start_ns, end)]
        if split.split == "marker":
            times = self._times(log, split.marker_topic)
            if not times.size:
                raise IngestError(
                    "the marker topic has no messages" + _unread_hint(log, split.marker_topic),
                    topic=split.marker_topic,
                )
            starts = list(times)
            stops = [int(t) for t in starts[1:]] + [end]
            return [(int(a), b) for a, b in zip(starts, stops, strict=True) if b is None or b > a]
        clock_topic = self._topic_of(self.mapping.clock_key)
        times = self._times(log, clock_topic)
        if not times.size:
            raise IngestError(
                "the clock camera has no messages" + _unread_hint(log, clock_topic), topic=clock_topic
            )
        gap = round(split.gap_s * 1e9)
        cuts = np.flatnonzero(np.diff(times) > gap)
        # Cut halfway through each silence, so messages just before a group's first frame (an
        # instruction, a first state) belong to that group's episode.
        bounds = [log.start_ns] + [int((times[i] + times[i + 1]) // 2) for i in cuts] + [end]
        return [(a, b) for a, b in zip(bounds, bounds[1:], strict=False)]

    @staticmethod
    def _times(log: MessageLog, topic: str) -> np.ndarray:
        try:
            return np.fromiter((t for _, t, _ in log.raw([topic])), np.int64)
        except IngestError as err:
            if log.truncated_at_ns is None:
                raise
            # A truncated file: boundaries from what precedes the cut (the episode that runs into the
            # cut fails when it is read).
            times = []
            try:
                for _, t, _ in log.raw([topic], stop_ns=log.truncated_at_ns + 1):
                    times.append(t)
            except IngestError:
                raise err from None
            return np.asarray(times, np.int64)

    def _topic_of(self, key: str) -> str:
        return next(c.topic for c in self.mapping.cameras if c.key == key)

    # -- one episode

    def _episode(
        self, log: MessageLog, rec: Sequence[Path], window: tuple[int, int], index: int, carried: str | None
    ) -> tuple[Episode, str | None]:
        m = self.mapping
        cams = {c.key: c.topic for c in m.cameras}
        topics = list(
            dict.fromkeys(
                [*cams.values(), m.state.topic, m.action.topic]
                + ([m.instruction.topic] if m.instruction.topic else [])
            )
        )
        streams = {t: _Stream() for t in topics}
        shapes: dict[str, tuple[int, ...]] = {}
        instructions: list[tuple[int, str]] = []
        cam_topics = set(cams.values())
        for msg in log.messages(topics, *window):
            s = streams[msg.topic]
            i = len(s.log_ns)
            try:
                if msg.topic in cam_topics:
                    if (
                        msg.topic not in shapes
                    ):  # decode the first frame: checks the encoding, gives the shape
                        shapes[msg.topic] = decode_image_message(msg.data, topic=msg.topic).shape
                    s.header_ns.append(header_stamp_ns(msg.data))
                elif msg.topic == m.instruction.topic:
                    instructions.append((msg.log_ns, text_of(msg.data, m.instruction.field)))
                    continue
                if msg.topic in (m.state.topic, m.action.topic):
                    spec = m.state if msg.topic == m.state.topic else m.action
                    s.values.append(vector_of(msg.data, spec, log.topics[msg.topic].msgtype))
                    if msg.topic not in cam_topics:
                        s.header_ns.append(header_stamp_ns(msg.data))
            except IngestError as err:
                raise err.located(topic=msg.topic, index=i) from None
            s.log_ns.append(msg.log_ns)

        data_topics = [t for t in topics if t != m.instruction.topic]
        for t in data_topics:
            if not streams[t].log_ns:
                raise IngestError(
                    "no messages in this episode (zero-length episode or missing stream)"
                    + (_unread_hint(log, t) if window == (log.start_ns, None) else ""),
                    topic=t,
                )
        vectors = {}
        for role, spec in (("state", m.state), ("action", m.action)):
            vals = streams[spec.topic].values
            dims = {v.shape[0] for v in vals}
            if len(dims) > 1:
                i = next(k for k, v in enumerate(vals) if v.shape[0] != vals[0].shape[0])
                raise IngestError(
                    f"{role} vector length changes from {vals[0].shape[0]} to {vals[i].shape[0]}",
                    topic=spec.topic,
                    index=i,
                )
            arr = np.stack(vals)
            check_finite(arr, role, topic=spec.topic)
            vectors[role] = arr

        chosen = reconcile(
            {t: (streams[t].header(), np.asarray(streams[t].log_ns, np.int64)) for t in data_topics},
            m.sync.stamps,
        )
        times = {t: c[0] for t, c in chosen.items()}
        for t, ts in times.items():
            check_monotonic(ts, t)

        clock = cams[m.clock_key]
        if self._fps is None:
            try:
                self._fps = int(round(median_rate(times[clock])))
            except IngestError as err:
                raise err.located(topic=clock) from None
        fps = self._fps
        res = synchronise(times, clock, fps, m.sync.strategy, m.sync.tolerance_s)
        if not len(res.ticks_ns):
            raise IngestError(
                f"zero-length episode: none of its {res.n_ticks} clock ticks has every stream within "
                f"tolerance (drops by topic: {res.dropped_by})"
            )

        first_tick = int(res.ticks_ns[0])
        instruction = None
        before = [txt for t, txt in instructions if t <= first_tick]
        if before:
            instruction = before[-1]
        elif instructions:
            instruction = instructions[0][1]
        instruction = instruction or carried or m.instruction.text
        if instruction is None:
            raise IngestError(
                "no instruction in this episode and no fallback `text` in the mapping",
                topic=m.instruction.topic,
            )
        carried_next = instructions[-1][1] if instructions else carried

        state_names = tuple(m.state.names) if m.state.names else self._names(log, m.state, vectors["state"])
        action_names = tuple(m.action.names) if m.action.names else None
        frames = WindowFrames(
            tuple(rec),
            cams,
            window,
            {key: res.indices[topic] for key, topic in cams.items()},
            {k: shapes[t] for k, t in cams.items()},
            index,
        )
        info = {
            "source_files": [str(p) for p in rec],
            "window_ns": [int(window[0]), None if window[1] is None else int(window[1])],
            "first_tick_ns": first_tick,
            "clock_topic": clock,
            "ticks": res.n_ticks,
            "dropped_ticks": res.dropped,
            "dropped_by_topic": res.dropped_by,
            "stamps": {t: c[1] for t, c in chosen.items()},
            "frame_shapes": {k: tuple(int(x) for x in shapes[t]) for k, t in cams.items()},
            "notes": list(log.notes),
        }
        ep = Episode(
            episode_index=index,
            instruction=instruction,
            fps=float(fps),
            camera_keys=tuple(cams),
            state=vectors["state"][res.indices[m.state.topic]].astype(np.float32),
            action=vectors["action"][res.indices[m.action.topic]].astype(np.float32),
            timestamps=(res.ticks_ns - first_tick) / 1e9,
            read_frames=frames.frames,
            read_frame_sets=frames.frame_sets,
            state_names=state_names,
            action_names=action_names,
            origin=log.name,
            info=info,
        )
        return ep, carried_next

    def _names(self, log: MessageLog, spec: VectorMap, values: np.ndarray) -> tuple[str, ...] | None:
        """Joint names of a JointState state (from its first message), when they label the vector."""
        if spec.field not in (None, "position") or spec.fields:
            return None
        for msg in log.messages([spec.topic]):
            names = (
                getattr(msg.data, "name", None) if not isinstance(msg.data, dict) else msg.data.get("name")
            )
            if names is not None and len(names) == values.shape[1]:
                return tuple(str(n) for n in names)
            return None
        return None


def _unread_hint(log: MessageLog, topic: str) -> str:
    """Why a topic the index counts messages on yields none (never a silent empty episode)."""
    n = log.topics[topic].count if topic in log.topics else 0
    if not n:
        return ""
    return (
        f"; the file's index counts {n} messages on it but none could be read (a ROS 2 metadata.yaml "
        "whose QoS disagrees with the storage does this in a compressed bag: decompress it and retry)"
    )
