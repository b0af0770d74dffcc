"""The message log every recording is read through: topics with their types and counts, and messages
merged in log-time order (`MessageLog`), whichever library reads the files underneath.

The readers: `rosbags_log.RosbagsLog` (ROS 1 and ROS 2 bags) and `mcap_log.McapLog` (plain MCAP, and a
ROS 2 MCAP cut short); `messages.open_log` picks one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Collection, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.ingest.base import IngestError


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


def definition_problem(msgtype: str, err: Exception) -> str:
    """Why a type cannot be built from the definition a file carries (with the parser's first words)."""
    first = " ".join(str(err).split())[:120]
    return f"type {msgtype} could not be built from its definition ({first})"
