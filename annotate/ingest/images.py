"""Camera messages -> `H W 3` uint8 RGB, for ROS `sensor_msgs/Image` / `CompressedImage` and foxglove's
`RawImage` / `CompressedImage` (protobuf objects or JSON dicts) alike.

Raw encodings: rgb8, bgr8, rgba8, bgra8, mono8 (8UC1), 8UC3 (BGR, as cv_bridge reads it), mono16 / 16UC1
(reduced to 8 bits by keeping the high byte); rows are read `step` bytes apart, so row padding is honoured.
Compressed: JPEG and PNG, including image_transport's "rgb8; jpeg compressed bgr8" format strings.
Anything else is an `IngestError` naming the topic and the encoding.
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from sam3d.annotate.ingest.base import IngestError

# encoding -> (channels, dtype, channel order of the stored pixels)
RAW_ENCODINGS: dict[str, tuple[int, str, str]] = {
    "rgb8": (3, "u1", "rgb"),
    "bgr8": (3, "u1", "bgr"),
    "8uc3": (3, "u1", "bgr"),
    "rgba8": (4, "u1", "rgba"),
    "bgra8": (4, "u1", "bgra"),
    "mono8": (1, "u1", "gray"),
    "8uc1": (1, "u1", "gray"),
    "mono16": (1, "u2", "gray"),
    "16uc1": (1, "u2", "gray"),
}
COMPRESSED_FORMATS = ("jpeg", "jpg", "png")


def decode_raw(
    data: Any, height: int, width: int, encoding: str, step: int, is_bigendian: bool = False, *, topic=None
) -> np.ndarray:
    """A raw image buffer -> `H W 3` uint8 RGB."""
    enc = encoding.lower()
    if enc not in RAW_ENCODINGS:
        raise IngestError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(RAW_ENCODINGS)}, jpeg, png",
            topic=topic,
        )
    channels, kind, order = RAW_ENCODINGS[enc]
    dtype = np.dtype(kind).newbyteorder(">" if is_bigendian else "<")
    buf = np.frombuffer(_as_bytes(data), np.uint8)
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes or buf.size < step * (height - 1) + row_bytes:
        raise IngestError(
            f"{encoding} image {width}x{height} needs rows of {row_bytes} bytes but step is {step} and the data "
            f"holds {buf.size} bytes",
            topic=topic,
        )
    if buf.size < step * height:  # the last row's padding may be cut off
        buf = np.concatenate([buf, np.zeros(step * height - buf.size, np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, :row_bytes]
    img = rows.copy().view(dtype).reshape(height, width, channels)
    if dtype.itemsize == 2:
        img = (img >> 8).astype(np.uint8)  # keep the high byte: mono16 8-bit view without rescaling per frame
    if order == "rgb":
        return np.ascontiguousarray(img)
    if order == "bgr":
        return np.ascontiguousarray(img[..., ::-1])
    if order == "rgba":
        return np.ascontiguousarray(img[..., :3])
    if order == "bgra":
        return np.ascontiguousarray(img[..., 2::-1])
    return np.ascontiguousarray(np.repeat(img, 3, axis=2))


def decode_compressed(data: Any, fmt: str, *, topic=None) -> np.ndarray:
    """A JPEG or PNG buffer -> `H W 3` uint8 RGB. `fmt` is the message's format string."""
    import cv2

    name = fmt.lower().strip()
    # image_transport writes "<raw encoding>; <jpeg|png> compressed <encoding>"; compressedDepth differs.
    if "compresseddepth" in name:
        raise IngestError(
            f"unsupported compressed format {fmt!r} (compressedDepth); supported: jpeg, png", topic=topic
        )
    kind = name.split(";")[-1].split()[0] if ";" in name else name
    if kind not in COMPRESSED_FORMATS:
        raise IngestError(f"unsupported compressed image format {fmt!r}; supported: jpeg, png", topic=topic)
    arr = cv2.imdecode(np.frombuffer(_as_bytes(data), np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise IngestError(
            f"could not decode the {kind} image data ({len(_as_bytes(data))} bytes)", topic=topic
        )
    if arr.dtype == np.uint16:
        arr = (arr >> 8).astype(np.uint8)
    if arr.ndim == 2:
        return np.ascontiguousarray(np.repeat(arr[..., None], 3, axis=2))
    if arr.shape[2] == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def decode_image_message(msg: Any, *, topic=None) -> np.ndarray:
    """Any supported camera message (ROS or foxglove; object or JSON dict) -> `H W 3` uint8 RGB."""
    get = (
        (lambda k, d=None: msg.get(k, d)) if isinstance(msg, dict) else (lambda k, d=None: getattr(msg, k, d))
    )
    data = get("data")
    if data is None:
        raise IngestError("message has no image `data` field", topic=topic)
    if isinstance(msg, dict) and isinstance(data, str):  # JSON carries bytes as base64
        data = base64.b64decode(data)
    if get("format") is not None and get("encoding") is None:
        return decode_compressed(data, get("format"), topic=topic)
    encoding = get("encoding")
    if encoding is None:
        raise IngestError(
            "message is neither a raw image (encoding) nor a compressed one (format)", topic=topic
        )
    return decode_raw(
        data,
        int(get("height")),
        int(get("width")),
        str(encoding),
        int(get("step")),
        bool(get("is_bigendian", False)),
        topic=topic,
    )


def _as_bytes(data: Any) -> bytes | np.ndarray:
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    return bytes(bytearray(data))  # a list of ints (some decoders) or protobuf bytes
