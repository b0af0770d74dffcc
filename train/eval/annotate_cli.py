"""`sam3d eval annotate`'s options (registered on `sam3d eval` in `train/eval/cli.py`); the work is in
`annotate_eval.run`. Exit codes: 0 done; 2 bad input; 4 the simulator is not installed (LIBERO, CALVIN);
a failed `sam3d annotate` passes its exit code on.
"""

from __future__ import annotations

from pathlib import Path

import typer

from sam3d import console
from sam3d.shell import fail, user_errors

SUITES = ("object", "spatial", "goal", "10", "calvin")
CONTEXT = {"allow_extra_args": True, "ignore_unknown_options": True}


def parse_tasks(text: str | None) -> tuple[int, ...] | None:
    """`0:3` (a range), `0,2,5` or None."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return tuple(range(int(a or 0), int(b)))
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise fail(
            f"--tasks must be START:STOP or a comma-separated list of task ids, got {text!r}"
        ) from None


def annotate_cmd(
    ctx: typer.Context,
    suite: str = typer.Option(..., "--suite", help="object, spatial, goal, 10 (LIBERO) or calvin."),
    tasks: str | None = typer.Option(
        None, "--tasks", help="Task ids of the suite: START:STOP (e.g. 0:3) or 0,2,5 (default: every task)."
    ),
    episodes: int = typer.Option(
        1,
        "--episodes",
        min=1,
        help="Expert episodes per task (trial i starts from fixed initial state i); --suite calvin: windows "
        "(window k starts as official chain k, with its first subtask).",
    ),
    steps: int = typer.Option(48, "--steps", min=2, help="--suite calvin: frames per window."),
    variants: str = typer.Option(
        "plain",
        "--variants",
        help="Comma-separated episode variants: plain, regrasp (the first object dropped mid-carry and "
        "grasped again), press (a press with the hand closed on nothing between two pick-and-places).",
    ),
    dataset: Path | None = typer.Option(
        None,
        "--dataset",
        help="Score these expert episodes (a folder with sim_truth/) instead of writing new ones.",
    ),
    out: Path = typer.Option(
        Path("eval_annotate"),
        "--out",
        help="Output folder: episodes/, store/, results.json, table.md.",
    ),
    preset: str | None = typer.Option(
        None,
        "--preset",
        help="`sam3d annotate`'s models preset (default: tiny with --grounding oracle, else default).",
    ),
    grounding: str = typer.Option(
        "models", "--grounding", help="models (detector + SAM2) or oracle (the simulator's true masks)."
    ),
    teacher: str | None = typer.Option(
        None, "--teacher", help="`sam3d annotate --teacher`: the converted SAM 3D teacher folder."
    ),
    detector: str | None = typer.Option(
        None, "--detector", help="`sam3d annotate --detector`: hub id or folder."
    ),
    segmenter: str | None = typer.Option(
        None, "--segmenter", help="`sam3d annotate --segmenter`: hub id or folder."
    ),
    device: str | None = typer.Option(
        None, "--device", help="`sam3d annotate --device`: auto, cpu, cuda, cuda:N."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress display."),
) -> None:
    """Score stage one against the simulator's truth on expert episodes.

    Writes expert pick-and-place episodes with their true masks and stage windows, runs `sam3d annotate`
    on them (any other `sam3d annotate` option, e.g. --teacher DIR or --detector ID, is passed on) and
    reports target hit rate, IoU, wrong-object and missed rates, token precision/recall, boundary accuracy
    and crop coverage per suite and subtask kind (docs/eval-annotate.md)."""
    from sam3d.train.eval.annotate_eval import AnnotateEvalConfig, run
    from sam3d.train.eval.libero_expert_episodes import VARIANTS

    if suite not in SUITES:
        raise fail(f"--suite {suite!r}: choose one of {', '.join(SUITES)}")
    if grounding not in ("models", "oracle"):
        raise fail(f"--grounding {grounding!r}: choose models or oracle")
    chosen = tuple(v.strip() for v in variants.split(",") if v.strip())
    if not chosen or any(v not in VARIANTS for v in chosen):
        raise fail(f"--variants {variants!r}: choose from {', '.join(VARIANTS)}")
    with user_errors(ValueError, FileNotFoundError):
        if suite == "calvin":
            from sam3d.train.eval.calvin_setup import require_calvin

            require_calvin()  # not installed: exit 4, saying how to install it
        else:
            from sam3d.train.eval import libero_env as le

            le.prepare_libero()
        cfg = AnnotateEvalConfig(
            suite=suite,
            out=out,
            tasks=parse_tasks(tasks),
            episodes=episodes,
            variants=chosen,
            dataset=dataset,
            preset=preset,
            grounding=grounding,
            annotate_args=tuple(
                arg
                for flag, value in (
                    ("--teacher", teacher),
                    ("--detector", detector),
                    ("--segmenter", segmenter),
                    ("--device", device),
                )
                if value is not None
                for arg in (flag, value)
            )
            + tuple(ctx.args),
            progress=progress,
            steps=steps,
        )
        results = run(cfg)
    from sam3d.train.eval.annotate_eval import table

    console.result(table(results).rstrip())
    console.result(f"wrote {out / 'results.json'} and {out / 'table.md'}")
