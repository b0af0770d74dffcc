"""The synthetic episodes of `annotate.samples` written as ROS 1 / ROS 2 bags (with rosbags) and as a
plain, non-ROS MCAP file (with mcap, protobuf `foxglove.*` images and JSON-schema channels).

Used by the tests' fixtures and the ingest benchmark. Every episode is laid out the way a robot logger
records it, so the ingest path meets what it meets in the wild:

- cameras publish `sensor_msgs/Image` (rgb8, bgr8, ... with optional row padding in `step`) or
  `sensor_msgs/CompressedImage` (JPEG/PNG); the header stamp is the capture time and the log time is
  10 ms later (transport delay), or the header stamp is 0 (`zero_stamps=True`, as some real camera
  drivers do) so that only the log time is usable;
- `/joint_states` (`sensor_msgs/JointState`, stamped 2 ms after each frame) carries the state,
- `/action` (`std_msgs/Float32MultiArray`, no header, logged 4 ms after each frame) the action,
- `/instruction` (`std_msgs/String`) is published once, 100 ms before each episode's first frame, so it
  doubles as an episode marker; episodes are also separated by a 2 s silence (a time-gap split works).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotate.samples import DEFAULT_CAMERAS, SyntheticEpisode, make_episode

BASE_TIME_NS = 1_700_000_000 * 10**9
EPISODE_GAP_NS = 2 * 10**9
IMAGE_LOG_DELAY_NS = 10_000_000
STATE_STAMP_OFFSET_NS = 2_000_000
STATE_LOG_DELAY_NS = 1_000_000
ACTION_LOG_OFFSET_NS = 4_000_000
INSTRUCTION_LEAD_NS = 100_000_000

STATE_TOPIC = "/joint_states"
ACTION_TOPIC = "/action"
INSTRUCTION_TOPIC = "/instruction"
STATE_NAMES = ("x", "y", "z", "gripper")

# The bag fixtures have a third, smaller camera so that one camera of each kind is present.
BAG_CAMERAS: dict[str, tuple[int, int]] = DEFAULT_CAMERAS | {"observation.images.side": (64, 80)}
# camera key -> encoding written for it: sensor_msgs/Image encodings, or "jpeg"/"png" for CompressedImage.
DEFAULT_ENCODINGS: dict[str, str] = {
    "observation.images.front": "rgb8",
    "observation.images.wrist": "bgr8",
    "observation.images.side": "jpeg",
}
RAW_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16")
COMPRESSED_FORMATS = ("jpeg", "png")


def camera_topic(key: str, encoding: str) -> str:
    """`observation.images.front` -> `/camera/front/image_raw` (or `.../compressed` for JPEG/PNG)."""
    name = key.rsplit(".", 1)[-1]
    return f"/camera/{name}/image_raw" + ("/compressed" if encoding in COMPRESSED_FORMATS else "")


@dataclass(frozen=True)
class BagFixture:
    """A bag or MCAP file written from synthetic episodes, with what a test needs to check a reader."""

    path: Path  # ROS 2 bag folder, ROS 1 .bag file, or .mcap file
    kind: str  # "ros2-sqlite3" | "ros2-mcap" | "ros1" | "mcap-foxglove"
    episodes: list[SyntheticEpisode]
    cameras: dict[str, str]  # camera key -> topic
    encodings: dict[str, str]  # topic -> encoding / compressed format
    message_counts: dict[str, int]  # topic -> number of messages written
    frame_stamps_ns: list[np.ndarray] = field(default_factory=list)  # per episode: (T,) capture times

    @property
    def total_messages(self) -> int:
        return sum(self.message_counts.values())


# (episode, frame, topic, fields) -> fields to write, or None to drop the message: lets a test write a bag
# with one defect (a NaN, a stamp going backwards, a silent camera) through the same writer.
Edit = Callable[[int, int, str, dict], dict | None]


def episode_frame_stamps(
    episodes: Sequence[SyntheticEpisode], start_ns: int = BASE_TIME_NS
) -> list[np.ndarray]:
    """Capture time (ns) of every frame: episodes back to back with `EPISODE_GAP_NS` of silence."""
    stamps, start = [], start_ns
    for ep in episodes:
        period = round(1e9 / ep.fps)
        stamps.append(start + period * np.arange(ep.length, dtype=np.int64))
        start = int(stamps[-1][-1]) + period + EPISODE_GAP_NS
    return stamps


def encode_raw(rgb: np.ndarray, encoding: str, pad: int = 0) -> tuple[int, bytes]:
    """RGB (H, W, 3) uint8 -> (step, data) of a `sensor_msgs/Image` in `encoding`, rows padded by `pad`
    bytes (drivers align rows; a reader must honour `step`)."""
    if encoding == "rgb8":
        arr = rgb
    elif encoding == "bgr8":
        arr = rgb[..., ::-1]
    elif encoding == "rgba8":
        arr = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    elif encoding == "bgra8":
        arr = np.concatenate([rgb[..., ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    elif encoding == "mono8":
        arr = rgb_to_gray(rgb)
    elif encoding == "mono16":
        arr = (rgb_to_gray(rgb).astype(np.uint16) * 257).astype("<u2")
    else:
        raise ValueError(f"cannot write encoding {encoding!r}; use one of {RAW_ENCODINGS}")
    rows = np.ascontiguousarray(arr).reshape(rgb.shape[0], -1).view(np.uint8)
    if pad:
        rows = np.concatenate([rows, np.zeros((rows.shape[0], pad), np.uint8)], axis=1)
    return rows.shape[1], rows.tobytes()


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def encode_compressed(rgb: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    import cv2

    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"cannot write compressed format {fmt!r}; use one of {COMPRESSED_FORMATS}")
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {fmt} image")
    return buf.tobytes()


def _timeline(
    episodes: Sequence[SyntheticEpisode],
    encodings: dict[str, str],
    pad: int,
    zero_stamps: bool,
    edit: Edit | None = None,
    start_ns: int = BASE_TIME_NS,
) -> Iterable[tuple[int, str, str, dict]]:
    """Every message of every episode as (log_ns, topic, role, fields), sorted by log time."""
    events: list[tuple[int, str, str, dict]] = []
    for e, (ep, stamps) in enumerate(zip(episodes, episode_frame_stamps(episodes, start_ns), strict=True)):
        first = len(events)
        events.append(
            (int(stamps[0]) - INSTRUCTION_LEAD_NS, INSTRUCTION_TOPIC, "instruction", {"text": ep.instruction})
        )
        for t, stamp in enumerate(stamps.tolist()):
            for key, enc in encodings.items():
                rgb = ep.frames[key][t]
                fields = {
                    "key": key,
                    "stamp": 0 if zero_stamps else stamp,
                    "frame_id": key.rsplit(".", 1)[-1],
                }
                if enc in COMPRESSED_FORMATS:
                    fields |= {"format": enc, "data": encode_compressed(rgb, enc)}
                else:
                    step, data = encode_raw(rgb, enc, pad)
                    fields |= {
                        "height": rgb.shape[0],
                        "width": rgb.shape[1],
                        "encoding": enc,
                        "step": step,
                        "data": data,
                    }
                events.append((stamp + IMAGE_LOG_DELAY_NS, camera_topic(key, enc), "camera", fields))
            st = stamp + STATE_STAMP_OFFSET_NS
            events.append(
                (
                    st + STATE_LOG_DELAY_NS,
                    STATE_TOPIC,
                    "state",
                    {"stamp": 0 if zero_stamps else st, "position": ep.state[t].astype(np.float64)},
                )
            )
            events.append((stamp + ACTION_LOG_OFFSET_NS, ACTION_TOPIC, "action", {"data": ep.action[t]}))
        if edit is not None:
            kept, frame = [], {}
            for log_ns, topic, role, fields in events[first:]:
                t = frame.get(topic, 0)
                frame[topic] = t + 1
                if (new := edit(e, t, topic, dict(fields))) is not None:
                    kept.append((log_ns, topic, role, new))
            events[first:] = kept
    events.sort(key=lambda ev: ev[0])
    return events


def _ros_messages(ts, ros1: bool):
    """Builders of rosbags message objects from the plain fields of `_timeline`."""
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]

    def header(stamp: int, frame_id: str = ""):
        kw = {"seq": 0} if ros1 else {}
        return T["std_msgs/msg/Header"](
            stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame_id, **kw
        )

    def camera(f):
        if "format" in f:
            return "sensor_msgs/msg/CompressedImage", T["sensor_msgs/msg/CompressedImage"](
                header=header(f["stamp"], f["frame_id"]),
                format=f["format"],
                data=np.frombuffer(f["data"], np.uint8),
            )
        return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
            header=header(f["stamp"], f["frame_id"]),
            height=f["height"],
            width=f["width"],
            encoding=f["encoding"],
            is_bigendian=0,
            step=f["step"],
            data=np.frombuffer(f["data"], np.uint8),
        )

    def state(f):
        return "sensor_msgs/msg/JointState", T["sensor_msgs/msg/JointState"](
            header=header(f["stamp"]),
            name=list(STATE_NAMES),
            position=f["position"],
            velocity=np.zeros(0, np.float64),
            effort=np.zeros(0, np.float64),
        )

    def action(f):
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return "std_msgs/msg/Float32MultiArray", T["std_msgs/msg/Float32MultiArray"](
            layout=layout, data=np.asarray(f["data"], np.float32)
        )

    def instruction(f):
        return "std_msgs/msg/String", T["std_msgs/msg/String"](data=f["text"])

    return {"camera": camera, "state": state, "action": action, "instruction": instruction}


def _write_ros(
    path: Path, episodes, encodings, pad, zero_stamps, ros1: bool, storage: str, edit, start_ns, compression
) -> dict[str, int]:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    builders = _ros_messages(ts, ros1)
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        writer = Writer2(path, version=9, storage_plugin=plugin)
        if compression:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode

            mode = {"message": CompressionMode.MESSAGE, "file": CompressionMode.FILE}[compression]
            writer.set_compression(mode, CompressionFormat.ZSTD)
        serialize = ts.serialize_cdr
    counts: dict[str, int] = {}
    connections: dict[str, object] = {}
    with writer:
        for log_ns, topic, role, fields in _timeline(episodes, encodings, pad, zero_stamps, edit, start_ns):
            msgtype, msg = builders[role](fields)
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(connections[topic], log_ns, serialize(msg, msgtype))
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def _fixture(path, kind, episodes, encodings, counts, start_ns) -> BagFixture:
    return BagFixture(
        path=Path(path),
        kind=kind,
        episodes=list(episodes),
        cameras={k: camera_topic(k, e) for k, e in encodings.items()},
        encodings={camera_topic(k, e): e for k, e in encodings.items()},
        message_counts=counts,
        frame_stamps_ns=episode_frame_stamps(episodes, start_ns),
    )


def write_ros2_bag(
    path: str | Path,
    episodes: Sequence[SyntheticEpisode],
    storage: str = "sqlite3",
    encodings: dict[str, str] | None = None,
    pad: int = 0,
    zero_stamps: bool = False,
    edit: Edit | None = None,
    start_ns: int = BASE_TIME_NS,
    compression: str | None = None,
) -> BagFixture:
    """A ROS 2 bag folder (`storage` "sqlite3" or "mcap") written by rosbags; `path` must not exist.
    `pad`: bytes of row padding in raw images; `zero_stamps`: header stamps 0; `edit`: see `Edit`;
    `compression`: rosbag2's zstd "message" or "file" compression."""
    encodings = dict(encodings or DEFAULT_ENCODINGS)
    counts = _write_ros(
        Path(path), episodes, encodings, pad, zero_stamps, False, storage, edit, start_ns, compression
    )
    return _fixture(path, f"ros2-{storage}", episodes, encodings, counts, start_ns)


