"""Teacher geometry: SAM 3D's input windows reproduced to the pixel, and the 37 x 37 -> 16 x 16 resampling
checked against `torch.nn.functional.interpolate` and against where the student actually sees each cell."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import torchvision.transforms as T
import torchvision.transforms.functional as TF

from sam3d.annotate.teacher.geometry import axis_matrix, crop_window, full_window, resampling
from sam3d.annotate.teacher.teacher import IMAGENET_MEAN, IMAGENET_STD, resample_to_student
from sam3d.schemas.grid import Letterbox, valid_cells
from sam3d.schemas.manifest import StudentGrid

G = 37
GRID = StudentGrid()


def _sam3d_reference(frame: np.ndarray, box: tuple[int, int, int, int] | None) -> torch.Tensor:
    """SAM 3D's preprocessing written from its sources (pipeline.yaml's img_transform, `pad_to_square_centered`,
    `crop_around_mask_with_padding(1.2, 0.0)`), with torchvision's own crop and Resize."""
    x = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
    if box is not None:
        x1, y1, x2, y2 = box
        x = TF.crop(x, y1, x1, y2 - y1, x2 - x1)  # zero-pads what lies outside the frame
    h, w = x.shape[-2:]
    diff = abs(h - w)
    pad1, pad2 = diff // 2, diff - diff // 2
    x = F.pad(x, (pad1, pad2, 0, 0) if h > w else (0, 0, pad1, pad2))
    x = T.Resize(518)(x)
    return T.Normalize(IMAGENET_MEAN, IMAGENET_STD)(x)


