"""The settings of subtask decomposition, shared by `sam3d subtasks` and the annotate pipeline: the
backend choice, `SubtasksConfig` (its fields hold every default) and the decomposer a config names."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_type_hints

from sam3d.annotate.subtasks.backends import LocalCausalLMBackend, OpenAIChatBackend
from sam3d.annotate.subtasks.decompose import LLMDecomposer, RuleDecomposer, SubtaskCache
from sam3d.annotate.subtasks.prompt import DEFAULT_PROMPT, load_prompt
from sam3d.annotate.subtasks.temporal import AssignmentConfig
from sam3d.annotate.subtasks.vlm import VLM_PROMPT, FramesWhenVague, LocalVisionBackend, VLMDecomposer
from sam3d.errors import UserError
from sam3d.schemas.fileio import cache_root

# The decomposer: the deterministic rules, an OpenAI-compatible chat endpoint, or a local causal LM.
Backend = Literal["rules", "openai", "local"]
# Does the LLM look at the frames (a vision-language model given contact sheets)? auto: a local model
# whose config has a vision part does; an endpoint does when the instruction names no target (the frames
# are what the answer rests on), not otherwise.
Vision = Literal["auto", "yes", "no"]
Gripper = get_type_hints(AssignmentConfig)["gripper"]  # the channel the frames are assigned by


def default_cache_dir() -> Path:
    """Where LLM answers are cached: `subtasks/` under the cache root."""
    return cache_root() / "subtasks"


@dataclass(frozen=True)
class SubtasksConfig:
    instruction: str | None = None
    dataset: Path | None = None
    out: Path | None = None
    write_lerobot_language: bool = False
    backend: Backend = "rules"
    url: str = OpenAIChatBackend.base_url
    model: str | None = None
    api_key_env: str | None = OpenAIChatBackend.api_key_env
    timeout_s: float = OpenAIChatBackend.timeout_s
    retries: int = OpenAIChatBackend.max_retries
    attempts: int = LLMDecomposer.max_attempts
    model_path: Path | None = None
    max_new_tokens: int = LocalCausalLMBackend.max_new_tokens
    fallback: bool = LLMDecomposer.fallback
    prompt: str = DEFAULT_PROMPT
    max_subtasks: int = LLMDecomposer.max_subtasks
    cache_dir: Path | None = None  # None: no cache
    gripper: Gripper = AssignmentConfig.gripper
    gripper_index: int | None = AssignmentConfig.gripper_index
    boundary: float = AssignmentConfig.boundary
    progress: bool = False
    # overrides (`overrides.py`): every episode's instruction, or a map of task strings
    override_instruction: str | None = None
    task_map: Path | None = None
    vision: Vision = "auto"


class UsageError(UserError, ValueError):
    """Bad options or input; the CLI prints it and exits 2."""


def uses_vision(config: SubtasksConfig) -> bool:
    """Whether the configured LLM is shown the frames (a VLM)."""
    from sam3d.annotate.subtasks.vlm import is_vision_model

    if config.backend == "rules" or config.vision == "no":
        return False
    if config.vision == "yes":
        return True
    return config.backend == "local" and config.model_path is not None and is_vision_model(config.model_path)


def build_decomposer(config: SubtasksConfig):
    """The decomposer the config names (rules, or an LLM backend wrapped with validation/retries/cache),
    with the instruction overrides applied (`overrides.with_overrides`)."""
    from sam3d.annotate.subtasks.overrides import with_overrides

    if config.max_subtasks < 1:
        raise UsageError("--max-subtasks must be >= 1")
    return with_overrides(_build_inner(config), config.override_instruction, config.task_map)


def _build_inner(config: SubtasksConfig):
    if config.backend == "rules":
        if config.vision == "yes":
            raise UsageError(
                "--vision yes needs an LLM: --llm openai (a vision model) or --llm local (a VLM folder)"
            )
        return RuleDecomposer(max_subtasks=config.max_subtasks)
    if config.attempts < 1 or config.retries < 0 or config.timeout_s <= 0:
        raise UsageError("--attempts must be >= 1, --retries >= 0 and --timeout > 0")
    if config.backend == "openai":
        if not config.model:
            raise UsageError("--llm openai needs --model (the model name the endpoint serves)")
        backend = OpenAIChatBackend(
            base_url=config.url,
            model=config.model,
            api_key_env=config.api_key_env or None,
            timeout_s=config.timeout_s,
            max_retries=config.retries,
        )
    elif config.backend == "local":
        if config.model_path is None:
            raise UsageError("--llm local needs --model-path (a transformers save_pretrained folder)")
        if not config.model_path.is_dir():
            raise UsageError(f"--model-path {config.model_path} is not a directory")
        backend = LocalCausalLMBackend(path=config.model_path, max_new_tokens=config.max_new_tokens)
    else:
        raise UsageError(f"unknown backend {config.backend!r} (rules, openai or local)")
    vision = uses_vision(config)
    try:
        prompt = load_prompt(VLM_PROMPT if vision and config.prompt == DEFAULT_PROMPT else config.prompt)
    except ValueError as e:
        raise UsageError(str(e)) from None
    cache = SubtaskCache(config.cache_dir) if config.cache_dir is not None else None
    if vision and config.backend == "local":
        backend = LocalVisionBackend(path=config.model_path, max_new_tokens=config.max_new_tokens)
    # A VLM decomposer takes the LLM one's settings and adds the contact sheets of the frames.
    decomposer = VLMDecomposer if vision else LLMDecomposer
    settings = {
        "max_attempts": config.attempts,
        "max_subtasks": config.max_subtasks,
        "fallback": config.fallback,
        "cache": cache,
    }
    chosen = decomposer(backend=backend, prompt=prompt, **settings)
    if config.backend == "openai" and config.vision == "auto":
        # An endpoint may serve a vision model: shown the frames when the instruction names no target.
        vlm = VLMDecomposer(backend=backend, prompt=load_prompt(VLM_PROMPT), **settings)
        return FramesWhenVague(chosen, vlm, config.max_subtasks)
    return chosen
