"""Camera message decoding: every listed encoding, step padding, compressed formats, clear errors."""

import base64

import cv2
import numpy as np
import pytest

from fixtures.bags import encode_compressed, encode_raw
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.images import decode_compressed, decode_image_message, decode_raw

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (6, 5, 3), dtype=np.uint8)
GRAY = cv2.cvtColor(RGB, cv2.COLOR_RGB2GRAY)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("pad", [0, 3])
def test_colour_encodings_with_row_padding(encoding, pad):
    step, data = encode_raw(RGB, encoding, pad=pad)
    assert step == 5 * (4 if encoding.endswith("a8") else 3) + pad
    np.testing.assert_array_equal(decode_raw(data, 6, 5, encoding, step), RGB)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1", "mono16", "16UC1"])
def test_mono_encodings_become_grey_rgb(encoding):
    base = "mono16" if "16" in encoding else "mono8"
    step, data = encode_raw(RGB, base, pad=2)
    out = decode_raw(data, 6, 5, encoding, step)
    assert out.shape == (6, 5, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[..., 0], GRAY)
    np.testing.assert_array_equal(out[..., 0], out[..., 2])


def test_big_endian_mono16():
    big = (GRAY.astype(">u2") * 257).tobytes()
    np.testing.assert_array_equal(decode_raw(big, 6, 5, "mono16", 10, is_bigendian=True)[..., 1], GRAY)


def test_8uc3_is_read_as_bgr_like_cv_bridge():
    step, data = encode_raw(RGB, "bgr8")
    np.testing.assert_array_equal(decode_raw(data, 6, 5, "8UC3", step), RGB)


@pytest.mark.parametrize("fmt", ["png", "PNG", "bgr8; png compressed bgr8"])
def test_png_is_lossless(fmt):
    np.testing.assert_array_equal(decode_compressed(encode_compressed(RGB, "png"), fmt), RGB)


@pytest.mark.parametrize("fmt", ["jpeg", "jpg", "rgb8; jpeg compressed bgr8"])
def test_jpeg_matches_opencv(fmt):
    buf = encode_compressed(RGB, "jpeg")
    expected = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(decode_compressed(np.frombuffer(buf, np.uint8), fmt), expected)


def test_16bit_and_grey_png():
    grey16 = GRAY.astype(np.uint16) * 257
    ok, buf = cv2.imencode(".png", grey16)
    assert ok
    out = decode_compressed(buf.tobytes(), "png")
    np.testing.assert_array_equal(out[..., 2], GRAY)


def test_unsupported_encoding_names_topic_and_encoding():
    with pytest.raises(IngestError) as info:
        decode_raw(b"\0" * 120, 6, 5, "bayer_rggb8", 5, topic="/cam/raw")
    msg = str(info.value)
    assert "/cam/raw" in msg and "bayer_rggb8" in msg and info.value.topic == "/cam/raw"
    with pytest.raises(IngestError, match="16UC1; compressedDepth"):
        decode_compressed(b"\0" * 20, "16UC1; compressedDepth png", topic="/depth")
    with pytest.raises(IngestError, match="'webp'"):
        decode_compressed(b"\0" * 20, "webp", topic="/cam")


def test_short_buffer_and_bad_step_are_errors():
    step, data = encode_raw(RGB, "rgb8")
    with pytest.raises(IngestError, match="step is 10"):
        decode_raw(data, 6, 5, "rgb8", 10, topic="/cam")
    with pytest.raises(IngestError, match="holds 60 bytes"):
        decode_raw(data[:60], 6, 5, "rgb8", step, topic="/cam")
    with pytest.raises(IngestError, match="could not decode"):
        decode_compressed(b"not a jpeg", "jpeg", topic="/cam")


def test_foxglove_json_and_object_messages():
    png = encode_compressed(RGB, "png")
    as_json = {"timestamp": {"sec": 1, "nsec": 0}, "format": "png", "data": base64.b64encode(png).decode()}
    np.testing.assert_array_equal(decode_image_message(as_json), RGB)
    step, data = encode_raw(RGB, "bgra8", pad=4)
    raw_json = {
        "width": 5,
        "height": 6,
        "encoding": "bgra8",
        "step": step,
        "data": base64.b64encode(data).decode(),
    }
    np.testing.assert_array_equal(decode_image_message(raw_json), RGB)

    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    pb = RawImage(width=5, height=6, encoding="bgr8", step=15, data=encode_raw(RGB, "bgr8")[1])
    np.testing.assert_array_equal(decode_image_message(pb), RGB)
