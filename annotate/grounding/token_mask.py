"""Pixel masks -> token masks on the student's image-token grid, through the geometry pi0 sees.

lerobot's pi0 (`PI0Policy._preprocess_images`) feeds every camera through `resize_with_pad_torch`
(`lerobot/policies/common/vla_utils.py`): the frame is scaled by `1 / ratio`, `ratio = max(W / S, H / S)`
(S = 224), to `int(H / ratio) x int(W / ratio)` with bilinear interpolation, then padded with black
**centred** (the odd pixel goes to the bottom / right). SigLIP cuts the 224 x 224 image into 14 x 14
patches, the 16 x 16 grid in raster order. A non-square camera is letterboxed: cells over the padding show
no image and are never object tokens. The arithmetic is the store contract's (`sam3d.schemas.grid.Letterbox`).

The rule (`sam3d.schemas.manifest.TokenMaskRule`, recorded in the manifest):
- a cell is an object token when the mask covers at least `tau` of the cell's area, and more than nothing
  (so `tau = 0` means "any overlap"). The area is integrated exactly from the full-resolution mask, each
  pixel a rectangle on the letterboxed canvas (`sam3d.schemas.grid.cell_coverage`);
- the comparison allows 1e-9 of slack: the overlap sums carry float noise (a 640x360 frame's half-image
  row sums to 0.49999999999999 in some cells and 0.50000000000002 in others), and a rule must not split
  one row of identically covered cells;
- `dilation = d` grows the result by d cells (3x3 square, 8-connected, d times), never onto cells that hold
  no image (`sam3d.schemas.grid.valid_cells`).
"""

from __future__ import annotations

import numpy as np

from sam3d.schemas import grid as grid_lib
from sam3d.schemas.grid import Letterbox
from sam3d.schemas.manifest import StudentGrid, TokenMaskRule


def letterbox(height: int, width: int, grid: StudentGrid = StudentGrid()) -> Letterbox:
    """Where a `height x width` camera lands in pi0's input (validates the frame size)."""
    if height <= 0 or width <= 0:
        raise ValueError(f"camera frame must be non-empty, got {height}x{width}")
    return Letterbox.of(height, width, grid.input_size, grid.input_size)


def token_cells(
    mask: np.ndarray, rule: TokenMaskRule = TokenMaskRule(), grid: StudentGrid = StudentGrid()
) -> np.ndarray:
    """`H W` bool pixel mask -> `grid_h grid_w` bool object cells (the module docstring's rule)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be H x W, got shape {mask.shape}")
    letterbox(*mask.shape, grid)
    return grid_lib.token_cells(mask, grid, rule)


def token_mask(
    mask: np.ndarray | None,
    rule: TokenMaskRule = TokenMaskRule(),
    grid: StudentGrid = StudentGrid(),
    frame_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """`H W` bool pixel mask -> `L` bool token mask (L = grid_h * grid_w, raster order). `None` (no target)
    -> all False. `frame_shape`, when given, must match the mask."""
    if mask is None:
        return np.zeros(grid.tokens_per_camera, dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if frame_shape is not None and tuple(mask.shape) != tuple(frame_shape):
        raise ValueError(
            f"mask is {mask.shape[0]}x{mask.shape[1]}, frame is {frame_shape[0]}x{frame_shape[1]}"
        )
    return token_cells(mask, rule, grid).ravel()
