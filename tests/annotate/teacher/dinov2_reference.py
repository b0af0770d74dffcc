"""DINOv2 with registers as SAM 3D loads it (torch hub's `dinov2_vitl14_reg`), written for the tests from
facebookresearch/dinov2's definition in plain torch on a hub-layout state dict: no timm, no transformers,
nothing of the project's. The project's teacher runs timm's `VisionTransformer`; this is the reference
its tokens are held to.

What the hub model does (`dinov2/models/vision_transformer.py`, `dinov2/layers/`, `dinov2/hub/backbones.py`):
- `_make_dinov2_model`: img_size 518, patch 14, LayerScale `init_values=1.0`, an MLP FFN; for the `_reg`
  models `num_register_tokens=4`, `interpolate_antialias=True`, `interpolate_offset=0.0`.
- `PatchEmbed`: `Conv2d(3, D, kernel 14, stride 14)`, flattened to `B N D` in raster order.
- `prepare_tokens_with_masks`: cls token ahead of the patch tokens, then `pos_embed` (with a CLS
  position, index 0) added to both, then the registers inserted after the cls token: they have no position.
- `interpolate_pos_encoding(x, w, h)` (`w, h = x.shape[2:]`, i.e. height and width): returned unchanged
  when the patch count equals the trained one and the input is square (so at 518 px on a 37 x 37 grid it
  never interpolates); otherwise the patch positions are resized bicubically on the grid, to an explicit
  size when `interpolate_offset` is 0 (the `_reg` models) or by the scale factor `(grid + offset) / M`
  (DINOv2's other models, offset 0.1), antialiased as `interpolate_antialias` says.
- `Block` (eval): `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`; LayerNorm eps 1e-6; attention
  with a fused `qkv` Linear (bias), heads of `D / num_heads`, softmax(q k^T / sqrt(d)) v, `proj` Linear;
  MLP `fc2(GELU(fc1(x)))` with the exact (erf) GELU; LayerScale multiplies by `gamma`.
- `forward_features`: the final `norm`, `x_norm_patchtokens` = the tokens after cls and the registers.

`MISTAKES` are deliberate misreadings of that definition, for showing that the comparison can fail.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

EPS = 1e-6  # DINOv2's norm_layer: partial(nn.LayerNorm, eps=1e-6)
MISTAKES = (
    "no-layerscale",  # ls1/ls2 read as identities (as for init_values=None)
    "registers-before-pos",  # registers join before the position embedding, sharing the CLS position
    "legacy-interpolation",  # DINOv2's older default: scale factor (grid + 0.1) / M, no antialias
)


def hub_weights(
    *, dim: int, depth: int, grid: int, patch: int = 14, regs: int = 4, mlp_ratio: float = 4.0, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Random weights under the hub model's state-dict names, at unit scale so every part shows: LayerScale
    gammas away from 1, norms away from (1, 0), token embeddings as large as the patch embeddings."""
    gen = torch.Generator().manual_seed(seed)

    def randn(*shape, scale=1.0):
        return torch.randn(*shape, generator=gen) * scale

    hidden = int(dim * mlp_ratio)
    sd = {
        "cls_token": randn(1, 1, dim, scale=0.5),
        "pos_embed": randn(1, 1 + grid * grid, dim, scale=0.5),
        "register_tokens": randn(1, regs, dim, scale=0.5),
        "mask_token": torch.zeros(1, dim),
        "patch_embed.proj.weight": randn(dim, 3, patch, patch, scale=1 / (3 * patch * patch) ** 0.5),
        "patch_embed.proj.bias": randn(dim, scale=0.02),
        "norm.weight": 1 + randn(dim, scale=0.1),
        "norm.bias": randn(dim, scale=0.1),
    }
    for i in range(depth):
        b = f"blocks.{i}."
        sd |= {
            b + "norm1.weight": 1 + randn(dim, scale=0.1),
            b + "norm1.bias": randn(dim, scale=0.1),
            b + "attn.qkv.weight": randn(3 * dim, dim, scale=dim**-0.5),
            b + "attn.qkv.bias": randn(3 * dim, scale=0.02),
            b + "attn.proj.weight": randn(dim, dim, scale=dim**-0.5),
            b + "attn.proj.bias": randn(dim, scale=0.02),
            b + "ls1.gamma": 0.25 + 0.5 * torch.rand(dim, generator=gen),
            b + "norm2.weight": 1 + randn(dim, scale=0.1),
            b + "norm2.bias": randn(dim, scale=0.1),
            b + "mlp.fc1.weight": randn(hidden, dim, scale=dim**-0.5),
            b + "mlp.fc1.bias": randn(hidden, scale=0.02),
            b + "mlp.fc2.weight": randn(dim, hidden, scale=hidden**-0.5),
            b + "mlp.fc2.bias": randn(dim, scale=0.02),
            b + "ls2.gamma": 0.25 + 0.5 * torch.rand(dim, generator=gen),
        }
    return sd


