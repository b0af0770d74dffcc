"""`sam3d subtasks`: decompose one instruction (to try a prompt or backend before a long run), or every
episode of a LeRobot v3 dataset (store records, optionally LeRobot 0.6 language columns).

Exit codes: 0 done; 1 no valid decomposition (LLM answers invalid after retries, endpoint unreachable);
2 bad input (options, dataset path, an instruction the rules cannot parse)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import typer

from sam3d import console
from sam3d.annotate.subtasks.config import (
    SubtasksConfig,
    UsageError,
    build_decomposer,
    default_cache_dir,
)
from sam3d.annotate.subtasks.temporal import AssignmentConfig
from sam3d.shell import cache_help, command_from, config_from, user_errors

# The help of the LLM options `sam3d subtasks` and `sam3d annotate` share (named --backend / --llm and so
# on there; their defaults are SubtasksConfig's).
LLM_HELP = {
    "backend": "Decomposer: the deterministic rules (default), openai (an OpenAI-compatible chat endpoint) "
    "or local (a transformers causal LM, or a vision-language model: see --vision).",
    "vision": "Show the LLM the episode: contact sheets of keyframes per camera, times burned in. auto: a "
    "local model whose config has a vision part is shown them, an endpoint is not; yes: also an endpoint "
    "(a vision model); no: text only.",
    "instruction": "Replace every episode's instruction with this one (e.g. when the dataset's task string "
    "is vague: 'pick and place').",
    "task_map": "TOML map from dataset task strings to instructions or explicit subtasks "
    '([tasks] "pick and place" = "pick up the cube and place it in the box"; see docs/subtasks.md). A task it '
    "does not name keeps its own text.",
    "url": "openai: the endpoint's base URL (…/v1; /chat/completions is appended; the API key is read from "
    "$OPENAI_API_KEY by default).",
    "model": "openai: the model name the endpoint serves.",
    "model_path": "local: the folder of a transformers causal LM and its tokenizer (save_pretrained layout).",
    "fallback": "When the LLM gives no valid answer, use the rules instead (recorded as "
    "'<backend>+rules-fallback' with the reason).",
}

# Every option of `sam3d subtasks`, in --help order; type and default are SubtasksConfig's.
OPTIONS = {
    "instruction": typer.Argument(help="The instruction to decompose (omit with --dataset)."),
    "backend": typer.Option("--llm", "--backend", help=LLM_HELP["backend"]),
    "vision": LLM_HELP["vision"],
    "override_instruction": typer.Option("--instruction", help=LLM_HELP["instruction"]),
    "task_map": LLM_HELP["task_map"],
    "as_json": typer.Option(
        "--json",
        help='Print exactly {"subtasks": [{"text", "target", "destination", "kind"}, ...]} '
        '(with --dataset: {"episodes": [...]}).',
    ),
    "url": LLM_HELP["url"],
    "model": LLM_HELP["model"],
    "api_key_env": "Environment variable holding the API key (sent as a Bearer token, never printed or "
    "logged); unset/empty: no key.",
    "timeout_s": typer.Option("--timeout", help="Seconds to wait for one HTTP answer."),
    "retries": "HTTP retries per answer on timeouts, connection errors, 429 and 5xx, with exponential "
    "backoff honouring Retry-After.",
    "attempts": "Answers asked of the LLM before giving up on invalid output (bad JSON, no target, too many "
    "subtasks).",
    "model_path": LLM_HELP["model_path"],
    "max_new_tokens": "Generation budget of --backend local.",
    "fallback": LLM_HELP["fallback"],
    "prompt": "Packaged prompt name (versioned).",
    "max_subtasks": "More subtasks than this is an invalid LLM answer.",
    "cache_dir": "Disk cache of LLM answers keyed by (instruction, backend, model, prompt version) "
    f"(default {cache_help('subtasks')}).",
    "no_cache": typer.Option("--no-cache", help="Neither read nor write the cache."),
    "dataset": "Annotate every episode of this LeRobot v3 dataset (local root) instead of one instruction.",
    "out": "With --dataset: write one EpisodeSubtasks JSON per episode under OUT/subtasks/chunk-XXX/ "
    "(the store layout).",
    "write_lerobot_language": typer.Option(
        "--write-lerobot-language",
        help="With --dataset: also write the subtasks into the dataset's LeRobot 0.6 language_persistent "
        "column (in place), so lerobot's own tools see them.",
    ),
    "gripper": "Gripper channel for the frame assignment: action, state, auto (action, else state) or none "
    "(proportional split).",
    "gripper_index": "The gripper's dimension in state/action (default: the one named 'grip*', else the last).",
    "boundary": "Where between a release and the next grasp the next subtask starts (0 = at the release, "
    "1 = at the grasp).",
}


def run(config: SubtasksConfig) -> dict[str, Any]:
    """Decompose `config.instruction` -> {"subtasks": [...]}, or annotate `config.dataset` ->
    {"episodes": [EpisodeSubtasks...]}. Raises UsageError or DecompositionError."""
    from sam3d.annotate.subtasks.decompose import DecompositionError

    if (config.instruction is None) == (config.dataset is None):
        raise UsageError("give either an INSTRUCTION or --dataset ROOT")
    if config.dataset is None and (config.out is not None or config.write_lerobot_language):
        raise UsageError("--out and --write-lerobot-language need --dataset")
    if config.dataset is None and (config.override_instruction is not None or config.task_map is not None):
        raise UsageError(
            "--instruction and --task-map override a dataset's instructions: they need --dataset"
        )
    decomposer = build_decomposer(config)
    if (
        config.instruction is not None
        and decomposer.sees_frames
        and not getattr(decomposer, "frames_optional", False)
    ):
        raise UsageError(
            "a vision-language model looks at an episode's frames: give --dataset (or --vision no)"
        )
    if config.instruction is not None:
        try:
            d = decomposer.decompose(config.instruction)
        except DecompositionError as e:
            if config.backend == "rules":
                raise UsageError(str(e)) from None
            raise
        from sam3d.annotate.subtasks.step import with_kinds

        return {
            "subtasks": [s.model_dump() for s in with_kinds(d.subtasks)],
            "_backend": d.backend,
            "_note": d.note,
        }
    return _run_dataset(config, decomposer)


def _run_dataset(config: SubtasksConfig, decomposer) -> dict[str, Any]:
    from sam3d.annotate.subtasks.lerobot_language import read_lerobot_episodes, write_lerobot_language
    from sam3d.annotate.subtasks.step import SubtaskStep
    from sam3d.schemas import layout
    from sam3d.schemas.fileio import atomic_write

    root = Path(config.dataset)
    if not (root / "meta" / "info.json").is_file():
        raise UsageError(f"--dataset {root}: not a LeRobot v3 dataset (no meta/info.json)")
    step = SubtaskStep(
        decomposer=decomposer,
        assignment=AssignmentConfig(
            gripper=config.gripper, gripper_index=config.gripper_index, boundary=config.boundary
        ),
    )
    if decomposer.sees_frames:  # a VLM is shown keyframes: episodes that can decode their frames
        from sam3d.annotate.ingest.lerobot import LeRobotSource

        episodes = list(LeRobotSource(root).episodes())
    else:
        episodes = list(read_lerobot_episodes(root))
    from sam3d.annotate.subtasks.decompose import DecompositionError

    records = []
    with console.progress(
        "subtasks", total=len(episodes), unit="episode", transient=True, enabled=config.progress
    ) as bar:
        for ep in episodes:
            try:
                records.append(step.subtasks(ep))
            except DecompositionError as e:
                raise DecompositionError(f"{root} episode {ep.episode_index}: {e}") from None
            bar.advance()
    if config.out is not None:
        for rec in records:
            atomic_write(
                Path(config.out) / layout.episode_path("subtasks", rec.episode_index),
                (rec.model_dump_json(indent=1) + "\n").encode(),
            )
        cfg = {k: str(v) if isinstance(v, Path) else v for k, v in config.__dict__.items()}
        atomic_write(
            Path(config.out) / "subtasks" / "config.json",
            (
                json.dumps(
                    {"step": step.name, "version": step.version, "cli": cfg, "step_config": step.config()},
                    indent=1,
                    default=str,
                )
                + "\n"
            ).encode(),
        )
    if config.write_lerobot_language:
        write_lerobot_language(root, records)
    return {"episodes": [r.model_dump() for r in records]}


@command_from(
    SubtasksConfig,
    OPTIONS,
    types={"as_json": bool, "no_cache": bool},
    defaults={"as_json": False, "no_cache": False},
)
def subtasks(**options) -> None:
    """Split an instruction into ordered subtasks {text, target, destination}, or annotate a dataset."""
    as_json, cache_dir = options["as_json"], options["cache_dir"]
    config = config_from(
        SubtasksConfig,
        options,
        ignore=("as_json", "no_cache"),
        cache_dir=None if options["no_cache"] else (cache_dir or default_cache_dir()),
        progress=not as_json and sys.stderr.isatty(),
    )
    # ValueError too: an instruction the rules cannot parse is bad input (exit 2). A model's loading
    # output (an LLM's, a VLM's) is discarded: the command has no folder of its own to log it in.
    with user_errors(ValueError), console.library_log(None):
        result = run(config)
    if as_json:
        key = "subtasks" if "subtasks" in result else "episodes"
        console.result(json.dumps({key: result[key]}, ensure_ascii=False))
        return
    _print_table(result)


def _print_table(result: dict[str, Any]) -> None:
    """The table is the command's result: printed with --quiet too."""
    from rich.table import Table

    out = console.rich_console()
    if "subtasks" in result:
        table = Table("#", "text", "target", "destination", title=f"backend: {result['_backend']}")
        for i, s in enumerate(result["subtasks"]):
            table.add_row(str(i), s["text"], s["target"], s["destination"] or "-")
        out.print(table)
        if result.get("_note"):
            out.print(f"[yellow]note:[/] {result['_note']}")
        return
    table = Table("episode", "frames", "assignment", "subtasks (start-end: target -> destination)")
    for e in result["episodes"]:
        parts = [
            f"{s['start_frame']}-{s['end_frame']}: {s['target']} -> {s['destination'] or '-'}"
            for s in e["subtasks"]
        ]
        table.add_row(str(e["episode_index"]), str(e["length"]), e["assignment"], "\n".join(parts))
    out.print(table)


subtasks_app = typer.Typer(add_completion=False)
subtasks_app.command("subtasks")(subtasks)