def _sam3d_bbox(mask: np.ndarray, factor: float = 1.2) -> tuple[int, int, int, int]:
    """`compute_mask_bbox` as upstream writes it."""
    idx = torch.nonzero(torch.from_numpy(mask))
    min_x, min_y = idx[:, 1].min().item(), idx[:, 0].min().item()
    max_x, max_y = idx[:, 1].max().item(), idx[:, 0].max().item()
    cx, cy = (min_x + max_x) / 2, (min_y + max_y) / 2
    size = int(max(max_x - min_x, max_y - min_y, 2) * factor)
    return (int(cx - size // 2), int(cy - size // 2), int(cx + size // 2), int(cy + size // 2))


@pytest.mark.parametrize("shape", [(96, 128), (128, 96), (97, 128), (256, 256), (600, 800)])
def test_full_window_is_sam3d_pad_to_square(tiny_teacher, shape):
    frame = np.random.default_rng(0).integers(0, 256, size=shape + (3,), dtype=np.uint8)
    ours = tiny_teacher.preprocess(frame, full_window(*shape))
    # Upscaling skips torchvision's antialias kernel (same weights): float rounding only, 1e-4 after the
    # ImageNet std is about 2e-5 of the pixel range. A half-pixel shift would differ by ~1e-1.
    torch.testing.assert_close(ours, _sam3d_reference(frame, None), atol=1e-4, rtol=0)


@pytest.mark.parametrize(
    "rect",
    [(30, 50, 40, 70), (0, 0, 13, 22), (0, 0, 21, 4), (80, 100, 96, 128), (10, 0, 20, 128)],
    ids=["middle", "top-left", "half-pixel-top-left", "bottom-right", "full-width"],
)
def test_crop_window_is_sam3d_mask_box_crop(tiny_teacher, rect):
    y0, x0, y1, x1 = rect
    frame = np.random.default_rng(1).integers(0, 256, size=(96, 128, 3), dtype=np.uint8)
    mask = np.zeros((96, 128), bool)
    mask[y0:y1, x0:x1] = True
    win = crop_window(mask)
    box = _sam3d_bbox(mask)
    assert (win.content or win.box) == box
    ours = tiny_teacher.preprocess(frame, win)
    torch.testing.assert_close(ours, _sam3d_reference(frame, box), atol=1e-4, rtol=0)


@pytest.mark.parametrize("n_in,n_out", [(37, 16), (20, 7), (5, 16), (16, 16)])
@pytest.mark.parametrize("antialias", [False, True])
def test_axis_matrix_is_interpolate(n_in, n_out, antialias):
    scale = n_in / n_out
    u = (np.arange(n_out) + 0.5) * scale - 0.5
    r = torch.from_numpy(axis_matrix(u, n_in, (0, n_in), scale, antialias))
    x = torch.randn(n_in, n_in, dtype=torch.float64)
    ref = F.interpolate(
        x[None, None], size=(n_out, n_out), mode="bilinear", align_corners=False, antialias=antialias
    )
    torch.testing.assert_close(r @ x @ r.T, ref[0, 0], atol=1e-6, rtol=0)
    torch.testing.assert_close(r.sum(1), torch.ones(n_out, dtype=torch.float64))


@pytest.mark.parametrize("side", [96, 224, 256, 480])
@pytest.mark.parametrize("antialias", [False, True])
def test_square_frame_full_mode_is_plain_interpolate(side, antialias):
    """A square frame in full mode: window, teacher grid and student grid cover the same square, so the
    resampling is exactly the seed's `interpolate(37 -> 16)`, then normalise."""
    plan = resampling((side, side), full_window(side, side), G, GRID, antialias)
    tokens = torch.randn(2, G, G, 24)
    ours = resample_to_student([plan, plan], tokens)
    ref = F.interpolate(
        tokens.permute(0, 3, 1, 2), size=(16, 16), mode="bilinear", align_corners=False, antialias=antialias
    )
    ref = F.normalize(ref.flatten(2).transpose(1, 2), dim=-1)
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)
    assert plan.valid.all()


def _student_centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    lb = Letterbox.of(h, w, 224, 224)
    c = (np.arange(16) + 0.5) * 14
    return (c - lb.pad_top) * h / lb.resized_h, (c - lb.pad_left) * w / lb.resized_w


@pytest.mark.parametrize("shape", [(96, 128), (128, 96), (480, 640), (720, 1280), (97, 131), (256, 256)])
def test_full_mode_tokens_land_where_the_student_sees_them(shape):
    """Give every teacher token its own frame coordinates (a linear field, which bilinear resampling
    reproduces exactly): after resampling, each valid student cell must hold its own centre's coordinates."""
    h, w = shape
    side, pad1 = max(h, w), abs(h - w) // 2
    ty = (np.arange(G) + 0.5) * side / G - (pad1 if w > h else 0)  # SAM 3D pads top/left by diff // 2
    tx = (np.arange(G) + 0.5) * side / G - (pad1 if h > w else 0)
    plan = resampling(shape, full_window(h, w), G, GRID)
    sy, sx = _student_centres(h, w)
    got_y, got_x = plan.rows.astype(np.float64) @ ty, plan.cols.astype(np.float64) @ tx
    # Teacher rows/cols over the padding are dropped: the field is clamped to the first/last kept centre.
    ky, kx = ty[(ty >= 0) & (ty < h)], tx[(tx >= 0) & (tx < w)]
    np.testing.assert_allclose(got_y, np.clip(sy, ky.min(), ky.max()), atol=1e-3)
    np.testing.assert_allclose(got_x, np.clip(sx, kx.min(), kx.max()), atol=1e-3)
    valid = plan.valid.reshape(16, 16)
    np.testing.assert_array_equal(valid, valid_cells(shape, GRID))
    # Nearly all valid cells sit strictly inside the kept teacher range (no clamping at all).
    rows_in = (sy >= ky.min()) & (sy <= ky.max())
    assert rows_in[valid.any(1)].mean() >= 0.8


@pytest.mark.parametrize("rect", [(30, 50, 60, 90), (0, 0, 30, 40), (60, 90, 96, 128)])
def test_crop_mode_tokens_warp_back_to_frame_coordinates(rect):
    h, w = 96, 128
    mask = np.zeros((h, w), bool)
    mask[rect[0] : rect[2], rect[1] : rect[3]] = True
    win = crop_window(mask)
    ty = win.y0 + (np.arange(G) + 0.5) * win.side / G
    tx = win.x0 + (np.arange(G) + 0.5) * win.side / G
    plan = resampling((h, w), win, G, GRID)
    sy, sx = _student_centres(h, w)
    valid = plan.valid.reshape(16, 16)
    # Every image cell gets a target: outside the crop, the crop's nearest tokens (clamped positions).
    np.testing.assert_array_equal(valid, valid_cells((h, w), GRID))
    assert valid.sum() >= 4
    ky, kx = ty[(ty >= 0) & (ty < h)], tx[(tx >= 0) & (tx < w)]
    got_y, got_x = plan.rows.astype(np.float64) @ ty, plan.cols.astype(np.float64) @ tx
    r, c = np.nonzero(valid)
    np.testing.assert_allclose(got_y[r], np.clip(sy[r], ky.min(), ky.max()), atol=1e-3)
    np.testing.assert_allclose(got_x[c], np.clip(sx[c], kx.min(), kx.max()), atol=1e-3)
    # Every object cell has a target, wherever the 1.2x box ends.
    from sam3d.schemas.grid import token_mask
    from sam3d.schemas.manifest import TokenMaskRule

    assert not (token_mask(mask, GRID, TokenMaskRule()) & ~plan.valid).any()
