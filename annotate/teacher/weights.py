"""Teacher weights: converting SAM 3D's checkpoint once, loading safetensors strictly ever after.

A teacher folder holds `teacher.safetensors` (`backbone.*` in timm's layout, plus `projection.*` and
`idx_emb` when SAM 3D's projection was kept, as separate tensors) and `teacher.json` (architecture, name,
provenance). `convert_checkpoint` is the only code that opens a pickle, and only when told the file is
trusted. Every load compares the file's keys and shapes with the model's: a missing, unexpected or
misshapen tensor is an error that names it, never a partly random teacher. The checkpoint layouts read
are `checkpoint`'s.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from sam3d.annotate.teacher.arch import (
    PRESETS,
    TIMM_NAMES,
    MaskBranchArch,
    ProjectionArch,
    TeacherModel,
    ViTArch,
    llama_hidden_dim,
)
from sam3d.annotate.teacher.checkpoint import (
    PROJECTION_KEYS,
    SAM3D_BACKBONE,
    SAM3D_IDX_EMB,
    SAM3D_MASK_BACKBONE,
    SAM3D_MASK_PROJECTION,
    SAM3D_PROJECTION,
    TeacherError,
    check_keys,
    hub_to_timm,
    infer_hub_arch,
    infer_timm_arch,
    need_tensor,
    read_checkpoint,
)
from sam3d.schemas.fileio import atomic_write, sha256_file

TEACHER_JSON = "teacher.json"
TEACHER_WEIGHTS = "teacher.safetensors"
FORMAT = "sam3d-vla-teacher"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class TeacherInfo:
    """What `teacher.json` records. `mask`: SAM 3D's mask branch (module_list.1, its projection), when kept;
    `mask.shared_backbone` says its backbone was bit-identical to the RGB one and is stored once."""

    name: str
    arch: ViTArch
    projection: ProjectionArch | None
    source: dict[str, Any]
    mask: MaskBranchArch | None = None

    def to_json(self) -> str:
        return (
            json.dumps(
                {
                    "format": FORMAT,
                    "format_version": FORMAT_VERSION,
                    "name": self.name,
                    "timm_model": TIMM_NAMES.get(self.arch),
                    "arch": self.arch.to_dict(),
                    "projection": self.projection.to_dict() if self.projection else None,
                    "mask_branch": self.mask.to_dict() if self.mask else None,
                    "source": self.source,
                },
                indent=2,
            )
            + "\n"
        )

    @classmethod
    def from_json(cls, text: str, where: str) -> TeacherInfo:
        try:
            raw = json.loads(text)
            if raw.get("format") != FORMAT or raw.get("format_version") != FORMAT_VERSION:
                raise ValueError(f"not a {FORMAT} v{FORMAT_VERSION} config")
            proj, mask = raw.get("projection"), raw.get("mask_branch")
            return cls(
                name=raw["name"],
                arch=ViTArch(**raw["arch"]),
                projection=ProjectionArch(**proj) if proj else None,
                source=raw.get("source", {}),
                mask=MaskBranchArch(**mask) if mask else None,
            )
        except (ValueError, KeyError, TypeError) as e:
            raise TeacherError(f"{where}: bad teacher config: {e}") from e


# ---------------------------------------------------------------------------------------------------
# Conversion


def convert_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    *,
    source: str = "sam3d",
    trust_pickle: bool = False,
    projection: bool = True,
    mask_branch: bool = True,
    preset: str | None = None,
    num_heads: int | None = None,
    name: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert SAM 3D's `ss_generator.ckpt` (`source="sam3d"`) or a public DINOv2-reg checkpoint
    (`source="dinov2"`, hub or timm layout) into a teacher folder `out`; returns `out`.

    The architecture is read off the tensor shapes, except the head count, which weights do not carry:
    `preset` (whose shapes must then match) or `num_heads`, else DINOv2's 64-wide heads (16 for ViT-L).

    From SAM 3D every tensor the target modes use is kept: the RGB branch (module_list.0), with `projection`
    `projection_nets.0` and `idx_emb`, and with `mask_branch` the mask branch (module_list.1; stored once,
    `mask_branch.shared_backbone`, when bit-identical to the RGB backbone) and `projection_nets.1`."""
    checkpoint, out = Path(checkpoint), Path(out)
    if preset is not None:
        if preset not in PRESETS:
            raise TeacherError(f"unknown teacher preset {preset!r}; choose from {sorted(PRESETS)}")
        num_heads = num_heads or PRESETS[preset].num_heads
    if (out / TEACHER_WEIGHTS).exists() and not overwrite:
        raise TeacherError(f"{out} already holds a teacher; pass --overwrite to replace it")
    sd = read_checkpoint(checkpoint, trust_pickle=trust_pickle)
    where = str(checkpoint)
    proj_arch = None
    if source == "sam3d":
        hub = {k[len(SAM3D_BACKBONE) :]: v for k, v in sd.items() if k.startswith(SAM3D_BACKBONE)}
        if not hub:
            raise TeacherError(
                f"{where}: no tensors under {SAM3D_BACKBONE}; is this SAM 3D's ss_generator.ckpt?"
            )
        arch = infer_hub_arch(hub, num_heads=num_heads, prefix=SAM3D_BACKBONE, where=where)
        if projection:
            w1 = need_tensor(sd, SAM3D_PROJECTION + "1.w1.weight", "", where)
            idx = need_tensor(sd, SAM3D_IDX_EMB, "", where)
            proj_arch = ProjectionArch(hidden_dim=w1.shape[0], idx_groups=idx.shape[0])
        mask_arch, mask_hub = None, None
        if mask_branch:
            mask_hub = {
                k[len(SAM3D_MASK_BACKBONE) :]: v for k, v in sd.items() if k.startswith(SAM3D_MASK_BACKBONE)
            }
            if not mask_hub:
                raise TeacherError(
                    f"{where}: no tensors under {SAM3D_MASK_BACKBONE} (SAM 3D's mask branch); pass "
                    "--no-mask-branch to convert the RGB branch alone"
                )
            shared = set(mask_hub) == set(hub) and all(
                mask_hub[k].shape == hub[k].shape and torch.equal(mask_hub[k], hub[k]) for k in hub
            )
            mask_arch = MaskBranchArch(shared_backbone=shared, projection=proj_arch is not None)
        model = TeacherModel(arch, proj_arch, mask_arch)
        timm_sd = hub_to_timm(hub, model.backbone, prefix=SAM3D_BACKBONE, where=where)
        state = {"backbone." + k: v for k, v in timm_sd.items()}
        if mask_arch is not None and not mask_arch.shared_backbone:
            mask_sd = hub_to_timm(mask_hub, model.mask_backbone, prefix=SAM3D_MASK_BACKBONE, where=where)
            state.update({"mask_backbone." + k: v for k, v in mask_sd.items()})
        if proj_arch is not None:
            for ours, theirs, module in (
                ("projection.", SAM3D_PROJECTION, model.projection),
                ("mask_projection.", SAM3D_MASK_PROJECTION, model.mask_projection),
            ):
                if module is None:
                    continue
                proj = {k[len(theirs) :]: v for k, v in sd.items() if k.startswith(theirs)}
                expected = {k: tuple(module.state_dict()[o].shape) for k, o in PROJECTION_KEYS.items()}
                check_keys(proj, expected, theirs, where)
                state.update({ours + PROJECTION_KEYS[k]: v for k, v in proj.items()})
            state["idx_emb"] = sd[SAM3D_IDX_EMB]
        default_name = "sam3d-dinov2"
    elif source == "dinov2":
        if "mask_token" in sd or "register_tokens" in sd:  # torch hub layout
            arch = infer_hub_arch(sd, num_heads=num_heads, prefix="", where=where)
            model = TeacherModel(arch)
            state = {
                "backbone." + k: v for k, v in hub_to_timm(sd, model.backbone, prefix="", where=where).items()
            }
        else:
            arch = infer_timm_arch(sd, num_heads=num_heads, where=where)
            model = TeacherModel(arch)
            check_keys(sd, {k: tuple(v.shape) for k, v in model.backbone.state_dict().items()}, "", where)
            state = {"backbone." + k: v for k, v in sd.items()}
        default_name = "dinov2"
    else:
        raise TeacherError(f"unknown checkpoint source {source!r} (sam3d or dinov2)")
    if preset is not None and arch != PRESETS[preset]:
        raise TeacherError(
            f"{where}: the checkpoint's architecture {arch} is not the {preset!r} preset's {PRESETS[preset]}"
        )
    info = TeacherInfo(
        name=name or f"{default_name}-{_arch_tag(arch)}",
        arch=arch,
        projection=proj_arch,
        mask=model.mask_arch,
        source={
            "kind": source,
            "file": checkpoint.name,
            "sha256": sha256_file(checkpoint),
            "prefix": SAM3D_BACKBONE if source == "sam3d" else "",
        },
    )
    # Load into the model strictly before anything is written: a folder that would not load is never made.
    check_keys(state, {k: tuple(v.shape) for k, v in model.state_dict().items()}, "", where)
    model.load_state_dict(state, strict=True)
    return save_teacher(state, info, out)


