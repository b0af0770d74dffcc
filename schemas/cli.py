"""`sam3d schema export` and `sam3d verify`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from sam3d import console
from sam3d.schemas.fileio import atomic_write
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.records import EpisodeSubtasks, FrameRow, JournalEntry, SubtaskSpec

SCHEMAS = {
    "manifest": Manifest,
    "episode_subtasks": EpisodeSubtasks,
    "frame_row": FrameRow,
    "journal_entry": JournalEntry,
    "subtask_spec": SubtaskSpec,
}

schema_app = typer.Typer(help="The store contract as JSON Schema.", no_args_is_help=True)


@schema_app.callback()
def _schema() -> None:
    """The store contract as JSON Schema."""


@schema_app.command("export")
def export(
    out_dir: Path = typer.Argument(
        ..., help="Folder to write <name>.schema.json files into (created if missing)."
    ),
) -> None:
    """Write one JSON Schema file per store record type: manifest, episode_subtasks, frame_row,
    journal_entry, subtask_spec."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, model in SCHEMAS.items():
        schema = model.model_json_schema()
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        path = out_dir / f"{name}.schema.json"
        atomic_write(path, json.dumps(schema, indent=2) + "\n")
    console.result(f"wrote {len(SCHEMAS)} JSON Schema files to {out_dir}: {', '.join(SCHEMAS)}")


verify_app = typer.Typer()


@verify_app.command("verify")
def verify(
    store: Path = typer.Argument(..., help="The feature store folder (holds manifest.json)."),
    checksums: bool = typer.Option(
        True, help="Recompute every file's sha256 against the journal (--no-checksums skips it)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print only the problems and the verdict."),
) -> None:
    """Check STORE against the contract and print every problem with its path.

    Exit code 0: complete; 3: incomplete but consistent (resume the annotate run); 1: corrupt."""
    from sam3d.schemas.verify import verify_store

    # No output folder to log library output into: it is discarded. --quiet is also the console's
    # quiet mode (sam3d.cli sets it from this option).
    with console.library_log(None), console.progress("verifying", unit="episode", transient=True) as bar:
        report = verify_store(
            store, checksums=checksums, progress=lambda n, t: bar.update(completed=n, total=t)
        )
    for p in report.problems:
        console.warn(str(p))
    verdict = {0: "complete", 3: "incomplete (resumable)", 1: "CORRUPT"}[report.exit_code]
    console.result(
        f"{store}: {verdict}: {report.episodes_done}/{report.episodes_planned} episodes done, "
        f"{report.rows} rows, {report.tokens} object tokens, {len(report.problems)} problem(s)"
    )
    if report.absent_episodes:
        from sam3d.schemas.verify import short_episodes

        console.result(
            f"{store}: {len(report.absent_episodes)} source episode(s) were absent from the dataset's local "
            f"copy when it was annotated (files missing), not in the store: {short_episodes(report.absent_episodes)}"
        )
    raise typer.Exit(report.exit_code)
