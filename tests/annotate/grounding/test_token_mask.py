"""The pixel -> token rule against an independent reference (each cell's covered area integrated from the
full-resolution mask, cell by cell, in source-pixel coordinates), and against lerobot's own
`resize_with_pad_torch` run on the mask: a square camera, the 96x128 fixture camera and a 640x360 camera
letterboxed as pi0 letterboxes it. The rule is the store contract's (`sam3d.schemas.grid`), which the
grounding step calls directly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from lerobot.policies.common.vla_utils import resize_with_pad_torch

from sam3d.schemas.grid import token_cells, token_mask
from sam3d.schemas.manifest import StudentGrid, TokenMaskRule

GRID = StudentGrid()


def lerobot_geometry(h: int, w: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) of the image inside pi0's 224x224 input, read off lerobot's own resize
    of an all-ones frame: independent of the code under test."""
    out = resize_with_pad_torch(torch.ones(1, h, w, 1), 224, 224)[0, :, :, 0].numpy()
    ys, xs = np.nonzero(out > 0)
    return int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1


def reference_coverage(mask: np.ndarray) -> np.ndarray:
    """Each cell's covered fraction, integrated directly: map the cell's square back into source pixel
    coordinates and add up, pixel by pixel, the area of each mask pixel inside it."""
    h, w = mask.shape
    top, bottom, left, right = lerobot_geometry(h, w)
    sy, sx = h / (bottom - top), w / (right - left)  # source pixels per canvas pixel
    p = GRID.patch_size
    cov = np.zeros((GRID.grid_h, GRID.grid_w))
    for r in range(GRID.grid_h):
        y0, y1 = (r * p - top) * sy, ((r + 1) * p - top) * sy
        y0, y1 = max(y0, 0.0), min(y1, float(h))
        for c in range(GRID.grid_w):
            x0, x1 = (c * p - left) * sx, ((c + 1) * p - left) * sx
            x0, x1 = max(x0, 0.0), min(x1, float(w))
            if y1 <= y0 or x1 <= x0:
                continue  # the cell is all padding
            ys = np.arange(math.floor(y0), math.ceil(y1))
            xs = np.arange(math.floor(x0), math.ceil(x1))
            fy = np.minimum(y1, ys + 1) - np.maximum(y0, ys)  # how much of each pixel row is inside
            fx = np.minimum(x1, xs + 1) - np.maximum(x0, xs)
            area = fy @ mask[np.ix_(ys, xs)].astype(np.float64) @ fx
            cov[r, c] = area / (p * sy * p * sx)  # over the cell's area in source pixels
    return cov


