"""`sam3d inspect DIR [--episode N]` (Typer shell only: builds an InspectConfig and calls `run`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sam3d import console
from sam3d.annotate.report import InspectConfig, run
from sam3d.shell import config_from, user_errors

app = typer.Typer(add_completion=False)


@app.command("inspect")
def inspect_cmd(
    store: Annotated[Path, typer.Argument(help="The feature store folder written by `sam3d annotate`.")],
    episodes: Annotated[
        list[int] | None,
        typer.Option(
            "--episode", "-e", help="Render this episode (repeatable). Default: the --worst worst episodes."
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Where to write the PNGs, MP4s and report.html (default DIR/inspect)."),
    ] = InspectConfig.out,
    worst: Annotated[
        int, typer.Option(help="Without --episode: how many of the worst episodes to render.")
    ] = InspectConfig.worst,
    frames: Annotated[
        int, typer.Option(help="PNG frames per rendered episode (evenly spaced, plus subtask starts).")
    ] = InspectConfig.frames,
    video: Annotated[
        bool, typer.Option(help="Write one MP4 per camera per rendered episode (--no-video skips it).")
    ] = InspectConfig.video,
) -> None:
    """Draw box, mask, token grid and subtask label on frames of the store's episodes (PNG + MP4 per camera),
    and write an HTML report: subtask timelines, per-episode statistics, worst episodes first."""
    cfg = config_from(InspectConfig, dict(locals()), episodes=tuple(episodes) if episodes else None)
    log = (cfg.out or cfg.store / "inspect") / "inspect.log"  # the MP4 encoder's output, among others
    with user_errors(), console.library_log(log):
        result = run(cfg, echo=console.say)
    console.result(
        f"report: {result['report']} (frames, MP4s and stats.json beside it; library output {log})"
    )
