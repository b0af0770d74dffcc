"""Plain MCAP files (protobuf, JSON and ROS 2 CDR channels) as a `MessageLog`, read with mcap.

A truncated MCAP has no summary: it is read linearly up to the cut (`truncated_at_ns`), so messages before
the cut stay readable and whatever reaches past it gets an error naming the file.
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.message_log import MessageLog, TopicInfo, definition_problem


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
                raise IngestError(definition_problem(schema.name, err)) from err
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
