"""One time-ordered message stream over ROS 1 bags, ROS 2 bags (folder, bare .db3 / .mcap, split) and
plain MCAP files, read with rosbags and mcap.

What real files do that the libraries alone would get wrong, and what is done here instead:
- A ROS 2 folder whose metadata.yaml QoS disagrees with its storage makes rosbags' folder reader yield 0
  messages silently: an uncompressed folder is read through its storage files directly (the file list and
  counts still come from metadata.yaml, and a count mismatch is reported in `notes`).
- One unparsable type definition (Iron+ service-event schemas) makes rosbags' AnyReader refuse the whole
  bag: types are registered topic by topic here, and a topic whose type cannot be built is listed with its
  `problem` and refused only if it is asked for.
- A truncated MCAP has no summary: it is read linearly up to the cut (`truncated_at_ns`), so messages
  before the cut stay readable and whatever reaches past it gets an error naming the file.
"""

from __future__ import annotations

import heapq
import json
from abc import ABC, abstractmethod
from collections.abc import Collection, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.ingest.base import IngestError

BAG_SUFFIXES = (".bag", ".db3", ".mcap")


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    encoding: str  # "ros1" | "cdr" | "protobuf" | "json" | ...
    problem: str | None = None  # why this topic cannot be decoded (None: it can)


@dataclass(frozen=True)
class Message:
    topic: str
    log_ns: int
    data: Any  # rosbags message object, protobuf message, or JSON dict


@dataclass
class MessageLog(ABC):
    """Base of the readers: `raw()` yields (topic, log_ns, bytes) merged in log-time order."""

    files: tuple[Path, ...]
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0  # the last message's log time
    notes: list[str] = field(default_factory=list)
    truncated_at_ns: int | None = None  # set when a file ends mid-record: the last complete message's time
    _stack: ExitStack = field(default_factory=ExitStack, repr=False)

    @property
    def name(self) -> str:
        return (
            str(self.files[0]) if len(self.files) == 1 else f"{self.files[0]} (+{len(self.files) - 1} files)"
        )

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def require(self, topics: Collection[str]) -> None:
        """Refuse a missing or undecodable topic with an error naming the file and the topic."""
        for topic in topics:
            if topic not in self.topics:
                have = ", ".join(sorted(self.topics)) or "none"
                raise IngestError(
                    f"mapped topic not in the file; topics present: {have}", file=self.name, topic=topic
                )
            if self.topics[topic].problem:
                raise IngestError(
                    f"topic cannot be decoded: {self.topics[topic].problem}", file=self.name, topic=topic
                )

    @abstractmethod
    def raw(
        self, topics: Collection[str], start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_ns, undecoded message) of `topics` with `start_ns <= log time < stop_ns`, in order."""

    @abstractmethod
    def decode(self, topic: str, raw: Any) -> Any:
        """One undecoded message of `topic` -> its message object / protobuf message / JSON dict."""

    def messages(
        self, topics: Collection[str], start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[Message]:
        """Decoded messages of `topics` with `start_ns <= log time < stop_ns`, in log-time order."""
        for topic, t, raw in self.raw(topics, start_ns, stop_ns):
            yield Message(topic, t, self.decode(topic, raw))

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> MessageLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_bag_path(path: Path) -> bool:
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (
        path.is_dir() and (path / "metadata.yaml").exists()
    )


def mcap_profile(path: Path) -> str | None:
    """The MCAP header's profile ("ros2", "ros1", "" ...), or None when the file has no valid header."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                return getattr(record, "profile", None)
    except (McapError, OSError, ValueError):
        return None
    return None


def open_log(paths: Sequence[Path]) -> MessageLog:
    """Open one recording (one or several files of the same kind, merged in time)."""
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise IngestError("no such file or folder", file=p)
    kinds = {_kind(p) for p in paths}
    if len(kinds) > 1:
        raise IngestError(
            f"cannot merge files of different kinds ({sorted(kinds)}) into one recording", file=paths[0]
        )
    kind = kinds.pop()
    if kind == "mcap-plain":
        return McapLog.open(paths)
    if kind == "ros2-mcap":
        try:
            return RosbagsLog.open(paths)
        except IngestError as err:
            # rosbags needs the summary; a file cut short has none, so read it linearly instead.
            log = McapLog.open(paths)
            log.notes.append(f"rosbags could not open it ({err.reason}); read linearly with mcap")
            return log
    return RosbagsLog.open(paths)


def _kind(path: Path) -> str:
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise IngestError("folder is not a ROS 2 bag (no metadata.yaml)", file=path)
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == ".db3":
        return "ros2"
    if path.suffix == ".mcap":
        return "ros2-mcap" if mcap_profile(path) == "ros2" else "mcap-plain"
    raise IngestError(
        f"not a bag or MCAP file (suffix {path.suffix!r}; expected .bag, .db3, .mcap or a ROS 2 bag folder)",
        file=path,
    )


