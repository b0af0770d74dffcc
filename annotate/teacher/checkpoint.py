"""Reading teacher checkpoints: the layouts SAM 3D and DINOv2 ship their weights in, the architecture read
off the tensor shapes, and the key and shape checks every conversion and load goes through.

Layouts read:
- SAM 3D `ss_generator.ckpt` (a Lightning pickle, weights under `state_dict`) or the same tensors as
  `.safetensors`: `_base_models.condition_embedder.module_list.0.backbone.<hub DINOv2 names>`,
  `...projection_nets.0.{0: LayerNorm, 1: w1/w2/w3}`, `...idx_emb`; the mask branch under `module_list.1.backbone.`
  and `projection_nets.1.` (`module_list.2` and `projection_nets.2`, the point map's, are not used).
- Public DINOv2 with registers: torch hub layout (`dinov2_vitl14_reg4_pretrain.pth`, a pickle) or timm's
  (`timm/vit_large_patch14_reg4_dinov2.lvd142m` `model.safetensors`, loadable directly).
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from sam3d.annotate.teacher.arch import ViTArch
from sam3d.errors import UserError

SAM3D_PREFIX = "_base_models.condition_embedder."
SAM3D_BACKBONE = SAM3D_PREFIX + "module_list.0.backbone."
SAM3D_PROJECTION = SAM3D_PREFIX + "projection_nets.0."
SAM3D_MASK_BACKBONE = SAM3D_PREFIX + "module_list.1.backbone."  # the mask branch (binary mask input)
SAM3D_MASK_PROJECTION = SAM3D_PREFIX + "projection_nets.1."
SAM3D_IDX_EMB = SAM3D_PREFIX + "idx_emb"
# SAM 3D's `nn.Sequential(LayerNorm, FeedForward)` -> our `SamProjection`.
PROJECTION_KEYS = {
    "0.weight": "norm.weight",
    "0.bias": "norm.bias",
    "1.w1.weight": "w1.weight",
    "1.w2.weight": "w2.weight",
    "1.w3.weight": "w3.weight",
}


class TeacherError(UserError, ValueError):
    """A teacher checkpoint or folder is unusable; the message names the file and the tensor."""

    exit_code = 2


def read_checkpoint(path: str | Path, *, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """The flat tensor dict of a `.safetensors` file or a torch pickle (`.ckpt`/`.pth`/`.pt`, a Lightning
    checkpoint's `state_dict` unwrapped). A pickle can run code when opened: refused unless `trust_pickle`."""
    path = Path(path)
    if not path.is_file():
        raise TeacherError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    if not trust_pickle:
        raise TeacherError(
            f"{path} is a pickle (a Lightning/torch checkpoint), and opening a pickle can run arbitrary code. "
            "Only if it comes from a source you trust (e.g. facebook/sam-3d-objects), pass --trust-pickle "
            "(trust_pickle=True); the result is written as safetensors so this happens once."
        )
    # mmap: the generator's weights beside the encoder (several GB in ss_generator.ckpt) are never read in.
    mmap = _is_zip(path)
    try:
        # The restricted unpickler first: plain tensors load without running anything.
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError:
        # Lightning pickles hyper-parameters and callback state (arbitrary objects); the caller vouched.
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, Mapping) else None
    if not isinstance(state, Mapping):
        raise TeacherError(f"{path}: expected a state dict (or a Lightning checkpoint with 'state_dict')")
    return {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}


def _is_zip(path: Path) -> bool:
    """torch.save's (default, zip) format, which torch.load can memory-map; legacy pickles cannot be."""
    import zipfile

    return zipfile.is_zipfile(path)


def need_tensor(sd: Mapping[str, torch.Tensor], key: str, prefix: str, where: str) -> torch.Tensor:
    if key not in sd:
        raise TeacherError(f"{where}: missing tensor {prefix}{key}")
    return sd[key]


