"""The teacher's window on a camera frame: SAM 3D's full-frame square and its 1.2x mask-box crop, to the
pixel (`sam3d.annotate.teacher.geometry` explains how tokens map back). Here, in the contract, because the
scorer of stage one (`sam3d eval annotate`) measures how much of the true object the crop shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Window:
    """The square region `[x0, x0 + side) x [y0, y0 + side)` of the frame (pixels) the teacher sees. Only
    frame pixels inside `content` (xyxy; the whole window when None) are shown, the rest is zero."""

    x0: int
    y0: int
    side: int
    content: tuple[int, int, int, int] | None = None

    @property
    def box(self) -> tuple[int, int, int, int]:
        """xyxy in frame pixels (may reach outside the frame)."""
        return (self.x0, self.y0, self.x0 + self.side, self.y0 + self.side)


def full_window(height: int, width: int) -> Window:
    """SAM 3D's `pad_to_square_centered`: the first `diff // 2` pad rows/columns go on top/left."""
    side = max(height, width)
    pad1 = abs(height - width) // 2
    return Window(x0=-pad1 if height > width else 0, y0=-pad1 if width > height else 0, side=side)


def crop_window(mask: np.ndarray, box_size_factor: float = 1.2) -> Window:
    """SAM 3D's `compute_mask_bbox(mask, 1.2)`: a square of side `2 * (int(1.2 * max(w, h, 2)) // 2)` around
    the centre of the mask's bounding box (inclusive pixel indices, `int()` truncation as upstream).

    Upstream refuses a box under 2 px (`BoundingBoxError`); here the 2 px floor it already applies to the
    size is kept instead, since a frame only reaches the teacher when the token mask found object cells."""
    ys, xs = np.nonzero(np.asarray(mask, dtype=bool))
    if ys.size == 0:
        raise ValueError("crop mode needs a non-empty object mask")
    min_x, max_x, min_y, max_y = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    cx, cy = (min_x + max_x) / 2, (min_y + max_y) / 2
    size = int(max(max_x - min_x, max_y - min_y, 2) * box_size_factor)
    x1, y1 = int(cx - size // 2), int(cy - size // 2)
    x2, y2 = int(cx + size // 2), int(cy + size // 2)
    # The box is square unless it starts left of / above the frame at a half-pixel centre: int() truncates
    # toward zero, so that side comes out one pixel short. SAM 3D then pads the crop to a square (centred,
    # zeros), which can hide one real column/row of the frame: `content` keeps that exact.
    w, h = x2 - x1, y2 - y1
    side = max(w, h)
    return Window(x0=x1 - (side - w) // 2, y0=y1 - (side - h) // 2, side=side, content=(x1, y1, x2, y2))
