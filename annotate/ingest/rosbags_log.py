"""ROS 1 bags and ROS 2 bags (folder, bare .db3 / .mcap, split) as a `MessageLog`, read with rosbags.

What real bags do that rosbags alone would get wrong, and what is done here instead:
- A ROS 2 folder whose metadata.yaml QoS disagrees with its storage makes rosbags' folder reader yield 0
  messages silently: an uncompressed folder is read through its storage files directly (the file list and
  counts still come from metadata.yaml, and a count mismatch is reported in `notes`).
- One unparsable type definition (Iron+ service-event schemas) makes rosbags' AnyReader refuse the whole
  bag: types are registered topic by topic here, and a topic whose type cannot be built is listed with its
  `problem` and refused only if it is asked for.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.message_log import MessageLog, TopicInfo, definition_problem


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
                problems[topic] = definition_problem(conn.msgtype, err)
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
