"""The student's image geometry, as the store records it: where a camera's pixels land on pi0's token grid.

lerobot's pi0 (`lerobot.policies.common.vla_utils.resize_with_pad_torch`, an exact copy of openpi's)
scales a camera frame by `1 / max(W/out_w, H/out_h)`, truncates the scaled size to integers, and pads it
centred (the odd pixel at the bottom/right) with black to `out_h x out_w`. `Letterbox` reproduces that
arithmetic so token masks line up with the tokens the student sees; padded cells are never object tokens.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sam3d.schemas.manifest import StudentGrid, TokenMaskRule


@dataclass(frozen=True)
class Letterbox:
    src_h: int
    src_w: int
    out_h: int
    out_w: int
    resized_h: int
    resized_w: int
    pad_top: int
    pad_left: int

    @classmethod
    def of(cls, src_h: int, src_w: int, out_h: int, out_w: int) -> Letterbox:
        ratio = max(src_w / out_w, src_h / out_h)
        rh, rw = int(src_h / ratio), int(src_w / ratio)
        return cls(src_h, src_w, out_h, out_w, rh, rw, (out_h - rh) // 2, (out_w - rw) // 2)


def _overlap(n_src: int, resized: int, pad: int, n_cells: int, cell: int) -> np.ndarray:
    """`n_src n_cells`: length of overlap between source pixel k's footprint on the padded canvas and cell c."""
    scale = resized / n_src
    lo = pad + np.arange(n_src) * scale
    hi = lo + scale
    c_lo = np.arange(n_cells) * cell
    c_hi = c_lo + cell
    return np.clip(np.minimum(hi[:, None], c_hi[None, :]) - np.maximum(lo[:, None], c_lo[None, :]), 0.0, None)


def cell_coverage(mask: np.ndarray, grid: StudentGrid) -> np.ndarray:
    """`H W` bool pixel mask -> `grid_h grid_w` fraction of each token cell's area the mask covers, on the
    letterboxed canvas (area-exact: each source pixel is a rectangle on the canvas)."""
    h, w = mask.shape
    lb = Letterbox.of(h, w, grid.input_size, grid.input_size)
    oy = _overlap(h, lb.resized_h, lb.pad_top, grid.grid_h, grid.patch_size)
    ox = _overlap(w, lb.resized_w, lb.pad_left, grid.grid_w, grid.patch_size)
    covered = oy.T @ np.asarray(mask, dtype=np.float64) @ ox
    return covered / float(grid.patch_size**2)


# Overlap sums carry float noise (a 640x360 frame's half-image row sums to 0.49999999999999 in some cells
# and 0.50000000000002 in others): a rule must not split one row of identically covered cells.
SLACK = 1e-9


def token_cells(mask: np.ndarray, grid: StudentGrid, rule: TokenMaskRule) -> np.ndarray:
    """`H W` bool -> `grid_h grid_w` bool: cells covered >= tau (and more than nothing, so tau = 0 means any
    overlap). When the mask is non-empty but no cell reaches tau (an object smaller than about half a cell)
    and `rule.fallback` is "best-covered", the best-covered cell(s) and every cell covered at least
    `rule.fallback_floor` become its tokens instead: a detected object never goes without tokens. Then grown
    by `rule.dilation` cells (a 3x3 square, that many times), never onto cells that show only letterbox
    padding."""
    return _token_cells(mask, grid, rule)[0]


def _token_cells(mask: np.ndarray, grid: StudentGrid, rule: TokenMaskRule) -> tuple[np.ndarray, bool]:
    """(cells, whether the small-object fallback chose them)."""
    cov = cell_coverage(mask, grid)
    cells = (cov >= rule.tau - SLACK) & (cov > SLACK)
    fallback = False
    if not cells.any() and rule.fallback == "best-covered":
        best = float(cov.max(initial=0.0))
        if best > SLACK:  # the mask covers some image: take its best cells
            cells = (cov >= best - SLACK) | ((cov >= rule.fallback_floor - SLACK) & (cov > SLACK))
            fallback = True
    if rule.dilation:
        from scipy.ndimage import binary_dilation

        cells = binary_dilation(cells, iterations=rule.dilation, structure=np.ones((3, 3), bool))
        cells &= valid_cells(mask.shape, grid)
    return cells, fallback


def is_small_object(mask: np.ndarray, grid: StudentGrid, rule: TokenMaskRule) -> bool:
    """True when `mask` is non-empty but covers no cell by `rule.tau`: the frame's tokens come from the
    small-object fallback (or, with `fallback="none"`, it has none). What `frames_small_object` counts."""
    if not np.asarray(mask, bool).any():
        return False
    cov = cell_coverage(mask, grid)
    return not ((cov >= rule.tau - SLACK) & (cov > SLACK)).any()


def token_mask(mask: np.ndarray, grid: StudentGrid, rule: TokenMaskRule) -> np.ndarray:
    """`H W` bool -> `grid_h*grid_w` bool token mask in raster order (`token_cells`, flattened)."""
    return token_cells(mask, grid, rule).ravel()


def empty_target_rows(table) -> list[int]:
    """Row numbers of a frame table (a pyarrow Table or a mapping of columns, `FRAME_ROWS_SCHEMA`) whose
    `has_target` is true and whose token mask is empty: a detected object without supervision, which the
    store contract forbids (`sam3d verify` reports it)."""
    cols = table if isinstance(table, Mapping) else table.to_pydict()
    has, bits = cols["has_target"], cols["token_mask"]
    return [i for i, (h, b) in enumerate(zip(has, bits, strict=True)) if h and not any(b)]


def valid_cells(shape: tuple[int, int], grid: StudentGrid) -> np.ndarray:
    """`grid_h grid_w` bool: cells that hold any image (not only letterbox padding)."""
    return cell_coverage(np.ones(shape, bool), grid) > 0


def small_object_count(rows, grid: StudentGrid, rule: TokenMaskRule) -> int:
    """How many frame rows (dicts of `FRAME_ROWS_SCHEMA`, e.g. the grounding step's) have a target whose
    mask covers no cell by tau: the rows whose tokens the small-object fallback made (`frames_small_object`
    in the annotate summary)."""
    from sam3d.schemas import codec

    n = 0
    for row in rows:
        if row["has_target"] and row["mask_rle"]:
            mask = codec.rle_decode(row["mask_rle"], (row["mask_height"], row["mask_width"]))
            n += is_small_object(mask, grid, rule)
    return n
