"""Frames onto the model's device and masks back, batched: what the detector, SAM2 and the step share.

Frames cross to the device once per batch, as the `N H W 3` uint8 they were decoded as (a quarter of the
bytes of float32), and the processors (transformers 5's torchvision backends) resize and normalise them
there. Masks stay on the device: their area and tight box, and their RLE (`rle_encode_batch`, equal to
`sam3d.schemas.codec.rle_encode`), are computed there, and only those numbers cross back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def frames_to_device(images: Sequence[np.ndarray] | np.ndarray, device: str) -> list[Any]:
    """`N` frames (`H W 3` uint8 RGB) -> `N` tensors `3 H W` uint8 on `device`, moved in one copy per
    frame size (a camera's frames share one)."""
    import torch

    arrays = [np.asarray(im) for im in images]
    out: list[Any] = [None] * len(arrays)
    by_shape: dict[tuple[int, ...], list[int]] = {}
    for i, a in enumerate(arrays):
        by_shape.setdefault(a.shape, []).append(i)
    for idx in by_shape.values():
        block = torch.from_numpy(np.stack([arrays[i] for i in idx]))  # N H W 3 uint8, host
        block = block.to(device, non_blocking=True).permute(0, 3, 1, 2).contiguous()
        for j, i in enumerate(idx):
            out[i] = block[j]
    return out


def mask_stats(masks, extra=None) -> list[tuple]:
    """`N H W` bool tensor -> per mask (area in pixels, tight xyxy box or None), in one host transfer;
    with `extra` (an `N` tensor on the same device, e.g. SAM2's object logits) its values are appended to
    each tuple within that same transfer."""
    import torch

    n, h, w = masks.shape
    rows, cols = masks.any(dim=2), masks.any(dim=1)  # N H, N W
    ar_h = torch.arange(h, device=masks.device)
    ar_w = torch.arange(w, device=masks.device)
    big = torch.iinfo(torch.int64).max
    y0 = torch.where(rows, ar_h, big).amin(dim=1)
    y1 = torch.where(rows, ar_h, -1).amax(dim=1) + 1
    x0 = torch.where(cols, ar_w, big).amin(dim=1)
    x1 = torch.where(cols, ar_w, -1).amax(dim=1) + 1
    area = masks.reshape(n, -1).sum(dim=1)
    stats = torch.stack([area, x0, y0, x1, y1], dim=1)
    if extra is not None:  # float64 holds both the pixel counts and a float32/bf16 logit exactly
        stats = torch.cat([stats.double(), extra.reshape(n, 1).double()], dim=1)
    out = []
    for a, a0, b0, a1, b1, *rest in stats.tolist():
        box = (float(a0), float(b0), float(a1), float(b1)) if a else None
        out.append((int(a), box, *(float(v) for v in rest)))
    return out


def rle_encode_batch(masks) -> list[list[int]]:
    """`N H W` bool tensor -> `sam3d.schemas.codec.rle_encode` of each mask (column-major run lengths,
    starting with a possibly empty zero run), the runs computed on the masks' device."""
    import torch

    n, h, w = masks.shape
    if n == 0:
        return []
    size = h * w
    if size == 0:
        return [[] for _ in range(n)]
    flat = masks.transpose(1, 2).reshape(n, size)  # column-major per mask
    change = flat[:, 1:] != flat[:, :-1]
    k, pos = change.nonzero(as_tuple=True)  # sorted by mask, then position
    counts = change.sum(dim=1)  # changes per mask
    # Mask m's edges are [0, its change positions, size] and start at S_m = (changes before m) + 2m, so
    # its g-th change overall (g counted over all masks) lands at g + 2m + 1. Runs are consecutive edges'
    # gaps; the one across a mask boundary is skipped on the host.
    edges = torch.empty(k.numel() + 2 * n, dtype=torch.int64, device=masks.device)
    starts = torch.cumsum(counts + 2, dim=0) - (counts + 2)
    edges[starts] = 0
    edges[starts + counts + 1] = size
    edges[torch.arange(k.numel(), device=masks.device) + 2 * k + 1] = pos + 1
    runs = edges[1:] - edges[:-1]
    host = torch.cat([runs, counts, flat[:, 0].to(torch.int64)]).tolist()  # the one transfer
    nr = runs.numel()
    runs_h, counts_h, first = host[:nr], host[nr : nr + n], host[nr + n :]
    out, s = [], 0
    for m in range(n):
        r = runs_h[s : s + counts_h[m] + 1]
        s += counts_h[m] + 2
        out.append([0, *r] if first[m] else r)
    return out
