"""`sam3d train` and `sam3d export`. Typer is only the shell: each builds a frozen config and calls `run`.
Heavy imports (torch, lerobot) happen inside the commands so `sam3d --help` stays fast.

Exit codes: 0 done; 2 bad input (a store that does not fit the policy or the dataset, a run folder that
does not hold what the flags say, a checkpoint whose weights don't match), with the reason on stderr.
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

EXIT_BAD_INPUT = 2

train_app = typer.Typer(add_completion=False)
export_app = typer.Typer(add_completion=False)


def _fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    return typer.Exit(EXIT_BAD_INPUT)


def _user_errors() -> tuple[type[Exception], ...]:
    from sam3d.schemas.store import StoreError
    from sam3d.schemas.version import IncompatibleStoreError
    from sam3d.train.checkpoint import RunDirError
    from sam3d.train.data import StoreMismatchError
    from sam3d.train.export import ExportError
    from sam3d.train.loop import SetupError
    from sam3d.train.policy.modeling_pi0_align import WeightsMismatchError

    return (
        StoreMismatchError,
        RunDirError,
        WeightsMismatchError,
        ExportError,
        StoreError,
        IncompatibleStoreError,
        SetupError,
    )


@train_app.command("train")
def train(
    cache: Path = typer.Option(
        ...,
        "--cache",
        help="The feature store written by `sam3d annotate` (its manifest "
        "names the LeRobot dataset to train on).",
    ),
    out: Path = typer.Option(
        ..., "--out", help="Run folder: checkpoints/, metrics.jsonl, tb/, loss_curve.png, train_config.json."
    ),
    preset: str = typer.Option(
        "tiny",
        "--preset",
        help="tiny: a tiny random pi0 and a local tokenizer (CPU, "
        "seconds); pi0_libero: openpi's pi0_libero recipe from lerobot/pi0_base.",
    ),
    steps: int | None = typer.Option(
        None,
        "--steps",
        help="Total optimiser steps of the run (a resumed run continues up to this). Default: the preset's.",
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the run in --out from its last checkpoint "
        "(weights, optimiser, schedule, EMA, RNG and data position).",
    ),
    init: str | None = typer.Option(
        None,
        "--init",
        help="Base pi0 weights: a local checkpoint folder or a hub "
        "id already in the local cache. Default: the preset's (tiny: random).",
    ),
    batch_size: int | None = typer.Option(None, "--batch-size", help="Samples per process per micro-batch."),
    grad_accum: int | None = typer.Option(None, "--grad-accum", help="Micro-batches per optimiser step."),
    num_workers: int | None = typer.Option(None, "--num-workers", help="DataLoader worker processes."),
    alpha: float | None = typer.Option(
        None,
        "--alpha",
        help="Weight of the alignment loss (0.25 with the default "
        "'sum' reduction equals Spatial Forcing's 0.5 on 1-cos); 0 trains plain pi0.",
    ),
    layer: int | None = typer.Option(None, "--layer", help="Gemma layer (1-based) whose output is aligned."),
    ema: float | None = typer.Option(
        None, "--ema", help="EMA decay of the weights, e.g. 0.99 (openpi); 0 = off."
    ),
    bf16: bool | None = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast (fp32 master weights)."),
    gradient_checkpointing: bool | None = typer.Option(
        None,
        "--gradient-checkpointing/--no-gradient-checkpointing",
        help="Recompute activations in backward.",
    ),
    fsdp: bool = typer.Option(
        False,
        "--fsdp",
        help="Shard weights, gradients and optimiser state with FSDP2 (under torchrun / accelerate launch).",
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed of initialisation, data order and noise."),
    save_every: int | None = typer.Option(
        None, "--save-every", help="Checkpoint every N steps (0: only at the end)."
    ),
    log_every: int | None = typer.Option(None, "--log-every", help="Log metrics every N steps."),
) -> None:
    """Train pi0 with the cached object-centric alignment loss (the `pi0_align` lerobot policy)."""
    import dataclasses

    from sam3d.train.presets import PRESETS
    from sam3d.train.presets import preset as make_preset

    if preset not in PRESETS:
        raise _fail(f"unknown preset {preset!r}; choose from {', '.join(sorted(PRESETS))}")
    base = PRESETS[preset]
    policy = dataclasses.replace(
        base.policy,
        **{k: v for k, v in {"align_alpha": alpha, "align_layer": layer}.items() if v is not None},
    )
    try:
        cfg = make_preset(
            preset,
            cache=str(cache),
            out=str(out),
            steps=steps,
            resume=resume,
            init=init,
            batch_size=batch_size,
            grad_accum=grad_accum,
            num_workers=num_workers,
            bf16=bf16,
            gradient_checkpointing=gradient_checkpointing,
            fsdp=fsdp or None,
            seed=seed,
            save_every=save_every,
            log_every=log_every,
            policy=policy,
        )
        if ema is not None:
            cfg = dataclasses.replace(cfg, ema_decay=ema or None)
    except ValueError as e:
        raise _fail(str(e)) from e

    from sam3d.train.loop import run

    try:
        run_dir = run(cfg)
    except _user_errors() as e:
        raise _fail(str(e)) from e
    if os.environ.get("RANK", "0") == "0":  # one line under torchrun, not one per process
        typer.echo(f"trained {cfg.steps} steps: {run_dir}")


@export_app.command("export")
def export(
    checkpoint: Path = typer.Argument(
        ...,
        help="A pi0_align run folder (its last checkpoint), "
        "RUN/checkpoints/<step>, or its pretrained_model/.",
    ),
    out: Path = typer.Option(..., "--out", help="Folder for the plain lerobot pi0 checkpoint."),
    ema: bool | None = typer.Option(
        None, "--ema/--no-ema", help="Export the EMA weights (default: when the run kept them)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out."),
) -> None:
    """Write a plain lerobot pi0 checkpoint (projector dropped) that PI0Policy.from_pretrained loads."""
    from sam3d.train.export import ExportConfig, run

    try:
        path = run(ExportConfig(checkpoint=str(checkpoint), out=str(out), ema=ema, overwrite=overwrite))
    except _user_errors() as e:
        raise _fail(str(e)) from e
    typer.echo(f"exported plain pi0: {path}")
