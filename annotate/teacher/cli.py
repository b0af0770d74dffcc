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

import json
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import typer

EXIT_BAD_INPUT = 2

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="SAM 3D teacher: convert SAM 3D's ss_generator.ckpt (or public DINOv2 weights) into a strict "
    "safetensors teacher folder, make a random one, inspect one.",
)


class Source(StrEnum):
    sam3d = "sam3d"
    dinov2 = "dinov2"


class Preset(StrEnum):
    vit_l = "vit-l"
    tiny = "tiny"


@app.callback()
def _teacher() -> None:
    """SAM 3D teacher weights (the DINOv2-reg condition encoder and SAM 3D's projection)."""


@dataclass(frozen=True)
class ConvertConfig:
    checkpoint: Path
    out: Path
    source: str = "sam3d"
    trust_pickle: bool = False
    projection: bool = True
    preset: str | None = None
    num_heads: int | None = None
    name: str | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class InitConfig:
    out: Path
    preset: str = "tiny"
    seed: int = 0
    projection: bool = True
    overwrite: bool = False


def run_convert(config: ConvertConfig) -> Path:
    from sam3d.annotate.teacher.weights import convert_checkpoint

    return convert_checkpoint(
        config.checkpoint,
        config.out,
        source=config.source,
        trust_pickle=config.trust_pickle,
        projection=config.projection,
        preset=config.preset,
        num_heads=config.num_heads,
        name=config.name,
        overwrite=config.overwrite,
    )


def run_init(config: InitConfig) -> Path:
    from sam3d.annotate.teacher.weights import TEACHER_WEIGHTS, TeacherError, write_random_teacher

    if (config.out / TEACHER_WEIGHTS).exists() and not config.overwrite:
        raise TeacherError(f"{config.out} already holds a teacher; pass --overwrite to replace it")
    return write_random_teacher(config.out, config.preset, seed=config.seed, projection=config.projection)


def describe(path: Path) -> dict:
    """What `sam3d teacher info` prints: name, architecture, projection, provenance, weights hash."""
    from sam3d.annotate.teacher.weights import load_teacher_model

    model, info, sha = load_teacher_model(path)
    return {
        "path": str(path),
        "name": info.name,
        "arch": info.arch.to_dict(),
        "projection": info.projection.to_dict() if info.projection else None,
        "parameters": sum(p.numel() for p in model.parameters()),
        "weights_sha256": sha,
        "source": info.source,
    }


def _fail(err: Exception) -> None:
    typer.echo(f"error: {err}", err=True)
    raise typer.Exit(EXIT_BAD_INPUT)


@app.command("convert")
def convert_cmd(
    checkpoint: Path = typer.Argument(
        ...,
        help="SAM 3D's ss_generator.ckpt (a Lightning pickle) or the same tensors as .safetensors; with "
        "--source dinov2, a public DINOv2-reg checkpoint (torch hub .pth or timm model.safetensors).",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Teacher folder to write (teacher.safetensors + teacher.json)."
    ),
    trust_pickle: bool = typer.Option(
        False,
        "--trust-pickle",
        help="Allow opening a pickle (.ckpt/.pth). Unpickling can run arbitrary code: pass this only for a file "
        "from a source you trust (facebook/sam-3d-objects). The output is safetensors, so this happens once.",
    ),
    source: Source = typer.Option(
        Source.sam3d, "--source", help="Checkpoint kind: sam3d (ss_generator) or dinov2."
    ),
    projection: bool = typer.Option(
        True,
        "--projection/--no-projection",
        help="Keep SAM 3D's learned projection (projection_nets.0) and index embedding (idx_emb) as separate "
        "tensors, so targets can be made with or without them.",
    ),
    preset: Preset | None = typer.Option(
        None,
        "--preset",
        help="Architecture the checkpoint must match (vit-l: timm vit_large_patch14_reg4_dinov2 at 518 px). "
        "Default: read from the tensor shapes, with DINOv2's 64-wide attention heads.",
    ),
    num_heads: int | None = typer.Option(
        None, "--num-heads", min=1, help="Attention heads, when not DINOv2's 64-wide."
    ),
    name: str | None = typer.Option(
        None, "--name", help="Teacher name recorded in stores (default from source/arch)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing teacher folder."),
) -> None:
    """Convert a checkpoint into a teacher folder (the only command that may open a pickle)."""
    from sam3d.annotate.teacher.weights import TeacherError

    cfg = ConvertConfig(
        checkpoint,
        out,
        source.value,
        trust_pickle,
        projection,
        preset.value if preset else None,
        num_heads,
        name,
        overwrite,
    )
    try:
        path = run_convert(cfg)
    except TeacherError as e:
        _fail(e)
    info = describe(path)
    typer.echo(
        f"wrote {path}: {info['name']}, {info['parameters'] / 1e6:.1f}M parameters, "
        f"projection {'kept' if info['projection'] else 'none'}, sha256 {info['weights_sha256'][:16]}"
    )


@app.command("init")
def init_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="Teacher folder to write."),
    preset: Preset = typer.Option(
        Preset.tiny, "--preset", help="Architecture: tiny (tests, demo) or vit-l (timing)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the random weights."),
    projection: bool = typer.Option(
        True, "--projection/--no-projection", help="Include a random SAM 3D projection."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing teacher folder."),
) -> None:
    """Write a teacher folder with random weights of the real architecture (never for real targets)."""
    from sam3d.annotate.teacher.weights import TeacherError

    try:
        path = run_init(InitConfig(out, preset.value, seed, projection, overwrite))
    except TeacherError as e:
        _fail(e)
    typer.echo(f"wrote {path}: random {preset.value} teacher (seed {seed})")


@app.command("info")
def info_cmd(
    path: Path = typer.Argument(..., help="A teacher folder, or a timm DINOv2-reg .safetensors file."),
    as_json: bool = typer.Option(False, "--json", help="Print the description as JSON."),
) -> None:
    """Load a teacher strictly and describe it."""
    from sam3d.annotate.teacher.weights import TeacherError

    try:
        info = describe(path)
    except TeacherError as e:
        _fail(e)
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
    typer.echo(f"  parameters {info['parameters']:,}  sha256 {info['weights_sha256']}")
    typer.echo(f"  source {json.dumps(info['source'])}")