# ---------------------------------------------------------------------------------------------- rosbags


@dataclass
class RosbagsLog(MessageLog):
    ros1: bool = False
    _readers: list = field(default_factory=list, repr=False)
    _conns: dict[str, list] = field(default_factory=dict, repr=False)  # topic -> [(reader index, connection)]
    _typestore: Any = None
    _fallback: Any = None  # the distribution's standard types, for bags whose stored definitions are wrong
    _use_fallback: set[str] = field(default_factory=set, repr=False)
    _meta_counts: dict[str, int] = field(default_factory=dict, repr=False)  # from ROS 2 metadata.yaml

    @classmethod
    def open(cls, paths: Sequence[Path]) -> RosbagsLog:
        log = cls(files=tuple(paths), ros1=all(p.suffix == ".bag" for p in paths))
        try:
            log._open()
        except IngestError:
            log.close()
            raise
        except Exception as err:  # rosbags raises its own ReaderError, sqlite and OS errors on bad files
            log.close()
            raise IngestError(
                f"cannot read bag ({type(err).__name__}: {err}); truncated or damaged?", file=log.name
            ) from err
        return log

    def _open(self) -> None:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2

        storage_paths: list[Path] = []
        for p in self.files:
            storage_paths += self._storage_paths(p) if p.is_dir() else [p]
        for p in storage_paths:
            reader = Reader1(p) if self.ros1 else Reader2(p)
            reader.open()
            self._stack.callback(reader.close)
            self._readers.append(reader)
        self.start_ns = min((r.start_time for r in self._readers if r.message_count), default=0)
        self.end_ns = max((r.end_time - 1 for r in self._readers if r.message_count), default=0)
        for i, reader in enumerate(self._readers):
            for conn in reader.connections:
                self._conns.setdefault(conn.topic, []).append((i, conn))
        self._typestore, problems = self._build_typestore()
        for topic, conns in self._conns.items():
            types = {c.msgtype for _, c in conns}
            problem = problems.get(topic)
            if len(types) > 1:
                problem = f"several message types on one topic: {sorted(types)}"
            count = sum(c.msgcount for _, c in conns)
            self.topics[topic] = TopicInfo(
                topic, conns[0][1].msgtype, count, "ros1" if self.ros1 else "cdr", problem
            )
        for topic, n in self._meta_counts.items():
            have = self.topics[topic].count if topic in self.topics else 0
            if have != n:
                self.notes.append(f"metadata.yaml counts {n} messages on {topic}; the storage holds {have}")

    def _storage_paths(self, folder: Path) -> list[Path]:
        """The storage files of an uncompressed ROS 2 folder (read directly: see the module docstring), or
        the folder itself when rosbags must decompress it."""
        from ruamel.yaml import YAML

        meta = YAML(typ="safe").load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if (meta.get("compression_mode") or "").lower() not in ("", "none"):
            return [folder]
        files = [folder / Path(x).name for x in meta.get("relative_file_paths", [])]
        if missing := [str(x) for x in files if not x.exists()]:
            raise IngestError(f"metadata.yaml lists storage files that are missing: {missing}", file=folder)
        if not files:
            raise IngestError("metadata.yaml lists no storage files", file=folder)
        for t in meta.get("topics_with_message_count", []):
            name = t["topic_metadata"]["name"]
            self._meta_counts[name] = self._meta_counts.get(name, 0) + int(t.get("message_count", 0))
        self.notes.append(f"read the storage files of {folder.name} directly ({len(files)} file(s))")
        return files

    def _build_typestore(self):
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        store = get_typestore(Stores.EMPTY)
        fallback = self._fallback = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        problems: dict[str, str] = {}
        fallback_registered = False
        for topic, conns in self._conns.items():
            conn = conns[0][1]
            try:
                if conn.msgdef.format == MessageDefinitionFormat.MSG:
                    types = get_types_from_msg(conn.msgdef.data, conn.msgtype)
                elif conn.msgdef.format == MessageDefinitionFormat.IDL:
                    types = {}
                    sep = "=" * 80 + "\n"
                    parts = (
                        conn.msgdef.data.split(sep)[1:]
                        if conn.msgdef.data.startswith(sep)
                        else [conn.msgdef.data]
                    )
                    for part in parts:
                        types.update(
                            get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part)
                        )
                elif conn.msgtype in fallback.fielddefs:
                    # Old sqlite3 bags carry no definitions; the distribution's standard types fill in.
                    types = {} if fallback_registered else dict(fallback.fielddefs)
                    fallback_registered = True
                else:
                    problems[topic] = (
                        f"no type definition for {conn.msgtype} in the bag, and it is not a standard type"
                    )
                    continue
                store.register(types)
            except Exception as err:  # rosbags' TypesysError and parser errors on odd definitions
                first = " ".join(str(err).split())[:120]
                problems[topic] = f"type {conn.msgtype} could not be built from its definition ({first})"
        return store, problems

    def raw(self, topics, start_ns=None, stop_ns=None):
        self.require(topics)
        gens = []
        for i, reader in enumerate(self._readers):
            conns = [c for t in topics for j, c in self._conns[t] if j == i]
            if conns:
                gens.append(reader.messages(connections=conns, start=start_ns, stop=stop_ns))
        try:
            for conn, t, data in heapq.merge(*gens, key=lambda m: m[1]):
                yield conn.topic, t, data
        except IngestError:
            raise
        except Exception as err:
            raise IngestError(f"cannot read messages ({type(err).__name__}: {err})", file=self.name) from err

    def decode(self, topic, raw):
        msgtype = self.topics[topic].msgtype
        store = self._fallback if topic in self._use_fallback else self._typestore
        try:
            return store.deserialize_ros1(raw, msgtype) if self.ros1 else store.deserialize_cdr(raw, msgtype)
        except Exception as err:
            if store is self._typestore and msgtype in self._fallback.fielddefs:
                # Some recorders store incomplete definitions (rosbag2's own test bags keep only the first
                # field): the standard definition of the type may still fit the data.
                try:
                    fb = self._fallback
                    msg = fb.deserialize_ros1(raw, msgtype) if self.ros1 else fb.deserialize_cdr(raw, msgtype)
                except Exception:
                    pass
                else:
                    self._use_fallback.add(topic)
                    self.notes.append(
                        f"the bag's definition of {msgtype} does not fit its data on {topic}; "
                        "decoded with the standard definition"
                    )
                    return msg
            raise IngestError(
                f"cannot deserialize {msgtype} ({type(err).__name__}: {err})", file=self.name, topic=topic
            ) from err