def position_embedding(
    pos_embed: torch.Tensor, rows: int, cols: int, *, offset: float = 0.0, antialias: bool = True
) -> torch.Tensor:
    """`1 (1 + rows*cols) D`: the hub's positions for a `rows x cols` patch grid (CLS position first)."""
    n = pos_embed.shape[1] - 1
    if rows * cols == n and rows == cols:
        return pos_embed  # the trained grid: used as stored
    side = math.isqrt(n)
    assert side * side == n, "DINOv2's positions form a square grid"
    grid = pos_embed[:, 1:].float().reshape(1, side, side, -1).permute(0, 3, 1, 2)  # 1 D M M
    if offset:
        size = {"scale_factor": ((rows + offset) / side, (cols + offset) / side)}
    else:
        size = {"size": (rows, cols)}
    grid = F.interpolate(grid, mode="bicubic", antialias=antialias, **size)
    assert grid.shape[-2:] == (rows, cols)
    patches = grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
    return torch.cat([pos_embed[:, :1].float(), patches], 1).to(pos_embed.dtype)


def _block(sd: dict, b: str, x: torch.Tensor, heads: int, layerscale: bool) -> torch.Tensor:
    batch, n, dim = x.shape

    def scale(key, y):
        return y * sd[key] if layerscale else y

    h = F.layer_norm(x, (dim,), sd[b + "norm1.weight"], sd[b + "norm1.bias"], EPS)
    qkv = F.linear(h, sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"])
    q, k, v = qkv.reshape(batch, n, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)  # each B heads N d
    weights = torch.softmax((q @ k.transpose(-2, -1)) / math.sqrt(dim // heads), dim=-1)
    attended = (weights @ v).transpose(1, 2).reshape(batch, n, dim)
    x = x + scale(b + "ls1.gamma", F.linear(attended, sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"]))
    h = F.layer_norm(x, (dim,), sd[b + "norm2.weight"], sd[b + "norm2.bias"], EPS)
    h = F.gelu(F.linear(h, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"]))
    return x + scale(b + "ls2.gamma", F.linear(h, sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"]))


def dinov2_patch_tokens(
    sd: dict[str, torch.Tensor], images: torch.Tensor, *, heads: int, mistake: str | None = None
) -> torch.Tensor:
    """`B 3 H W` normalised images -> `x_norm_patchtokens`, `B (H/p * W/p) D`, of the hub model with weights
    `sd` (hub names). `mistake`: one of `MISTAKES`, to read the definition wrongly on purpose."""
    assert mistake is None or mistake in MISTAKES, mistake
    weight = sd["patch_embed.proj.weight"]
    patch, dim = weight.shape[-1], weight.shape[0]
    regs = sd["register_tokens"].expand(images.shape[0], -1, -1)
    x = F.conv2d(images, weight, sd["patch_embed.proj.bias"], stride=patch)  # B D rows cols
    rows, cols = x.shape[-2:]
    x = x.flatten(2).transpose(1, 2)
    cls = sd["cls_token"].expand(images.shape[0], -1, -1)
    legacy = mistake == "legacy-interpolation"
    pos = position_embedding(sd["pos_embed"], rows, cols, offset=0.1 if legacy else 0.0, antialias=not legacy)
    if mistake == "registers-before-pos":
        prefix = torch.cat([cls, regs], 1) + pos[:, :1]
        x = torch.cat([prefix, x + pos[:, 1:]], 1)
    else:
        x = torch.cat([cls, x], 1) + pos
        x = torch.cat([x[:, :1], regs, x[:, 1:]], 1)
    depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
    for i in range(depth):
        x = _block(sd, f"blocks.{i}.", x, heads, layerscale=mistake != "no-layerscale")
    x = F.layer_norm(x, (dim,), sd["norm.weight"], sd["norm.bias"], EPS)
    return x[:, 1 + regs.shape[1] :]