def infer_hub_arch(
    hub: Mapping[str, torch.Tensor], *, num_heads: int | None, prefix: str, where: str
) -> ViTArch:
    """The architecture of a hub-layout DINOv2-reg state dict, from its tensor shapes. The head count is
    not in the weights: DINOv2 uses 64-wide heads at every size, the default here."""
    return _infer_arch(hub, num_heads, prefix, where, hub_layout=True)


def infer_timm_arch(sd: Mapping[str, torch.Tensor], *, num_heads: int | None, where: str) -> ViTArch:
    """The architecture of a timm-layout `vit_*_reg4_dinov2` state dict (no CLS position)."""
    return _infer_arch(sd, num_heads, "", where, hub_layout=False)


def _infer_arch(
    sd: Mapping[str, torch.Tensor], num_heads: int | None, prefix: str, where: str, hub_layout: bool
) -> ViTArch:
    dim = need_tensor(sd, "cls_token", prefix, where).shape[-1]
    patch = need_tensor(sd, "patch_embed.proj.weight", prefix, where).shape[-1]
    # The hub keeps a CLS position in pos_embed, timm folds it into cls_token.
    n_pos = need_tensor(sd, "pos_embed", prefix, where).shape[1] - (1 if hub_layout else 0)
    grid = int(round(n_pos**0.5))
    if grid * grid != n_pos:
        raise TeacherError(
            f"{where}: {prefix}pos_embed has {n_pos} patch positions, not a square grid"
            if hub_layout
            else f"{where}: pos_embed has {n_pos} positions; a DINOv2-reg timm model has a square grid "
            "without a CLS position"
        )
    regs = need_tensor(sd, "register_tokens" if hub_layout else "reg_token", prefix, where).shape[1]
    depth = 1 + max((int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))), default=-1)
    if depth == 0 and hub_layout:
        raise TeacherError(f"{where}: no transformer blocks under {prefix}blocks.")
    hidden = need_tensor(sd, "blocks.0.mlp.fc1.weight", prefix, where).shape[0]
    return ViTArch(
        img_size=grid * patch,
        patch_size=patch,
        embed_dim=dim,
        depth=depth,
        num_heads=num_heads or max(1, dim // 64),
        mlp_ratio=hidden / dim,
        reg_tokens=regs,
    )


def hub_to_timm(
    hub: Mapping[str, torch.Tensor], backbone: torch.nn.Module, *, prefix: str, where: str
) -> dict:
    """Hub DINOv2-reg names -> timm's, through timm's own `checkpoint_filter_fn` (drops `mask_token`, folds the
    CLS position into `cls_token`, renames `register_tokens`). Keys and shapes are checked first, so the
    filter's silent resampling of mismatched grids never happens."""
    from timm.models.vision_transformer import checkpoint_filter_fn

    expected: dict[str, tuple[int, ...]] = {}
    for k, v in backbone.state_dict().items():
        shape = tuple(v.shape)
        if k == "reg_token":
            expected["register_tokens"] = shape
        elif k == "pos_embed":
            expected[k] = (shape[0], shape[1] + 1, shape[2])
        else:
            expected[k] = shape
    expected["mask_token"] = (1, expected["cls_token"][-1])
    check_keys(dict(hub), expected, prefix, where)
    return checkpoint_filter_fn(dict(hub), backbone)


def check_keys(
    sd: Mapping[str, Any], expected: Mapping[str, tuple[int, ...]], prefix: str, where: str
) -> None:
    """Raise naming every missing, unexpected or misshapen tensor of `sd` (values: tensors)."""
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    problems = []
    if missing:
        problems.append(
            "missing " + ", ".join(prefix + k for k in missing[:8]) + (" ..." if len(missing) > 8 else "")
        )
    if unexpected:
        problems.append(
            "unexpected "
            + ", ".join(prefix + k for k in unexpected[:8])
            + (" ..." if len(unexpected) > 8 else "")
        )
    for k in sorted(set(sd) & set(expected)):
        shape = tuple(sd[k].shape)
        if shape != tuple(expected[k]):
            problems.append(f"{prefix}{k} has shape {shape}, expected {tuple(expected[k])}")
    if problems:
        raise TeacherError(f"{where}: " + "; ".join(problems))