def write_ros1_bag(
    path: str | Path,
    episodes: Sequence[SyntheticEpisode],
    encodings: dict[str, str] | None = None,
    pad: int = 0,
    zero_stamps: bool = False,
    edit: Edit | None = None,
    start_ns: int = BASE_TIME_NS,
) -> BagFixture:
    """A ROS 1 `.bag` written by rosbags; `path` must not exist (options as for `write_ros2_bag`)."""
    encodings = dict(encodings or DEFAULT_ENCODINGS)
    counts = _write_ros(Path(path), episodes, encodings, pad, zero_stamps, True, "", edit, start_ns, None)
    return _fixture(path, "ros1", episodes, encodings, counts, start_ns)


# Plain MCAP: the JSON schemas of the state/action/instruction channels (JSON Schema, draft 2020-12).
JSON_SCHEMAS: dict[str, dict] = {
    "sam3d.JointState": {
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
            },
            "name": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}},
        },
    },
    "sam3d.Action": {
        "type": "object",
        "properties": {"data": {"type": "array", "items": {"type": "number"}}},
    },
    "sam3d.Instruction": {"type": "object", "properties": {"text": {"type": "string"}}},
    # foxglove's own JSON schema for CompressedImage (bytes are base64 in JSON).
    "foxglove.CompressedImage": {
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
            },
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
}
FOXGLOVE_ENCODINGS: dict[str, str] = {
    "observation.images.front": "jpeg",  # protobuf foxglove.CompressedImage
    "observation.images.wrist": "rgb8",  # protobuf foxglove.RawImage
    "observation.images.side": "png",  # JSON foxglove.CompressedImage (see `json_cameras`)
}