# ------------------------------------------------------------------------------------------------- mcap


@dataclass
class _McapFile:
    path: Path
    stream: Any
    reader: Any  # mcap SeekingReader, or None for a linear read
    channels: dict[int, Any]
    schemas: dict[int, Any]
    counts: dict[int, int]
    truncated_at_ns: int | None = None


@dataclass
class McapLog(MessageLog):
    _files: list[_McapFile] = field(default_factory=list, repr=False)
    _decoders: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, paths: Sequence[Path]) -> McapLog:
        log = cls(files=tuple(paths))
        try:
            for p in paths:
                log._files.append(log._open_file(p))
            log._index()
        except IngestError:
            log.close()
            raise
        return log

    def _open_file(self, path: Path) -> _McapFile:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        stream = self._stack.enter_context(open(path, "rb"))  # noqa: SIM115 (closed with the log)
        try:
            reader = make_reader(stream)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError, OSError):
            summary = None
        if summary is not None and summary.statistics is not None and summary.chunk_indexes:
            return _McapFile(
                path,
                stream,
                reader,
                dict(summary.channels),
                dict(summary.schemas),
                dict(summary.statistics.channel_message_counts),
            )
        return self._scan(path, stream)

    def _scan(self, path: Path, stream) -> _McapFile:
        """Linear read of a file without a usable summary: channels, schemas, counts, and where it ends."""
        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        channels, schemas, counts = {}, {}, {}
        last_ns, complete = None, True
        stream.seek(0)
        try:
            for rec in StreamReader(stream).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                    last_ns = rec.log_time
        except (EndOfFile, McapError, ValueError, EOFError) as err:
            complete = False
            self.notes.append(
                f"{path.name} has no summary and ends inside a record ({type(err).__name__}); "
                f"read linearly up to the cut"
            )
        if not channels and not complete:
            raise IngestError("MCAP file is truncated before any complete message", file=path)
        if complete:
            self.notes.append(f"{path.name} has no summary index; read linearly")
        cut = None if complete else (last_ns if last_ns is not None else 0)
        return _McapFile(path, stream, None, channels, schemas, counts, cut)

    def _index(self) -> None:
        times = []
        cuts = [f.truncated_at_ns for f in self._files if f.truncated_at_ns is not None]
        self.truncated_at_ns = min(cuts) if cuts else None
        for f in self._files:
            if f.reader is not None:
                st = f.reader.get_summary().statistics
                if st.message_count:
                    times += [st.message_start_time, st.message_end_time]
            for cid, ch in f.channels.items():
                schema = f.schemas.get(ch.schema_id)
                name = schema.name if schema else ""
                prev = self.topics.get(ch.topic)
                count = f.counts.get(cid, 0) + (prev.count if prev else 0)
                problem = self._decoder_problem(ch, schema)
                self.topics[ch.topic] = TopicInfo(ch.topic, name, count, ch.message_encoding, problem)
        if any(f.reader is None for f in self._files):  # time range of linearly read files: one scan
            for _, t, _ in self._raw_linear_all():
                times.append(t)
        self.start_ns, self.end_ns = (min(times), max(times)) if times else (0, 0)

    def _decoder_problem(self, channel, schema) -> str | None:
        try:
            self._decoders[channel.topic] = self._make_decoder(channel, schema)
            return None
        except IngestError as err:
            return err.reason

    def _make_decoder(self, channel, schema):
        enc = channel.message_encoding
        if enc == "json":
            return json.loads
        if enc == "protobuf":
            from mcap_protobuf.decoder import DecoderFactory

            decoder = DecoderFactory().decoder_for(enc, schema)
            if decoder is None:
                raise IngestError("protobuf channel without a protobuf schema")
            return decoder
        if enc == "cdr" and schema is not None and schema.encoding in ("ros2msg", "ros2idl"):
            from rosbags.typesys import get_types_from_idl, get_types_from_msg, get_typestore
            from rosbags.typesys.stores import Stores

            store = get_typestore(Stores.EMPTY)
            text = schema.data.decode()
            try:
                if schema.encoding == "ros2msg":
                    store.register(get_types_from_msg(text, schema.name))
                else:
                    store.register(get_types_from_idl(text))
            except Exception as err:
                first = " ".join(str(err).split())[:120]
                raise IngestError(
                    f"type {schema.name} could not be built from its definition ({first})"
                ) from err
            return lambda data, _n=schema.name: store.deserialize_cdr(data, _n)
        raise IngestError(
            f"no decoder for message encoding {enc!r} (schema encoding {getattr(schema, 'encoding', None)!r})"
        )

    def _raw_linear(self, f: _McapFile, topics: set[str] | None, start_ns, stop_ns):
        # Its own handle: several linear reads of one file may be in flight (one per camera).
        with open(f.path, "rb") as stream:
            yield from self._linear_records(f, stream, topics, start_ns, stop_ns)

    def _linear_records(self, f: _McapFile, stream, topics, start_ns, stop_ns):
        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Message
        from mcap.stream_reader import StreamReader

        previous, n = -1, 0
        try:
            for rec in StreamReader(stream).records:
                if not isinstance(rec, Message):
                    continue
                n += 1
                ch = f.channels.get(rec.channel_id)
                if ch is None:
                    continue
                if rec.log_time < previous:
                    raise IngestError(
                        f"unindexed MCAP with messages out of log-time order (message {n})",
                        file=f.path,
                        topic=ch.topic,
                        index=n,
                    )
                previous = rec.log_time
                if stop_ns is not None and rec.log_time >= stop_ns:
                    return
                if (topics is None or ch.topic in topics) and (start_ns is None or rec.log_time >= start_ns):
                    yield ch.topic, rec.log_time, rec.data
        except (EndOfFile, McapError, ValueError, EOFError):
            if topics is None:  # the scan for the time range: stop at the cut
                return
            if stop_ns is not None and f.truncated_at_ns is not None and stop_ns <= f.truncated_at_ns + 1:
                return  # the range ends before the cut: everything in it was complete
            raise IngestError(
                f"MCAP file is truncated (no summary; the last complete message is number {n}, log time "
                f"{f.truncated_at_ns}); the requested time range runs into the cut",
                file=f.path,
                index=n,
            ) from None

    def _raw_linear_all(self):
        for f in self._files:
            if f.reader is None:
                yield from self._raw_linear(f, None, None, None)

    def raw(self, topics, start_ns=None, stop_ns=None):
        self.require(topics)
        wanted = set(topics)
        gens = []
        for f in self._files:
            if f.reader is None:
                gens.append(self._raw_linear(f, wanted, start_ns, stop_ns))
            else:
                gens.append(
                    (ch.topic, m.log_time, m.data)
                    for _, ch, m in f.reader.iter_messages(
                        topics=sorted(wanted),
                        starting_at=start_ns,
                        ending_before=stop_ns,
                        log_time_order=True,
                    )
                )
        yield from heapq.merge(*gens, key=lambda m: m[1])

    def decode(self, topic, raw):
        try:
            return self._decoders[topic](raw)
        except Exception as err:
            raise IngestError(
                f"cannot decode message ({type(err).__name__}: {err})", file=self.name, topic=topic
            ) from err
