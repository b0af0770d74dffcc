"""Round trips of the store's pure encoders (property-based)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sam3d.schemas import codec, layout

masks = st.tuples(st.integers(0, 40), st.integers(0, 40)).flatmap(lambda hw: arrays(bool, hw))


@given(masks)
def test_rle_round_trip(mask):
    counts = codec.rle_encode(mask)
    assert sum(counts) == mask.size
    assert all(c >= 0 for c in counts) and all(c > 0 for c in counts[1:])
    if mask.size:
        np.testing.assert_array_equal(codec.rle_decode(counts, mask.shape), mask)
        assert codec.rle_area(counts) == int(mask.sum())


def test_rle_is_coco_column_major():
    # COCO's uncompressed RLE runs down the columns first and starts with the zeros.
    mask = np.array([[0, 1], [1, 1]], bool)
    assert codec.rle_encode(mask) == [1, 3]
    assert codec.rle_encode(np.ones((2, 2), bool)) == [0, 4]


def test_rle_decode_rejects_wrong_size():
    try:
        codec.rle_decode([1, 2], (2, 2))
    except ValueError as e:
        assert "3" in str(e) and "4" in str(e)
    else:
        raise AssertionError("a short RLE must not decode")


@given(arrays(bool, st.integers(1, 600)))
def test_bitmap_round_trip(bits):
    data = codec.bitmap_pack(bits)
    assert len(data) == (bits.size + 7) // 8
    np.testing.assert_array_equal(codec.bitmap_unpack(data, bits.size), bits)
    assert codec.bitmap_popcount(data) == int(bits.sum())


def test_bitmap_bit_order_is_lsb_first():
    bits = np.zeros(256, bool)
    bits[0] = bits[9] = True
    data = codec.bitmap_pack(bits)
    assert data[0] == 0b1 and data[1] == 0b10


token_arrays = st.tuples(st.integers(0, 20), st.integers(1, 48)).flatmap(
    lambda s: arrays(np.float32, s, elements=st.floats(-4, 4, width=32))
)


@settings(deadline=None)
@given(token_arrays, st.sampled_from(["float16", "float32", "int8"]))
def test_token_pack_round_trip(tokens, dtype):
    packed = codec.pack_tokens(tokens, dtype)
    assert set(packed) == ({"tokens", "scales"} if dtype == "int8" else {"tokens"})
    back = codec.unpack_tokens(packed)
    assert back.shape == tokens.shape and back.dtype == np.float32
    if dtype == "float32":
        np.testing.assert_array_equal(back, tokens)
    elif dtype == "float16":
        np.testing.assert_allclose(back, tokens, rtol=1e-3, atol=1e-3)
    else:  # symmetric int8: error at most half a step of each token's own scale
        step = np.abs(tokens).max(axis=1, keepdims=True) / 127.0 if len(tokens) else 0
        assert np.all(np.abs(back - tokens) <= step / 2 + 1e-6)


@given(st.integers(0, 10**7 - 1), st.sampled_from(sorted(layout.EPISODE_FILES)))
def test_path_templates_round_trip(episode, kind):
    path = layout.episode_path(kind, episode)
    assert path.startswith(f"{kind}/chunk-{episode // 1000:03d}/episode_{episode:06d}")
    assert layout.parse_episode_path(path) == (kind, episode)


def test_path_template_rejects_foreign_names():
    for bad in [
        "frames/chunk-001/episode_000002.parquet",
        "frames/episode_000002.parquet",
        "other/chunk-000/x.json",
    ]:
        try:
            layout.parse_episode_path(bad)
        except ValueError:
            continue
        raise AssertionError(f"{bad} parsed as a store path")
