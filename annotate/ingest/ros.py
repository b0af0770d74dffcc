"""ROS 1 / ROS 2 bags and MCAP files as a `Source`, driven by a mapping file (see `mapping.py`).

A path is one recording (a `.bag`, a bare `.db3` / `.mcap`, a ROS 2 bag folder, split files included) or a
folder of recordings: with `split = "file"` each is one episode, otherwise they are merged in time and cut
by marker or gap. Each episode is read in one pass for its timestamps, state, action and instruction;
images are decoded later, when `Episode.frames()` is iterated, by a fresh read of the episode's window.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, check_finite
from sam3d.annotate.ingest.images import decode_image_message
from sam3d.annotate.ingest.mapping import Mapping, VectorMap
from sam3d.annotate.ingest.messages import MessageLog, is_bag_path, open_log
from sam3d.annotate.ingest.sync import check_monotonic, median_rate, reconcile, synchronise

# ------------------------------------------------------------------------------------ message fields


def get_path(msg: Any, path: str) -> Any:
    """`a.b.c` on message objects, protobuf messages and JSON dicts; over a list, applied to each item."""
    value = msg
    for part in path.split("."):
        if isinstance(value, (list, tuple)) and value and not isinstance(value[0], (int, float)):
            value = [_attr(v, part, path) for v in value]
        else:
            value = _attr(value, part, path)
    return value


def _attr(obj: Any, name: str, path: str) -> Any:
    if isinstance(obj, dict):
        if name not in obj:
            raise IngestError(f"message has no field {path!r} (keys: {sorted(obj)})")
        return obj[name]
    if not hasattr(obj, name):
        fields = [f for f in dir(obj) if not f.startswith("_")][:20]
        raise IngestError(f"message has no field {path!r} (fields: {fields})")
    return getattr(obj, name)


def default_vector_field(msgtype: str, msg: Any) -> str:
    if msgtype.endswith("JointState") or msgtype.endswith("JointStates"):
        return "position" if not msgtype.startswith("foxglove") else "joints.position"
    if msgtype.endswith("MultiArray"):
        return "data"
    if isinstance(msg, dict):
        for name in ("position", "data", "values"):
            if name in msg:
                return name
    raise IngestError(
        f"no default field for message type {msgtype!r}: set `field` or `fields` in the mapping"
    )


def vector_of(msg: Any, spec: VectorMap, msgtype: str) -> np.ndarray:
    """The mapped number vector of one message, float64 (reordered by joint `names` when given)."""
    if spec.names and spec.field is None and spec.fields is None and _has(msg, "name"):
        names = list(get_path(msg, "name"))
        values = np.asarray(get_path(msg, "position"), np.float64).reshape(-1)
        try:
            return values[[names.index(n) for n in spec.names]]
        except ValueError:
            missing = [n for n in spec.names if n not in names]
            raise IngestError(f"joint names {missing} not in the message's names {names}") from None
    paths = spec.fields or [spec.field or default_vector_field(msgtype, msg)]
    parts = [np.asarray(get_path(msg, p), np.float64).reshape(-1) for p in paths]
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def _has(msg: Any, name: str) -> bool:
    return name in msg if isinstance(msg, dict) else hasattr(msg, name)


def header_stamp_ns(msg: Any) -> int | None:
    """The header / timestamp field in ns (ROS `header.stamp`, foxglove `timestamp`), None without one."""
    if isinstance(msg, dict):
        ts = msg.get("timestamp") or (msg.get("header") or {}).get("stamp")
        if isinstance(ts, dict):
            return int(ts.get("sec", 0)) * 10**9 + int(ts.get("nsec", ts.get("nanosec", 0)))
        return None
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None) if header is not None else None
    if stamp is not None:
        return int(stamp.sec) * 10**9 + int(stamp.nanosec)
    ts = getattr(msg, "timestamp", None)
    if ts is not None and hasattr(ts, "seconds"):
        return int(ts.seconds) * 10**9 + int(ts.nanos)
    return None


def text_of(msg: Any, field_path: str | None) -> str:
    if field_path:
        return str(get_path(msg, field_path))
    for name in ("data", "text"):
        if _has(msg, name):
            return str(get_path(msg, name))
    raise IngestError("instruction message has no `data` or `text` field: set instruction.field")


# -------------------------------------------------------------------------------------------- source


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
        frame_index = {key: res.indices[topic] for key, topic in cams.items()}
        set_reader = partial(
            _read_frame_sets,
            tuple(rec),
            cams,
            window,
            frame_index,
            {k: shapes[t] for k, t in cams.items()},
            index,
        )
        reader = partial(
            _read_frames,
            tuple(rec),
            cams,
            window,
            frame_index,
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
            read_frames=reader,
            read_frame_sets=set_reader,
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


def _read_frames(
    rec: tuple[Path, ...],
    cams: dict[str, str],
    window: tuple[int, int],
    frame_index: dict[str, np.ndarray],
    shapes: dict[str, tuple[int, ...]],
    episode: int,
    camera: str,
    indices: Sequence[int],
) -> Iterator[np.ndarray]:
    """Decode the frames `indices` of `camera`: one pass over the episode's window of that topic."""
    topic = cams[camera]
    wanted = frame_index[camera][list(indices)]  # message ordinal within the window, non-decreasing
    pos, n = 0, len(wanted)
    if not n:
        return
    with open_log(rec) as log:
        for ordinal, (_, _, raw) in enumerate(log.raw([topic], *window)):
            if ordinal < wanted[pos]:
                continue
            img = _decode_frame(log, topic, raw, shapes[camera], episode, ordinal)
            first = True
            while pos < n and wanted[pos] == ordinal:
                yield img if first else img.copy()
                first = False
                pos += 1
            if pos == n:
                return
    raise IngestError(
        f"camera has fewer messages than when the episode was read ({pos} of {n} frames)",
        file=rec[0],
        topic=topic,
        episode=episode,
    )


