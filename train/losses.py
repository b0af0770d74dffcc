"""The alignment loss, in one place.

    L_align = mean over object tokens t of || n(P(S_t)) - n(T_t) ||^2          (reduction "sum": default)

with n the L2 normalisation per token, P the projector, S the student's layer-m image tokens and T the
teacher tokens resampled to the student grid. The squared distance is summed over the D_T channels, so
per token it equals 2 (1 - cos) and lies in [0, 4]; the mean is over every object token of the batch
(all samples and cameras together), so a sample contributes in proportion to its object's size.
Reduction "mean" also divides by D_T: exactly `torch.nn.functional.mse_loss` over the masked elements,
the seed paper's literal `MSE(Norm(P(S))[M], Norm(T)[M])`; scale alpha by D_T to compare the two.
Spatial Forcing's alpha 0.5 on (1 - cos) equals alpha 0.25 here. A batch with no object token gives 0
(with a gradient path), never NaN.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

Reduction = Literal["sum", "mean"]


def masked_normalized_mse(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, reduction: Reduction = "sum"
) -> torch.Tensor:
    """pred `B N D` (N = V*L student image tokens); mask `B N` bool; target either dense `B N D` or sparse
    `K D` with K = mask.sum(), in the order of `mask.nonzero()` (batch, camera, raster), as the store
    reader returns it. Targets are normalised here too, so stored targets need not be exactly unit."""
    mask = mask.bool()
    picked = pred[mask]  # K D
    if target.dim() == pred.dim():
        target = target[mask]
    if target.shape != picked.shape:
        raise ValueError(
            f"{target.shape[0]} targets for {picked.shape[0]} object tokens (dims {target.shape[-1]} vs {picked.shape[-1]})"
        )
    if picked.shape[0] == 0:
        return pred.sum() * 0.0
    diff = F.normalize(picked.float(), dim=-1) - F.normalize(target.float(), dim=-1)
    per_token = diff.pow(2).sum(-1)
    if reduction == "mean":
        per_token = per_token / picked.shape[-1]
    return per_token.mean()
