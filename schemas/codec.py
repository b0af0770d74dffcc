"""Pure encoders of the store: mask RLE, token-mask bitmaps, token packs. numpy only."""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------------
# Mask run-length encoding (COCO's uncompressed RLE: column-major, first run counts zeros).


def rle_encode(mask: np.ndarray) -> list[int]:
    """`H W` bool -> run lengths over the column-major flattening, starting with a (possibly empty) zero run."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    if flat.size == 0:
        return []
    # Positions where the value changes; runs are the gaps between them.
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    if flat[0]:
        runs.insert(0, 0)
    return [int(r) for r in runs]


def rle_decode(counts: list[int], size: tuple[int, int]) -> np.ndarray:
    """Inverse of `rle_encode`; `size` is (H, W)."""
    h, w = size
    counts_arr = np.asarray(counts, dtype=np.int64)
    if counts_arr.sum() != h * w:
        raise ValueError(f"RLE counts sum to {int(counts_arr.sum())}, mask has {h * w} pixels")
    values = np.arange(len(counts_arr)) % 2 == 1
    flat = np.repeat(values, counts_arr)
    return flat.reshape((h, w), order="F")


def rle_area(counts: list[int]) -> int:
    return int(sum(counts[1::2]))


# ---------------------------------------------------------------------------------------------------
# Token-mask bitmaps: grid_h*grid_w bits in raster order, LSB-first within each byte.


def bitmap_pack(token_mask: np.ndarray) -> bytes:
    """`L` (or `h w`) bool -> ceil(L/8) bytes."""
    return np.packbits(np.asarray(token_mask, dtype=bool).ravel(), bitorder="little").tobytes()


def bitmap_unpack(data: bytes, n_tokens: int) -> np.ndarray:
    """bytes -> `L` bool."""
    if len(data) != (n_tokens + 7) // 8:
        raise ValueError(f"bitmap has {len(data)} bytes, {n_tokens} tokens need {(n_tokens + 7) // 8}")
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), bitorder="little", count=n_tokens)
    return bits.astype(bool)


def bitmap_popcount(data: bytes) -> int:
    return int(np.unpackbits(np.frombuffer(data, dtype=np.uint8)).sum())


# ---------------------------------------------------------------------------------------------------
# Token packs: the object tokens of an episode, `K D`, in (frame, camera, raster) order.


def quantize_int8(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`K D` float -> (`K D` int8, `K` float32 scale) with value ~= int8 * scale (symmetric, per token)."""
    x = np.asarray(tokens, dtype=np.float32)
    scale = np.abs(x).max(axis=1) / 127.0
    scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
    q = np.clip(np.rint(x / scale[:, None]), -127, 127).astype(np.int8)
    return q, scale


def dequantize_int8(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) * np.asarray(scale, dtype=np.float32)[:, None]


# An int8 pack is accepted only while it moves the alignment loss by at most this much (relative).
INT8_MAX_LOSS_ERROR = 1e-3
# A trained student's per-token loss (squared distance of unit vectors) for the second check below:
# 0.1 is cos ~0.95. Quantisation adds a floor of about |noise|^2 to the loss, so the relative error grows
# as a student gets closer than that.
INT8_CHECK_NEAR_LOSS = 0.1


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def int8_loss_error(tokens: np.ndarray, seed: int = 0x5EED) -> float:
    """Relative change of the alignment loss (`sam3d.train.losses.masked_normalized_mse`, the mean over tokens of
    ||n(s) - n(t)||^2) when the `K D` targets are stored as int8 rather than exactly; the worse of two
    students: random features (N(0, 1), the parity criterion) and one near the targets (per-token loss
    `INT8_CHECK_NEAR_LOSS`). 0 for an empty pack."""
    t = np.asarray(tokens, dtype=np.float64)
    if t.ndim != 2:
        raise ValueError(f"tokens must be K x D, got shape {t.shape}")
    if t.shape[0] == 0:
        return 0.0
    q = dequantize_int8(*quantize_int8(tokens)).astype(np.float64)
    nt, nq = _unit(t), _unit(q)
    rng = np.random.default_rng(seed)
    k, d = t.shape
    students = (rng.normal(size=(k, d)), nt + np.sqrt(INT8_CHECK_NEAR_LOSS / d) * rng.normal(size=(k, d)))
    worst = 0.0
    for s in students:
        ns = _unit(s)
        exact = ((ns - nt) ** 2).sum(1).mean()
        quant = ((ns - nq) ** 2).sum(1).mean()
        worst = max(worst, abs(quant - exact) / max(exact, 1e-12))
    return float(worst)


def pack_tokens(tokens: np.ndarray, dtype: str) -> dict[str, np.ndarray]:
    """`K D` float targets -> the tensors of a token pack for `dtype` (float16, float32 or int8)."""
    tokens = np.asarray(tokens)
    if tokens.ndim != 2:
        raise ValueError(f"tokens must be K x D, got shape {tokens.shape}")
    if dtype == "int8":
        q, scale = quantize_int8(tokens)
        return {"tokens": q, "scales": scale}
    if dtype in ("float16", "float32"):
        return {"tokens": tokens.astype(dtype)}
    raise ValueError(f"unknown token dtype {dtype!r}")


def unpack_tokens(tensors: dict[str, np.ndarray]) -> np.ndarray:
    """Inverse of `pack_tokens`, returning float32 `K D`."""
    tok = tensors["tokens"]
    if tok.dtype == np.int8:
        return dequantize_int8(tok, tensors["scales"])
    return tok.astype(np.float32)
