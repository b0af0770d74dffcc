"""The teacher network: SAM 3D's condition-encoder backbone (DINOv2 ViT/14 with registers, built with timm)
and, optionally, SAM 3D's learned projection and index embedding on top of it.

SAM 3D (`sam3d_objects/model/backbone/dit/embedder/`) runs `dinov2_vitl14_reg` from torch hub at 518 px and
keeps `cat(x_norm_clstoken, x_norm_patchtokens)`; its `EmbedderFuser` then applies `projection_nets[i]`
(LayerNorm + Llama-3 SwiGLU FeedForward, no biases) and adds `idx_emb[group]` (group 0 = the 1.2x mask-box
crop, 1 = the full frame). timm's `vit_large_patch14_reg4_dinov2` is the same network (its
`checkpoint_filter_fn` maps hub weights onto it exactly), so this module needs only torch and timm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class ViTArch:
    """A DINOv2-style ViT with register tokens, as timm's `VisionTransformer(no_embed_class=True)` builds it."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    reg_tokens: int = 4

    def __post_init__(self) -> None:
        if self.img_size % self.patch_size:
            raise ValueError(f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")

    @property
    def grid(self) -> int:
        """Patch-grid side (518 / 14 = 37)."""
        return self.img_size // self.patch_size

    @property
    def num_prefix_tokens(self) -> int:
        """CLS + registers, ahead of the patch tokens in timm's output."""
        return 1 + self.reg_tokens

    @property
    def mlp_hidden(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ProjectionArch:
    """SAM 3D's per-input projection (LayerNorm + SwiGLU `dim -> hidden -> dim`) and its index embedding."""

    hidden_dim: int = 2816  # Llama-3 FeedForward of 4 * 1024: int(2 * 4096 / 3) rounded up to 256
    idx_groups: int = 3
    group_crop: int = 0  # SAM 3D's positional group "cropped"
    group_full: int = 1  # SAM 3D's positional group "full"

    def to_dict(self) -> dict:
        return asdict(self)


# The real teacher (timm `vit_large_patch14_reg4_dinov2` at 518 px) and a tiny one with the same geometry
# (518 px, patch 14, 37 x 37 grid, 4 registers; 2 blocks of width 64) for tests and the demo.
PRESETS: dict[str, ViTArch] = {
    "vit-l": ViTArch(),
    "tiny": ViTArch(embed_dim=64, depth=2, num_heads=2),
}
TIMM_NAMES: dict[ViTArch, str] = {PRESETS["vit-l"]: "vit_large_patch14_reg4_dinov2"}


def llama_hidden_dim(dim: int, multiplier: float = 4.0, multiple_of: int = 256) -> int:
    """The hidden width SAM 3D's `FeedForward(dim, hidden_dim=int(multiplier * dim))` ends up with."""
    hidden = int(2 * int(multiplier * dim) / 3)
    return multiple_of * ((hidden + multiple_of - 1) // multiple_of)


def build_backbone(arch: ViTArch) -> nn.Module:
    """A timm VisionTransformer laid out like `vit_large_patch14_reg4_dinov2` (random init, no head)."""
    from timm.models.vision_transformer import VisionTransformer

    return VisionTransformer(
        img_size=arch.img_size,
        patch_size=arch.patch_size,
        embed_dim=arch.embed_dim,
        depth=arch.depth,
        num_heads=arch.num_heads,
        mlp_ratio=arch.mlp_ratio,
        init_values=1e-5,
        reg_tokens=arch.reg_tokens,
        no_embed_class=True,
        num_classes=0,
    )


class SamProjection(nn.Module):
    """`projection_nets[0]` of SAM 3D's condition embedder: `w2(silu(w1 n(x)) * w3 n(x))`, n a LayerNorm."""

    def __init__(self, dim: int, hidden_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)  # nn.LayerNorm's default eps (1e-5), as SAM 3D builds it
        self.w1 = nn.Linear(dim, hidden_dim, bias=False)
        self.w2 = nn.Linear(hidden_dim, dim, bias=False)
        self.w3 = nn.Linear(dim, hidden_dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x)
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


@dataclass(frozen=True)
class MaskBranchArch:
    """SAM 3D's mask branch: `module_list.1` (a DINOv2 of the same architecture run on the binary mask) and
    its `projection_nets.1`. `shared_backbone`: the checkpoint's mask backbone is bit-identical to the RGB
    one, so the folder stores it once (SAM 3D freezes both from the same public DINOv2)."""

    shared_backbone: bool = False
    projection: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


class TeacherModel(nn.Module):
    """Backbone plus optional SAM 3D projection and mask branch. `forward(images B 3 S S, group, branch)` ->
    patch tokens `B G*G D` (CLS and registers dropped, raster order) of the `image` branch (module_list.0)
    or the `mask` branch (module_list.1); with `group` set, that branch's SAM 3D projection
    (projection_nets.0 / .1) and `idx_emb[group]` are applied, else the backbone's normed last-block tokens
    are returned as they are."""

    def __init__(
        self, arch: ViTArch, projection: ProjectionArch | None = None, mask: MaskBranchArch | None = None
    ):
        super().__init__()
        self.arch = arch
        self.projection_arch = projection
        self.mask_arch = mask
        self.backbone = build_backbone(arch)
        if projection is not None:
            self.projection = SamProjection(arch.embed_dim, projection.hidden_dim)
            self.idx_emb = nn.Parameter(torch.zeros(projection.idx_groups, arch.embed_dim))
        else:
            self.projection = None
            self.register_parameter("idx_emb", None)
        # Registered after the image branch, so a random teacher's image weights do not depend on it.
        self.mask_backbone = None
        self.mask_projection = None
        if mask is not None:
            if not mask.shared_backbone:
                self.mask_backbone = build_backbone(arch)
            if mask.projection:
                if projection is None:
                    raise ValueError("a mask-branch projection needs the image branch's projection arch")
                self.mask_projection = SamProjection(arch.embed_dim, projection.hidden_dim)

    def forward(self, images: torch.Tensor, group: int | None = None, branch: str = "image") -> torch.Tensor:
        if branch == "image":
            backbone, projection = self.backbone, self.projection
        elif branch == "mask":
            if self.mask_arch is None:
                raise ValueError("this teacher has no SAM 3D mask branch (module_list.1)")
            backbone = self.backbone if self.mask_backbone is None else self.mask_backbone
            projection = self.mask_projection
        else:
            raise ValueError(f"unknown teacher branch {branch!r}")
        tokens = backbone.forward_features(images)[:, self.arch.num_prefix_tokens :]
        if group is not None:
            if projection is None:
                raise ValueError(
                    f"this teacher has no SAM 3D projection for its {branch} branch (converted without it, "
                    "or public DINOv2)"
                )
            tokens = projection(tokens) + self.idx_emb[group]
        return tokens