def _decode_frame(log, topic: str, raw, shape: tuple[int, ...], episode: int, ordinal: int) -> np.ndarray:
    """Decode one camera message, located (file, topic, episode, message index) on failure; the frame size
    must stay the one the episode was read with."""
    try:
        img = decode_image_message(log.decode(topic, raw), topic=topic)
    except IngestError as err:
        raise err.located(file=log.name, episode=episode, index=ordinal) from None
    if img.shape != shape:
        raise IngestError(
            f"frame size changes within the episode: {img.shape} after {shape}",
            file=log.name,
            topic=topic,
            episode=episode,
            index=ordinal,
        )
    return img


def _read_frame_sets(
    rec: tuple[Path, ...],
    cams: dict[str, str],
    window: tuple[int, int | None],
    frame_index: dict[str, np.ndarray],
    shapes: dict[str, tuple[int, ...]],
    episode: int,
    indices: Sequence[int],
) -> Iterator[dict[str, np.ndarray]]:
    """Every camera's frames `indices` in one time-ordered pass over the window (one open, one read of each
    chunk); a camera ahead of the others is held only until the others catch up."""
    n = len(indices)
    if not n:
        return
    by_topic = {t: k for k, t in cams.items()}
    wanted = {k: frame_index[k][list(indices)] for k in cams}
    filled = dict.fromkeys(cams, 0)  # positions of `indices` decoded so far, per camera
    seen = dict.fromkeys(cams, 0)  # messages of each camera passed so far (the ordinal of the next one)
    ready: dict[str, deque] = {k: deque() for k in cams}
    emitted = 0
    with open_log(rec) as log:
        for topic, _, raw in log.raw(list(cams.values()), *window):
            key = by_topic[topic]
            ordinal = seen[key]
            seen[key] += 1
            pos = filled[key]
            if pos == n or wanted[key][pos] != ordinal:
                continue
            img = _decode_frame(log, topic, raw, shapes[key], episode, ordinal)
            first = True
            while pos < n and wanted[key][pos] == ordinal:
                ready[key].append(img if first else img.copy())
                first = False
                pos += 1
            filled[key] = pos
            while all(ready[k] for k in cams):
                yield {k: ready[k].popleft() for k in cams}
                emitted += 1
                if emitted == n:
                    return
    short = [cams[k] for k in cams if filled[k] < n]
    raise IngestError(
        f"cameras have fewer messages than when the episode was read: {short}", file=rec[0], episode=episode
    )