def _arch_tag(arch: ViTArch) -> str:
    for preset, a in PRESETS.items():
        if a == arch:
            return {"vit-l": "vitl14-reg4"}.get(preset, preset)
    return f"d{arch.embed_dim}x{arch.depth}-p{arch.patch_size}-r{arch.reg_tokens}-{arch.img_size}"


def save_teacher(state: Mapping[str, torch.Tensor], info: TeacherInfo, out: str | Path) -> Path:
    """Write a teacher folder atomically: the weights first, the config last (a folder without a config
    is not a teacher)."""
    from safetensors.torch import save

    out = Path(out)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in state.items()}
    # One metadata key: safetensors keeps the metadata in a hash map whose order changes from process to
    # process, and two keys made the file's bytes (its sha256, recorded in the manifest and in the teacher
    # step's config hash) differ between two writes of the same weights. The name is in teacher.json.
    atomic_write(out / TEACHER_WEIGHTS, save(tensors, metadata={"format": FORMAT}))
    atomic_write(out / TEACHER_JSON, info.to_json().encode())
    return out


def write_random_teacher(
    out: str | Path,
    preset: str = "tiny",
    *,
    seed: int = 0,
    projection: bool = True,
    mask_branch: bool = True,
    name: str | None = None,
) -> Path:
    """A teacher folder with random weights (the real architecture; tests, the demo, timing runs). Layer
    scales and embeddings are drawn at unit scale so every block changes the output. The mask branch (its
    own backbone and projection) is drawn after the image branch, whose weights do not depend on it."""
    if preset not in PRESETS:
        raise TeacherError(f"unknown teacher preset {preset!r}; choose from {sorted(PRESETS)}")
    arch = PRESETS[preset]
    proj = ProjectionArch(hidden_dim=llama_hidden_dim(arch.embed_dim)) if projection else None
    gen = torch.Generator().manual_seed(seed)
    mask = MaskBranchArch(shared_backbone=False, projection=proj is not None) if mask_branch else None
    model = TeacherModel(arch, proj, mask)
    norms = {
        n + "." + k
        for n, m in model.named_modules()
        if isinstance(m, torch.nn.LayerNorm)
        for k in ("weight", "bias")
    }
    with torch.no_grad():
        for k, p in model.named_parameters():
            if k in norms:
                value = (1.0 if k.endswith("weight") else 0.0) + 0.1 * torch.randn(p.shape, generator=gen)
            elif k.endswith("gamma"):
                value = torch.rand(p.shape, generator=gen) * 0.5 + 0.25
            elif k.endswith(("cls_token", "reg_token", "pos_embed", "idx_emb")):
                value = 0.5 * torch.randn(p.shape, generator=gen)
            elif p.dim() >= 2:
                value = torch.randn(p.shape, generator=gen) / p[0].numel() ** 0.5
            else:
                value = 0.02 * torch.randn(p.shape, generator=gen)
            p.copy_(value)
    info = TeacherInfo(
        name=name or f"random-{preset}",
        arch=arch,
        projection=proj,
        mask=mask,
        source={"kind": "random", "preset": preset, "seed": seed},
    )
    return save_teacher(model.state_dict(), info, out)


