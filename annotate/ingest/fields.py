"""Message fields: the mapped values out of one decoded message (a rosbags message object, a protobuf
message or a JSON dict alike), by dotted path or by the defaults of well-known message types."""

from __future__ import annotations

from typing import Any

import numpy as np

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.mapping import VectorMap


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
