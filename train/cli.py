"""`sam3d train` and `sam3d export`. Typer is only the shell: each builds a frozen config and calls `run`.
Heavy imports (torch, lerobot) happen inside the commands so `sam3d --help` stays fast.

Exit codes: 0 done; 2 bad input (a store that does not verify, is incomplete or does not fit the policy or
the dataset, a batch the processes cannot share, a run folder that does not hold what the flags say, a
checkpoint whose weights don't match, a token pack that changed mid-run), with the reason on stderr.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Annotated

import typer

from sam3d import console
from sam3d.shell import user_errors
from sam3d.train.presets import TrainConfig

train_app = typer.Typer(add_completion=False)
export_app = typer.Typer(add_completion=False)


@train_app.command("train")
def train(
    cache: Annotated[
        Path,
        typer.Option(
            help="The feature store written by `sam3d annotate` (its manifest names the LeRobot dataset to "
            "train on)."
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(help="Run folder: checkpoints/, metrics.jsonl, tb/, loss_curve.png, train_config.json."),
    ],
    preset: Annotated[
        str,
        typer.Option(
            help="tiny: a tiny random pi0 and a local tokenizer (CPU, seconds); tiny_calvin: the same with "
            "room for CALVIN's 15-D state; pi0_libero: openpi's pi0_libero recipe from lerobot/pi0_base."
        ),
    ] = TrainConfig.preset,
    # Every option below defaults to None: the preset's value.
    steps: Annotated[
        int | None,
        typer.Option(
            help="Total optimiser steps of the run (a resumed run continues up to this). Default: the preset's."
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue the run in --out from its last checkpoint (weights, optimiser, schedule, EMA, RNG "
            "and data position).",
        ),
    ] = False,
    init: Annotated[
        str | None,
        typer.Option(
            help="Base pi0 weights: a local checkpoint folder or a hub id already in the local cache. "
            "Default: the preset's (tiny: random)."
        ),
    ] = None,
    batch_size: Annotated[
        int | None,
        typer.Option(
            help="Global samples per micro-batch, as openpi's: each of W processes takes batch-size / W "
            "(refused unless W divides it)."
        ),
    ] = None,
    grad_accum: Annotated[int | None, typer.Option(help="Micro-batches per optimiser step.")] = None,
    num_workers: Annotated[int | None, typer.Option(help="DataLoader worker processes.")] = None,
    align_alpha: Annotated[
        float | None,
        typer.Option(
            "--alpha",
            help="Weight of the alignment loss (0.25 with the default 'sum' reduction equals Spatial "
            "Forcing's 0.5 on 1-cos); 0 trains plain pi0.",
        ),
    ] = None,
    align_layer: Annotated[
        int | None, typer.Option("--layer", help="Gemma layer (1-based) whose output is aligned.")
    ] = None,
    ema_decay: Annotated[
        float | None, typer.Option("--ema", help="EMA decay of the weights, e.g. 0.99 (openpi); 0 = off.")
    ] = None,
    bf16: Annotated[
        bool | None, typer.Option("--bf16/--no-bf16", help="bf16 autocast (fp32 master weights).")
    ] = None,
    gradient_checkpointing: Annotated[
        bool | None,
        typer.Option(
            "--gradient-checkpointing/--no-gradient-checkpointing", help="Recompute activations in backward."
        ),
    ] = None,
    fsdp: Annotated[
        bool,
        typer.Option(
            "--fsdp",
            help="Shard weights, gradients and optimiser state with FSDP2 (under torchrun / accelerate launch).",
        ),
    ] = False,
    seed: Annotated[int | None, typer.Option(help="Seed of initialisation, data order and noise.")] = None,
    save_every: Annotated[
        int | None, typer.Option(help="Checkpoint every N steps (0: only at the end).")
    ] = None,
    log_every: Annotated[int | None, typer.Option(help="Log metrics every N steps.")] = None,
    verify: Annotated[
        str | None,
        typer.Option(
            help="Check of the store before step 1: full (every file's sha256 against the journal) or quick "
            "(files present, sizes and headers readable; no hashing). Default: full."
        ),
    ] = None,
    allow_incomplete: Annotated[
        bool,
        typer.Option(
            "--allow-incomplete",
            help="Train on the store's finished episodes only; the dataset's other episodes are left out of "
            "sampling (listed in train_config.json).",
        ),
    ] = False,
    print_lerobot_command: Annotated[
        bool,
        typer.Option(
            "--print-lerobot-command",
            help="Print the equivalent lerobot-train command line for this run and exit without training.",
        ),
    ] = False,
) -> None:
    """Train pi0 with the cached object-centric alignment loss (the `pi0_align` lerobot policy)."""
    options = dict(locals())  # every parameter, named as the preset override it is
    from sam3d.train.presets import preset as make_preset

    ema = options.pop("ema_decay")
    print_only = options.pop("print_lerobot_command")
    options["allow_incomplete"] = allow_incomplete or None
    # A ValueError here is an option's bad value (an unknown preset, --steps 0): exit 2.
    with user_errors(ValueError):
        cfg = make_preset(
            options.pop("preset"), **options | {"cache": str(cache), "out": str(out), "fsdp": fsdp or None}
        )
        if ema is not None:  # --ema 0 turns the preset's EMA off, so 0 cannot mean "the preset's"
            cfg = dataclasses.replace(cfg, ema_decay=ema or None)

    if print_only:
        from sam3d.train.lerobot_command import format_command, lerobot_command

        with user_errors():
            args, notes = lerobot_command(cfg)
        for note in notes:
            console.warn(f"note: {note}")
        console.result(format_command(args))
        return

    from sam3d.train.loop import run

    rank = os.environ.get("RANK", "0")
    # The libraries' output (lerobot, transformers, accelerate, warnings) goes to the run folder.
    log = Path(cfg.out) / ("train.log" if rank == "0" else f"train.rank{rank}.log")
    with user_errors(), console.library_log(log):
        run_dir = run(cfg)
    if rank == "0":  # one line under torchrun, not one per process
        console.result(
            f"trained {cfg.steps} steps: {run_dir} (checkpoints/, metrics.jsonl, loss_curve.png; "
            f"library output {log.name})"
        )


@export_app.command("export")
def export(
    checkpoint: Annotated[
        Path,
        typer.Argument(
            help="A pi0_align run folder (its last checkpoint), RUN/checkpoints/<step>, or its pretrained_model/."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Folder for the plain lerobot pi0 checkpoint.")],
    ema: Annotated[
        bool | None,
        typer.Option("--ema/--no-ema", help="Export the EMA weights (default: when the run kept them)."),
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a non-empty --out.")] = False,
) -> None:
    """Write a plain lerobot pi0 checkpoint (projector dropped) that PI0Policy.from_pretrained loads."""
    from sam3d.train.export import ExportConfig, run

    # The checkpoint folder holds only what lerobot loads: the libraries' output is discarded.
    with user_errors(), console.library_log(None):
        path = run(ExportConfig(checkpoint=str(checkpoint), out=str(out), ema=ema, overwrite=overwrite))
    console.result(f"exported plain pi0: {path}")
