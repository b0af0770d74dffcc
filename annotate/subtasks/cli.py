"""`sam3d subtasks`: decompose one instruction (to try a prompt or backend before a long run), or every
episode of a LeRobot v3 dataset (store records, optionally LeRobot 0.6 language columns).

Exit codes: 0 done; 1 no valid decomposition (LLM answers invalid after retries, endpoint unreachable);
2 bad input (options, dataset path, an instruction the rules cannot parse)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import typer

from sam3d.schemas.fileio import cache_root

EXIT_DECOMPOSITION = 1
EXIT_BAD_INPUT = 2


class Backend(StrEnum):
    rules = "rules"
    openai = "openai"
    local = "local"


class Gripper(StrEnum):
    auto = "auto"
    action = "action"
    state = "state"
    none = "none"


def default_cache_dir() -> Path:
    return cache_root() / "subtasks"


@dataclass(frozen=True)
class SubtasksConfig:
    instruction: str | None = None
    dataset: Path | None = None
    out: Path | None = None
    write_lerobot_language: bool = False
    backend: str = "rules"
    url: str = "http://127.0.0.1:8000/v1"
    model: str | None = None
    api_key_env: str | None = "OPENAI_API_KEY"
    timeout_s: float = 60.0
    retries: int = 4
    attempts: int = 3
    model_path: Path | None = None
    max_new_tokens: int = 512
    fallback: bool = False
    prompt: str = "decompose-v1"
    max_subtasks: int = 8
    cache_dir: Path | None = None  # None: no cache
    gripper: str = "auto"
    gripper_index: int | None = None
    boundary: float = 0.5
    progress: bool = False


class UsageError(ValueError):
    """Bad options or input; the CLI prints it and exits 2."""


def build_decomposer(config: SubtasksConfig):
    """The decomposer the config names (rules, or an LLM backend wrapped with validation/retries/cache)."""
    from sam3d.annotate.subtasks.backends import LocalCausalLMBackend, OpenAIChatBackend
    from sam3d.annotate.subtasks.decompose import LLMDecomposer, RuleDecomposer, SubtaskCache
    from sam3d.annotate.subtasks.prompt import load_prompt

    if config.backend == "rules":
        return RuleDecomposer()
    if config.attempts < 1 or config.retries < 0 or config.timeout_s <= 0:
        raise UsageError("--attempts must be >= 1, --retries >= 0 and --timeout > 0")
    if config.backend == "openai":
        if not config.model:
            raise UsageError("--backend openai needs --model (the model name the endpoint serves)")
        backend = OpenAIChatBackend(
            base_url=config.url,
            model=config.model,
            api_key_env=config.api_key_env or None,
            timeout_s=config.timeout_s,
            max_retries=config.retries,
        )
    elif config.backend == "local":
        if config.model_path is None:
            raise UsageError("--backend local needs --model-path (a transformers save_pretrained folder)")
        if not config.model_path.is_dir():
            raise UsageError(f"--model-path {config.model_path} is not a directory")
        backend = LocalCausalLMBackend(path=config.model_path, max_new_tokens=config.max_new_tokens)
    else:
        raise UsageError(f"unknown backend {config.backend!r} (rules, openai or local)")
    try:
        prompt = load_prompt(config.prompt)
    except ValueError as e:
        raise UsageError(str(e)) from None
    cache = SubtaskCache(config.cache_dir) if config.cache_dir is not None else None
    return LLMDecomposer(
        backend=backend,
        prompt=prompt,
        max_attempts=config.attempts,
        max_subtasks=config.max_subtasks,
        fallback=config.fallback,
        cache=cache,
    )


def run(config: SubtasksConfig) -> dict[str, Any]:
    """Decompose `config.instruction` -> {"subtasks": [...]}, or annotate `config.dataset` ->
    {"episodes": [EpisodeSubtasks...]}. Raises UsageError or DecompositionError."""
    from sam3d.annotate.subtasks.decompose import DecompositionError

    if (config.instruction is None) == (config.dataset is None):
        raise UsageError("give either an INSTRUCTION or --dataset ROOT")
    if config.dataset is None and (config.out is not None or config.write_lerobot_language):
        raise UsageError("--out and --write-lerobot-language need --dataset")
    decomposer = build_decomposer(config)
    if config.instruction is not None:
        try:
            d = decomposer.decompose(config.instruction)
        except DecompositionError as e:
            if config.backend == "rules":
                raise UsageError(str(e)) from None
            raise
        return {"subtasks": [s.model_dump() for s in d.subtasks], "_backend": d.backend, "_note": d.note}
    return _run_dataset(config, decomposer)


def _run_dataset(config: SubtasksConfig, decomposer) -> dict[str, Any]:
    from sam3d.annotate.subtasks.lerobot_language import read_lerobot_episodes, write_lerobot_language
    from sam3d.annotate.subtasks.step import SubtaskStep
    from sam3d.annotate.subtasks.temporal import AssignmentConfig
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
    episodes = list(read_lerobot_episodes(root))
    if config.progress:
        from rich.progress import track

        it = track(episodes, description="subtasks", transient=True)
    else:
        it = episodes
    from sam3d.annotate.subtasks.decompose import DecompositionError

    records = []
    for ep in it:
        try:
            records.append(step.run(ep))
        except DecompositionError as e:
            raise DecompositionError(f"{root} episode {ep.episode_index}: {e}") from None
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


def subtasks(
    instruction: str | None = typer.Argument(
        None, help="The instruction to decompose (omit with --dataset)."
    ),
    backend: Backend = typer.Option(
        Backend.rules,
        "--backend",
        help="Decomposer: the deterministic rules (default), "
        "an OpenAI-compatible chat endpoint, or a local transformers causal LM.",
    ),
    as_json: bool = typer.Option(
        False,
        "--json",
        help='Print exactly {"subtasks": [{"text", "target", '
        '"destination"}, ...]} (with --dataset: {"episodes": [...]}).',
    ),
    url: str = typer.Option(
        "http://127.0.0.1:8000/v1",
        "--url",
        help="Base URL of the OpenAI-compatible endpoint (…/v1; /chat/completions is appended).",
    ),
    model: str | None = typer.Option(
        None, "--model", help="Model name served by the endpoint (--backend openai)."
    ),
    api_key_env: str = typer.Option(
        "OPENAI_API_KEY",
        "--api-key-env",
        help="Environment variable holding the API "
        "key (sent as a Bearer token, never printed or logged); unset/empty: no key.",
    ),
    timeout: float = typer.Option(60.0, "--timeout", help="Seconds to wait for one HTTP answer."),
    retries: int = typer.Option(
        4,
        "--retries",
        help="HTTP retries per answer on timeouts, connection errors, 429 "
        "and 5xx, with exponential backoff honouring Retry-After.",
    ),
    attempts: int = typer.Option(
        3,
        "--attempts",
        help="Answers asked of the LLM before giving up on invalid output "
        "(bad JSON, no target, too many subtasks).",
    ),
    model_path: Path | None = typer.Option(
        None,
        "--model-path",
        help="Folder of a transformers causal LM and its "
        "tokenizer (save_pretrained layout) for --backend local.",
    ),
    max_new_tokens: int = typer.Option(512, "--max-new-tokens", help="Generation budget of --backend local."),
    fallback: bool = typer.Option(
        False,
        "--fallback/--no-fallback",
        help="When the LLM gives no valid answer, use "
        "the rules instead (recorded as '<backend>+rules-fallback' with the reason).",
    ),
    prompt: str = typer.Option("decompose-v1", "--prompt", help="Packaged prompt name (versioned)."),
    max_subtasks: int = typer.Option(
        8, "--max-subtasks", help="More subtasks than this is an invalid LLM answer."
    ),
    cache_dir: Path | None = typer.Option(
        None,
        "--cache-dir",
        help="Disk cache of LLM answers keyed by (instruction, "
        "backend, model, prompt version) [default: $XDG_CACHE_HOME/sam3d/subtasks].",
    ),
    no_cache: bool = typer.Option(False, "--no-cache", help="Neither read nor write the cache."),
    dataset: Path | None = typer.Option(
        None,
        "--dataset",
        help="Annotate every episode of this LeRobot v3 dataset (local root) instead of one instruction.",
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="With --dataset: write one EpisodeSubtasks JSON per episode "
        "under OUT/subtasks/chunk-XXX/ (the store layout).",
    ),
    write_lerobot_language: bool = typer.Option(
        False,
        "--write-lerobot-language",
        help="With --dataset: also write "
        "the subtasks into the dataset's LeRobot 0.6 language_persistent "
        "column (in place), so lerobot's own tools see them.",
    ),
    gripper: Gripper = typer.Option(
        Gripper.auto,
        "--gripper",
        help="Gripper channel for the frame assignment: "
        "action, state, auto (action, else state) or none (proportional split).",
    ),
    gripper_index: int | None = typer.Option(
        None,
        "--gripper-index",
        help="The gripper's dimension in state/action [default: the one named 'grip*', else the last].",
    ),
    boundary: float = typer.Option(
        0.5,
        "--boundary",
        help="Where between a release and the next grasp the next "
        "subtask starts (0 = at the release, 1 = at the grasp).",
    ),
) -> None:
    """Split an instruction into ordered subtasks {text, target, destination}, or annotate a dataset."""
    from sam3d.annotate.subtasks.backends import BackendError
    from sam3d.annotate.subtasks.decompose import DecompositionError
    from sam3d.annotate.subtasks.lerobot_language import LanguageWriteError

    config = SubtasksConfig(
        instruction=instruction,
        dataset=dataset,
        out=out,
        write_lerobot_language=write_lerobot_language,
        backend=backend.value,
        url=url,
        model=model,
        api_key_env=api_key_env,
        timeout_s=timeout,
        retries=retries,
        attempts=attempts,
        model_path=model_path,
        max_new_tokens=max_new_tokens,
        fallback=fallback,
        prompt=prompt,
        max_subtasks=max_subtasks,
        cache_dir=None if no_cache else (cache_dir or default_cache_dir()),
        gripper=gripper.value,
        gripper_index=gripper_index,
        boundary=boundary,
        progress=not as_json and sys.stderr.isatty(),
    )
    try:
        result = run(config)
    except (UsageError, LanguageWriteError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    except (DecompositionError, BackendError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(EXIT_DECOMPOSITION) from None
    if as_json:
        key = "subtasks" if "subtasks" in result else "episodes"
        typer.echo(json.dumps({key: result[key]}, ensure_ascii=False))
        return
    _print_table(result)


def _print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if "subtasks" in result:
        table = Table("#", "text", "target", "destination", title=f"backend: {result['_backend']}")
        for i, s in enumerate(result["subtasks"]):
            table.add_row(str(i), s["text"], s["target"], s["destination"] or "-")
        console.print(table)
        if result.get("_note"):
            console.print(f"[yellow]note:[/] {result['_note']}")
        return
    table = Table("episode", "frames", "assignment", "subtasks (start-end: target -> destination)")
    for e in result["episodes"]:
        parts = [
            f"{s['start_frame']}-{s['end_frame']}: {s['target']} -> {s['destination'] or '-'}"
            for s in e["subtasks"]
        ]
        table.add_row(str(e["episode_index"]), str(e["length"]), e["assignment"], "\n".join(parts))
    console.print(table)


subtasks_app = typer.Typer(add_completion=False)
subtasks_app.command("subtasks")(subtasks)