# ---------------------------------------------------------------------------------------------------
# Loading


def load_teacher_model(path: str | Path) -> tuple[TeacherModel, TeacherInfo, str]:
    """(model on CPU in eval mode, its info, sha256 of the weights file) from a teacher folder, or from a bare
    timm-layout DINOv2-reg `.safetensors` file (public DINOv2, no projection). Strict: every tensor of the
    model must be in the file with its shape, and nothing else."""
    from safetensors.torch import load_file

    path = Path(path)
    if path.is_dir():
        weights, cfg = path / TEACHER_WEIGHTS, path / TEACHER_JSON
        if not cfg.is_file() or not weights.is_file():
            raise TeacherError(
                f"{path}: not a teacher folder (needs {TEACHER_JSON} and {TEACHER_WEIGHTS}); "
                "make one with `sam3d teacher convert` or `sam3d teacher init`"
            )
        info = TeacherInfo.from_json(cfg.read_text(), str(cfg))
    elif path.is_file() and path.suffix == ".safetensors":
        weights, info = path, None
    else:
        raise TeacherError(f"{path}: neither a teacher folder nor a .safetensors file")
    state = load_file(str(weights))
    if info is None:
        arch = infer_timm_arch(state, num_heads=None, where=str(path))
        info = TeacherInfo(
            name=f"dinov2-{_arch_tag(arch)}",
            arch=arch,
            projection=None,
            source={"kind": "dinov2", "file": path.name},
        )
    model = TeacherModel(info.arch, info.projection, info.mask)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    if not path.is_dir():  # a bare timm file holds the backbone alone, unprefixed
        expected = {k.removeprefix("backbone."): v for k, v in expected.items()}
    check_keys(state, expected, "", str(weights))
    if not path.is_dir():
        state = {"backbone." + k: v for k, v in state.items()}
    model.load_state_dict(state, strict=True)
    model.eval().requires_grad_(False)
    return model, info, sha256_file(weights)