def blob_mask(h: int, w: int, rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """Discs and boxes at non-integer positions (object-like masks)."""
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    m = np.zeros((h, w), bool)
    for _ in range(n):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        r = rng.uniform(0.05, 0.3) * min(h, w)
        if rng.random() < 0.5:
            m |= (yy - cy) ** 2 + (xx - cx) ** 2 <= r**2
        else:
            m |= (np.abs(yy - cy) <= r) & (np.abs(xx - cx) <= 0.7 * r)
    return m


CAMERAS = [(96, 96), (256, 256), (96, 128), (360, 640)]


@pytest.mark.parametrize("shape", CAMERAS, ids=lambda s: f"{s[1]}x{s[0]}")
@pytest.mark.parametrize("tau", [0.0, 0.25, 0.5, 0.9])
def test_token_mask_matches_integrated_reference(shape, tau):
    rng = np.random.default_rng(hash((shape, tau)) % 2**32)
    rule = TokenMaskRule(tau=tau, fallback="none")  # the tau rule alone; the small-object fallback: test_grid
    for kind in ("blob", "noise"):
        mask = blob_mask(*shape, rng) if kind == "blob" else rng.random(shape) < 0.3
        ref = reference_coverage(mask)
        got = token_mask(mask, GRID, rule).reshape(16, 16)
        decided = np.abs(ref - tau) > 1e-6  # cells on the threshold itself are the slack's business
        want = (ref >= tau) & (ref > 0)
        assert np.array_equal(got[decided], want[decided]), f"{kind} mask, {shape}, tau {tau}"


def test_letterbox_640x360_matches_lerobot_and_pads_centred():
    h, w = 360, 640
    top, bottom, left, right = lerobot_geometry(h, w)
    assert (top, bottom, left, right) == (49, 175, 0, 224)  # 126 rows of image, 49 / 49 rows of padding
    full = token_mask(np.ones((h, w), bool), GRID, TokenMaskRule(tau=0.5)).reshape(16, 16)
    # Rows 0-2 and 13-15 are pure padding; rows 3 ([42, 56) vs 49) and 12 ([168, 182) vs 175) are exactly
    # half image: at tau 0.5 every cell of them counts, whatever the float noise in the overlap sums
    # (schemas.grid's bare `>=` keeps 4 of row 3's 16 cells).
    assert full.sum(axis=1).tolist() == [0, 0, 0] + [16] * 10 + [0] * 3
    assert not full[:3].any() and not full[13:].any()


@pytest.mark.parametrize(
    "shape", CAMERAS + [(480, 640), (100, 37), (720, 1280)], ids=lambda s: f"{s[1]}x{s[0]}"
)
def test_coverage_agrees_with_lerobot_resize_of_the_mask(shape):
    """Run lerobot's own resize on the mask, average each 14x14 patch: that bilinear estimate of the
    covered fraction agrees with the exact one (closely for object-like masks), and a cell lerobot fills
    with padding is never an object token."""
    h, w = shape
    rng = np.random.default_rng(h * 7919 + w)
    rule = TokenMaskRule(tau=0.5)
    disagree, total = 0, 0
    for _ in range(4):
        mask = blob_mask(h, w, rng)
        resized = resize_with_pad_torch(torch.from_numpy(mask.astype(np.float32))[None, :, :, None], 224, 224)
        pooled = resized[0, :, :, 0].numpy().reshape(16, 14, 16, 14).mean(axis=(1, 3))
        ours = reference_coverage(mask)
        assert np.abs(pooled - ours).mean() < 0.02
        got = token_cells(mask, GRID, rule)
        padding_only = resize_with_pad_torch(torch.ones(1, h, w, 1), 224, 224)[0, :, :, 0].numpy()
        padding_only = padding_only.reshape(16, 14, 16, 14).max(axis=(1, 3)) == 0
        assert not got[padding_only].any()
        decided = np.abs(pooled - 0.5) > 0.1
        disagree += int((got != (pooled >= 0.5))[decided].sum())
        total += int(decided.sum())
    assert disagree <= 0.01 * total


def test_dilation_grows_by_cells_but_never_into_padding():
    h, w = 360, 640
    mask = np.zeros((h, w), bool)
    mask[0:20, 300:340] = True  # a small object on the top edge: row 3 of the grid only
    plain = token_cells(mask, GRID, TokenMaskRule(tau=0.2))
    assert plain[3].any() and plain.sum(axis=1)[[0, 1, 2, 4]].sum() == 0
    grown = token_cells(mask, GRID, TokenMaskRule(tau=0.2, dilation=1))
    assert grown[4].sum() > 0  # one cell down
    assert not grown[:3].any()  # never up into the padding rows
    cols = np.flatnonzero(plain[3])
    assert np.flatnonzero(grown[3]).tolist() == list(range(cols[0] - 1, cols[-1] + 2))
    assert (grown >= plain).all()
    two = token_cells(mask, GRID, TokenMaskRule(tau=0.2, dilation=2))
    assert two[5].any() and not two[6].any() and not two[:3].any()


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(8, 300),
    w=st.integers(8, 300),
    seed=st.integers(0, 2**16),
    tau=st.sampled_from([0.0, 0.1, 0.5, 1.0]),
)
def test_rule_properties(h, w, seed, tau):
    """Area conservation (the covered cell area adds up to the mask's area on the canvas), coverage never
    above the cell's image content, and monotonicity in tau and in the mask."""
    from sam3d.schemas.grid import cell_coverage

    rng = np.random.default_rng(seed)
    mask = rng.random((h, w)) < rng.uniform(0.05, 0.9)
    cov = cell_coverage(mask, GRID)
    top, bottom, left, right = lerobot_geometry(h, w)
    canvas_area = mask.sum() * (bottom - top) / h * (right - left) / w
    assert math.isclose(cov.sum() * 196, canvas_area, rel_tol=1e-9, abs_tol=1e-6)
    content = cell_coverage(np.ones((h, w), bool), GRID)
    assert (cov <= content + 1e-9).all() and (cov >= 0).all()
    # Monotone in tau and in the mask: the tau rule alone (the small-object fallback is not monotone in tau).
    rule = TokenMaskRule(tau=tau, fallback="none")
    cells = token_cells(mask, GRID, rule)
    higher = TokenMaskRule(tau=min(1.0, tau + 0.2), fallback="none")
    assert (token_cells(mask, GRID, higher) <= cells).all()
    assert (token_cells(mask | (rng.random((h, w)) < 0.2), GRID, rule) >= cells).all()
    assert not cells[content == 0].any()
