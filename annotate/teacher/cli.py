"""`sam3d teacher`: make a teacher folder (from SAM 3D's checkpoint, public DINOv2 weights, or random weights
of the real architecture) and inspect one.

    sam3d teacher convert ss_generator.ckpt --out teacher/ --trust-pickle
    sam3d teacher convert model.safetensors --source dinov2 --out dinov2/
    sam3d teacher init --preset tiny --out teacher-tiny/
    sam3d teacher info teacher/

Exit codes: 0 done; 2 bad input (a pickle without --trust-pickle, a checkpoint with a missing, unexpected
or misshapen tensor, an existing output without --overwrite).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import typer

from sam3d.shell import user_errors

Source = Literal["sam3d", "dinov2"]  # SAM 3D's ss_generator checkpoint, or public DINOv2-reg weights
Preset = Literal["vit-l", "tiny"]  # sam3d.annotate.teacher.arch.PRESETS

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="SAM 3D teacher: convert SAM 3D's ss_generator.ckpt (or public DINOv2 weights) into a strict "
    "safetensors teacher folder, make a random one, inspect one.",
)


@app.callback()
def _teacher() -> None:
    """SAM 3D teacher weights (the DINOv2-reg condition encoder and SAM 3D's projection)."""


@dataclass(frozen=True)
class ConvertConfig:
    checkpoint: Path
    out: Path
    source: Source = "sam3d"
    trust_pickle: bool = False
    projection: bool = True
    mask_branch: bool = True
    preset: Preset | None = None
    num_heads: int | None = None
    name: str | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class InitConfig:
    out: Path
    preset: Preset = "tiny"
    seed: int = 0
    projection: bool = True
    mask_branch: bool = True
    overwrite: bool = False


# Options both `convert` and `init` take.
OutDir = Annotated[
    Path, typer.Option("--out", "-o", help="Teacher folder to write (teacher.safetensors + teacher.json).")
]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace an existing teacher folder.")]


def run_convert(config: ConvertConfig) -> Path:
    from sam3d.annotate.teacher.weights import convert_checkpoint

    # The config's fields are convert_checkpoint's parameters, by name.
    options = dataclasses.asdict(config)
    return convert_checkpoint(options.pop("checkpoint"), options.pop("out"), **options)


def run_init(config: InitConfig) -> Path:
    from sam3d.annotate.teacher.weights import TEACHER_WEIGHTS, TeacherError, write_random_teacher

    if (config.out / TEACHER_WEIGHTS).exists() and not config.overwrite:
        raise TeacherError(f"{config.out} already holds a teacher; pass --overwrite to replace it")
    # The other fields are write_random_teacher's parameters, by name (it always writes: checked above).
    options = dataclasses.asdict(config)
    del options["overwrite"]
    return write_random_teacher(options.pop("out"), options.pop("preset"), **options)


# SAM 3D's names for the parts a teacher folder may hold.
PART_NAMES = {
    "image_backbone": "module_list.0 (RGB DINOv2)",
    "image_projection": "projection_nets.0",
    "idx_emb": "idx_emb",
    "mask_backbone": "module_list.1 (mask DINOv2)",
    "mask_projection": "projection_nets.1",
}


def describe(path: Path) -> dict:
    """What `sam3d teacher info` prints: name, architecture, the SAM 3D parts it holds and the target
    settings they allow, provenance, weights hash."""
    from sam3d.annotate.teacher.teacher import Teacher
    from sam3d.annotate.teacher.weights import load_teacher_model

    model, info, sha = load_teacher_model(path)
    parts = Teacher(model, info, sha).parts()
    return {
        "path": str(path),
        "name": info.name,
        "arch": info.arch.to_dict(),
        "projection": info.projection.to_dict() if info.projection else None,
        "mask_branch": info.mask.to_dict() if info.mask else None,
        "parts": parts,
        "modes": {
            "inputs": ["image"] + (["image+mask"] if parts["mask_backbone"] else []),
            "projection": [False] + ([True] if parts["image_projection"] else []),
        },
        "parameters": sum(p.numel() for p in model.parameters()),
        "weights_sha256": sha,
        "source": info.source,
    }


@app.command("convert")
def convert_cmd(
    checkpoint: Annotated[
        Path,
        typer.Argument(
            help="SAM 3D's ss_generator.ckpt (a Lightning pickle) or the same tensors as .safetensors; with "
            "--source dinov2, a public DINOv2-reg checkpoint (torch hub .pth or timm model.safetensors)."
        ),
    ],
    out: OutDir,
    trust_pickle: Annotated[
        bool,
        typer.Option(
            "--trust-pickle",
            help="Allow opening a pickle (.ckpt/.pth). Unpickling can run arbitrary code: pass this only for a "
            "file from a source you trust (facebook/sam-3d-objects). The output is safetensors, so this "
            "happens once.",
        ),
    ] = ConvertConfig.trust_pickle,
    source: Annotated[
        Source, typer.Option(help="Checkpoint kind: sam3d (ss_generator) or dinov2.")
    ] = ConvertConfig.source,
    projection: Annotated[
        bool,
        typer.Option(
            help="Keep SAM 3D's learned projection (projection_nets.0) and index embedding (idx_emb) as "
            "separate tensors, so targets can be made with or without them."
        ),
    ] = ConvertConfig.projection,
    mask_branch: Annotated[
        bool,
        typer.Option(
            help="Keep SAM 3D's mask branch (module_list.1, and projection_nets.1 with --projection) for "
            "--teacher-inputs image+mask; stored once when bit-identical to the RGB backbone."
        ),
    ] = ConvertConfig.mask_branch,
    preset: Annotated[
        Preset | None,
        typer.Option(
            help="Architecture the checkpoint must match (vit-l: timm vit_large_patch14_reg4_dinov2 at 518 "
            "px). Default: read from the tensor shapes, with DINOv2's 64-wide attention heads."
        ),
    ] = ConvertConfig.preset,
    num_heads: Annotated[
        int | None, typer.Option(min=1, help="Attention heads, when not DINOv2's 64-wide.")
    ] = ConvertConfig.num_heads,
    name: Annotated[
        str | None, typer.Option(help="Teacher name recorded in stores (default from source/arch).")
    ] = ConvertConfig.name,
    overwrite: Overwrite = ConvertConfig.overwrite,
) -> None:
    """Convert a checkpoint into a teacher folder (the only command that may open a pickle)."""
    cfg = ConvertConfig(
        checkpoint, out, source, trust_pickle, projection, mask_branch, preset, num_heads, name, overwrite
    )
    with user_errors():
        path = run_convert(cfg)
    info = describe(path)
    typer.echo(
        f"wrote {path}: {info['name']}, {info['parameters'] / 1e6:.1f}M parameters, "
        f"projection {'kept' if info['projection'] else 'none'}, mask branch "
        f"{_mask_text(info['mask_branch'])}, sha256 {info['weights_sha256'][:16]}"
    )


def _mask_text(mask: dict | None) -> str:
    if mask is None:
        return "none"
    return (
        "kept (backbone "
        + ("shared: bit-identical to the RGB one" if mask["shared_backbone"] else "own")
        + ")"
    )


@app.command("init")
def init_cmd(
    out: OutDir,
    preset: Annotated[
        Preset, typer.Option(help="Architecture: tiny (tests, demo) or vit-l (timing).")
    ] = InitConfig.preset,
    seed: Annotated[int, typer.Option(help="Seed of the random weights.")] = InitConfig.seed,
    projection: Annotated[
        bool, typer.Option(help="Include a random SAM 3D projection.")
    ] = InitConfig.projection,
    mask_branch: Annotated[
        bool, typer.Option(help="Include a random SAM 3D mask branch (its own backbone).")
    ] = InitConfig.mask_branch,
    overwrite: Overwrite = InitConfig.overwrite,
) -> None:
    """Write a teacher folder with random weights of the real architecture (never for real targets)."""
    with user_errors():
        path = run_init(InitConfig(out, preset, seed, projection, mask_branch, overwrite))
    typer.echo(f"wrote {path}: random {preset} teacher (seed {seed})")


@app.command("info")
def info_cmd(
    path: Annotated[Path, typer.Argument(help="A teacher folder, or a timm DINOv2-reg .safetensors file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the description as JSON.")] = False,
) -> None:
    """Load a teacher strictly and describe it."""
    with user_errors():
        info = describe(path)
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    a = info["arch"]
    typer.echo(f"{info['name']}  ({info['path']})")
    typer.echo(
        f"  ViT/{a['patch_size']} width {a['embed_dim']} depth {a['depth']} heads {a['num_heads']} "
        f"registers {a['reg_tokens']} at {a['img_size']} px: {a['img_size'] // a['patch_size']}^2 tokens"
    )
    typer.echo(
        f"  SAM 3D projection: {'hidden ' + str(info['projection']['hidden_dim']) if info['projection'] else 'none'}"
    )
    typer.echo(f"  mask branch: {_mask_text(info['mask_branch'])}")
    typer.echo(
        "  SAM 3D parts: "
        + ", ".join(f"{PART_NAMES[k]} {'yes' if v else 'no'}" for k, v in info["parts"].items())
    )
    m = info["modes"]
    typer.echo(
        f"  usable: --teacher-inputs {'|'.join(m['inputs'])}, --teacher-projection "
        f"{'on|off' if True in m['projection'] else 'off only'}"
    )
    typer.echo(f"  parameters {info['parameters']:,}  sha256 {info['weights_sha256']}")
    typer.echo(f"  source {json.dumps(info['source'])}")
