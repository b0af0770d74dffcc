"""Where the teacher's tokens sit in the camera frame, and how they are resampled onto the student's grid.

The teacher sees a square **window** of the frame (frame pixel coordinates, out-of-frame parts zero):
- `full`: SAM 3D's full-frame branch, `pad_to_square_centered` (`img_processing.py`): the frame padded with
  zeros to `max(H, W)`, the first `diff // 2` rows (or columns) on top (left), the rest below (right).
- `crop`: SAM 3D's `crop_around_mask_with_padding(box_size_factor=1.2, padding_factor=0)` with the box of
  `compute_mask_bbox` (`img_and_mask_transforms.py`), reproduced to the pixel.
The window is resized to 518 px, so teacher token `(i, j)` of the `G x G` grid (G = 37) is centred at
`(y0 + (i + 0.5) * side / G, x0 + (j + 0.5) * side / G)` in the frame.

The student (pi0) letterboxes the frame into 224 x 224 (`sam3d.schemas.grid.Letterbox`): cell `(r, c)` of its
16 x 16 grid is centred at canvas pixel `((r + 0.5) * 14, (c + 0.5) * 14)`, which maps back into the frame
through the letterbox's offset and scale. Cells over the letterbox padding show no image and get no target.

Resampling (the seed's "resize to 16 x 16 by bilinear interpolation") is done per axis as a `16 x G` matrix:
each student cell centre becomes a fractional position on the teacher grid, and the weights are exactly
those of `torch.nn.functional.interpolate(mode="bilinear", align_corners=False)` (or, with antialias, its
triangle filter widened to the output cell size, truncated and renormalised at the borders). Teacher rows
and columns whose centre lies outside the frame (the `full` window's padding, the `crop` window's
out-of-frame part) are dropped first: positions are clamped to the kept range, as `interpolate` clamps to
its input's edges; a student cell whose centre lies outside a `crop` window takes the window's nearest
tokens the same way, so every object cell gets a target. When the window and the student's grid cover the same square (a square frame in
`full` mode), the matrices equal `interpolate`'s from G to 16 exactly, which the tests check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sam3d.schemas.crop import Window, crop_window, full_window  # noqa: F401  (re-exported: the teacher's geometry)
from sam3d.schemas.grid import Letterbox, valid_cells
from sam3d.schemas.manifest import StudentGrid


def student_centres(n_src: int, resized: int, pad: int, n_cells: int, patch: int) -> np.ndarray:
    """Frame coordinate (pixels, continuous) of each student cell centre along one axis."""
    canvas = (np.arange(n_cells, dtype=np.float64) + 0.5) * patch
    return (canvas - pad) * (n_src / resized)


def axis_matrix(
    positions: np.ndarray, n_in: int, keep: tuple[int, int], scale: float, antialias: bool
) -> np.ndarray:
    """`len(positions) x n_in` resampling weights. `positions` are fractional input indices (input token k
    sits at k); `keep = (k0, k1)` is the input range used; `scale` the output cell size in input units."""
    k0, k1 = keep
    if not 0 <= k0 < k1 <= n_in:
        raise ValueError(f"empty or out-of-range kept range {keep} for {n_in} teacher tokens")
    out = np.zeros((len(positions), n_in), np.float64)
    k = np.arange(k0, k1, dtype=np.float64)
    for o, u in enumerate(positions):
        if antialias and scale > 1.0:
            # interpolate(antialias=True)'s bilinear filter: a triangle of half-width `scale`.
            w = np.clip(1.0 - np.abs(k - u) / scale, 0.0, None)
            if w.sum() > 0:
                out[o, k0:k1] = w / w.sum()
                continue
        uc = min(max(u, k0), k1 - 1)
        i0 = int(np.floor(uc))
        i1 = min(i0 + 1, k1 - 1)
        frac = uc - i0
        out[o, i0] += 1.0 - frac
        out[o, i1] += frac
    return out


@dataclass(frozen=True)
class Resampling:
    """How one frame's `G x G` teacher grid maps onto the student's `h x w` grid."""

    rows: np.ndarray  # grid_h x G
    cols: np.ndarray  # grid_w x G
    valid: np.ndarray  # grid_h*grid_w bool: student cells that get a target


def resampling(
    frame_shape: tuple[int, int],
    window: Window,
    teacher_grid: int,
    grid: StudentGrid,
    antialias: bool = False,
) -> Resampling:
    """The resampling matrices and validity for a frame of `frame_shape` (H, W) seen through `window`."""
    h, w = frame_shape
    g = teacher_grid
    lb = Letterbox.of(h, w, grid.input_size, grid.input_size)
    ys = student_centres(h, lb.resized_h, lb.pad_top, grid.grid_h, grid.patch_size)
    xs = student_centres(w, lb.resized_w, lb.pad_left, grid.grid_w, grid.patch_size)
    cell = window.side / g  # frame pixels per teacher token
    u = (ys - window.y0) / cell - 0.5  # fractional teacher row of each student row centre
    v = (xs - window.x0) / cell - 0.5
    # Teacher tokens whose centre lies in the frame: the padding rows/columns are dropped.
    centres = window.y0 + (np.arange(g) + 0.5) * cell, window.x0 + (np.arange(g) + 0.5) * cell
    keep_r = np.flatnonzero((centres[0] >= 0) & (centres[0] < h))
    keep_c = np.flatnonzero((centres[1] >= 0) & (centres[1] < w))
    if keep_r.size == 0 or keep_c.size == 0:
        raise ValueError(f"teacher window {window.box} does not overlap the {h}x{w} frame")
    scale_y = grid.patch_size * (h / lb.resized_h) / cell
    scale_x = grid.patch_size * (w / lb.resized_w) / cell
    rows = axis_matrix(u, g, (int(keep_r[0]), int(keep_r[-1]) + 1), scale_y, antialias)
    cols = axis_matrix(v, g, (int(keep_c[0]), int(keep_c[-1]) + 1), scale_x, antialias)
    # Every cell that shows image gets a target: a cell whose centre lies outside a crop window takes the
    # window's nearest kept tokens (positions are clamped), so no object cell of a small object, whose
    # cells reach past its 1.2x box, is ever left without one.
    valid = valid_cells((h, w), grid)
    return Resampling(rows.astype(np.float32), cols.astype(np.float32), valid.ravel())