def write_foxglove_mcap(
    path: str | Path,
    episodes: Sequence[SyntheticEpisode],
    encodings: dict[str, str] | None = None,
    json_cameras: Sequence[str] = ("observation.images.side",),
    zero_stamps: bool = False,
    edit: Edit | None = None,
    chunk_size: int = 1024 * 1024,
) -> BagFixture:
    """A plain MCAP (no ROS profile) written by mcap: cameras as protobuf `foxglove.CompressedImage`
    (jpeg/png) or `foxglove.RawImage` (raw encodings), the compressed cameras in `json_cameras` as JSON
    `foxglove.CompressedImage`; state, action and instruction on JSON-schema channels."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    encodings = dict(encodings or FOXGLOVE_ENCODINGS)
    counts: dict[str, int] = {}
    channels: dict[str, int] = {}
    path = Path(path)
    with open(path, "xb") as f:
        writer = Writer(f, chunk_size=chunk_size)  # small chunks: a truncated copy keeps whole chunks
        writer.start(profile="", library="sam3d-vla samples_bags")

        def channel(topic: str, schema: str | type) -> int:
            if topic not in channels:
                if isinstance(schema, str):
                    sid = writer.register_schema(
                        schema, SchemaEncoding.JSONSchema, json.dumps(JSON_SCHEMAS[schema]).encode()
                    )
                    channels[topic] = writer.register_channel(topic, MessageEncoding.JSON, sid)
                else:
                    sid = register_schema(writer, schema)  # the FileDescriptorSet of the protobuf type
                    channels[topic] = writer.register_channel(topic, MessageEncoding.Protobuf, sid)
            return channels[topic]

        def add(topic: str, schema: str | type, log_ns: int, data: bytes) -> None:
            writer.add_message(channel(topic, schema), log_time=log_ns, publish_time=log_ns, data=data)
            counts[topic] = counts.get(topic, 0) + 1

        def stamp_json(ns: int) -> dict:
            return {"sec": ns // 10**9, "nsec": ns % 10**9}

        for log_ns, topic, role, fld in _timeline(episodes, encodings, 0, zero_stamps, edit):
            if role == "camera":
                stamp = Timestamp(seconds=fld["stamp"] // 10**9, nanos=fld["stamp"] % 10**9)
                if "format" in fld and fld["key"] in json_cameras:
                    body = {
                        "timestamp": stamp_json(fld["stamp"]),
                        "frame_id": fld["frame_id"],
                        "format": fld["format"],
                        "data": base64.b64encode(fld["data"]).decode(),
                    }
                    add(topic, "foxglove.CompressedImage", log_ns, json.dumps(body).encode())
                elif "format" in fld:
                    msg = CompressedImage(
                        timestamp=stamp, frame_id=fld["frame_id"], format=fld["format"], data=fld["data"]
                    )
                    add(topic, CompressedImage, log_ns, msg.SerializeToString())
                else:
                    msg = RawImage(
                        timestamp=stamp,
                        frame_id=fld["frame_id"],
                        width=fld["width"],
                        height=fld["height"],
                        encoding=fld["encoding"],
                        step=fld["step"],
                        data=fld["data"],
                    )
                    add(topic, RawImage, log_ns, msg.SerializeToString())
            elif role == "state":
                body = {
                    "timestamp": stamp_json(fld["stamp"]),
                    "name": list(STATE_NAMES),
                    "position": fld["position"].tolist(),
                }
                add(topic, "sam3d.JointState", log_ns, json.dumps(body).encode())
            elif role == "action":
                add(
                    topic,
                    "sam3d.Action",
                    log_ns,
                    json.dumps({"data": [float(x) for x in fld["data"]]}).encode(),
                )
            else:
                add(topic, "sam3d.Instruction", log_ns, json.dumps({"text": fld["text"]}).encode())
        writer.finish()
    return _fixture(path, "mcap-foxglove", episodes, encodings, counts, BASE_TIME_NS)


def make_episodes(
    n_episodes: int = 2,
    n_frames: int = 20,
    seed: int = 0,
    cameras: dict[str, tuple[int, int]] | None = None,
    **kw,
) -> list[SyntheticEpisode]:
    """The standard bag fixture content: `n_episodes` synthetic episodes with distinct tasks, on the
    three cameras of `BAG_CAMERAS` unless told otherwise."""
    cameras = dict(cameras or BAG_CAMERAS)
    return [make_episode(seed=seed + i, n_frames=n_frames, cameras=cameras, **kw) for i in range(n_episodes)]


def jpeg_roundtrip(rgb: np.ndarray, quality: int = 95) -> np.ndarray:
    """What a JPEG camera topic carries for `rgb` (for comparing decoded frames exactly)."""
    import cv2

    buf = encode_compressed(rgb, "jpeg", quality)
    return cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


__all__ = [
    "ACTION_TOPIC",
    "BagFixture",
    "Edit",
    "INSTRUCTION_TOPIC",
    "STATE_TOPIC",
    "camera_topic",
    "encode_raw",
    "episode_frame_stamps",
    "jpeg_roundtrip",
    "make_episodes",
    "write_foxglove_mcap",
    "write_ros1_bag",
    "write_ros2_bag",
]
