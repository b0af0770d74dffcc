"""Instruction -> ordered subtasks, through the rules or an LLM backend, with validation, retries, an
optional recorded fallback to the rules, and a disk cache keyed by (instruction, backend, model, prompt
version): LIBERO's 1693 episodes share 40 instructions, so a run makes 40 calls, not 1693."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

from sam3d.annotate.subtasks.backends import BackendError, ChatBackend
from sam3d.annotate.subtasks.output import (
    DEFAULT_MAX_SUBTASKS,
    SubtaskOutputError,
    parse_subtasks,
    subtasks_json_schema,
)
from sam3d.annotate.subtasks.prompt import Prompt, load_prompt
from sam3d.annotate.subtasks.rules import (
    RULES_VERSION,
    RuleParseError,
    decompose_rules,
    decompose_rules_noted,
)
from sam3d.errors import FailedError
from sam3d.schemas.fileio import atomic_write_json
from sam3d.schemas.records import SubtaskSpec

log = logging.getLogger(__name__)


class DecompositionError(FailedError, RuntimeError):
    """No valid decomposition of an instruction (the message says which instruction, backend and why)."""


@dataclass(frozen=True)
class Attempt:
    """One answer asked of an LLM: its raw text (truncated), why it was rejected, and transport details."""

    text: str
    error: str | None
    requests: int = 1
    waits: tuple[float, ...] = ()
    prompt: str | None = None
    new_tokens: int | None = None


@dataclass(frozen=True)
class Decomposition:
    subtasks: tuple[SubtaskSpec, ...]
    backend: (
        str  # as recorded in EpisodeSubtasks.backend: rules, openai:<model>, local:<path>, ...+rules-fallback
    )
    note: str | None = None  # why a fallback was taken, or what the rules dropped
    attempts: tuple[Attempt, ...] = ()
    cached: bool = False
    # The instruction decomposed when an override (--instruction, --task-map) replaced the episode's own;
    # None: the episode's own.
    instruction: str | None = None
    # Per subtask, the inclusive frame span (episode frame indices) a vision-language model gave, or None.
    spans: tuple[tuple[int, int] | None, ...] | None = None


class Decomposer(Protocol):
    label: str
    # True: the decomposer looks at the episode's frames (a VLM); the step then passes `episode=` and
    # does not memoise by instruction alone.
    sees_frames: bool

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class RuleDecomposer:
    """The deterministic rules (`rules.decompose_rules`); the default when no LLM is configured. An
    instruction they cannot read raises `rules.NoTargetError` (bad input: exit 2, naming the ways out)."""

    max_subtasks: int = DEFAULT_MAX_SUBTASKS
    label: str = field(default="rules", init=False)
    sees_frames: ClassVar[bool] = False

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        specs, notes = decompose_rules_noted(instruction, self.max_subtasks)
        return Decomposition(tuple(specs), backend=self.label, note="; ".join(notes) or None)

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"backend": "rules", "rules_version": RULES_VERSION}
        if self.max_subtasks != DEFAULT_MAX_SUBTASKS:  # recorded only when set: older configs hash the same
            d["max_subtasks"] = self.max_subtasks
        return d


@dataclass(frozen=True)
class SubtaskCache:
    """One JSON file per (instruction, backend, model, prompt version), written atomically. Only validated
    LLM answers are stored; a fallback is never cached, so a later run asks the LLM again."""

    root: Path

    @staticmethod
    def key(instruction: str, backend: str, model: str, prompt_version: str) -> str:
        blob = json.dumps([instruction.strip(), backend, model, prompt_version], separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def _path(self, key: str) -> Path:
        return Path(self.root) / key[:2] / f"{key}.json"

    def get(self, key: str) -> list[SubtaskSpec] | None:
        entry = self.get_entry(key)
        return None if entry is None else [SubtaskSpec.model_validate(s) for s in entry["subtasks"]]

    def get_entry(self, key: str) -> dict[str, Any] | None:
        """The stored JSON (its subtasks validated), or None when absent or unreadable."""
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            for s in data["subtasks"]:
                SubtaskSpec.model_validate(s)
            return data
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring unreadable cache entry %s (%s); it will be rewritten", path, e)
            return None

    def put(self, key: str, specs: Iterable[SubtaskSpec], meta: dict[str, Any]) -> Path:
        path = self._path(key)
        data = {**meta, "subtasks": [s.model_dump() for s in specs]}
        # A unique temporary name (atomic_write's): several workers may fill the cache at once.
        atomic_write_json(path, data, indent=1)
        return path


@dataclass(frozen=True)
class LLMDecomposer:
    """Ask `backend` for a decomposition; an invalid answer (bad JSON, no target, too many subtasks) is
    retried with the reason fed back, up to `max_attempts` answers. Then either a `DecompositionError`, or,
    with `fallback=True`, the rules' answer recorded as '<backend>+rules-fallback' with the reason."""

    backend: ChatBackend
    prompt: Prompt = field(default_factory=load_prompt)
    max_attempts: int = 3
    max_subtasks: int = DEFAULT_MAX_SUBTASKS
    fallback: bool = False
    cache: SubtaskCache | None = None
    sees_frames: ClassVar[bool] = False

    @property
    def label(self) -> str:
        return self.backend.label

    def describe(self) -> dict[str, Any]:
        return {
            "backend": self.backend.kind,
            "model": self.backend.model,
            "prompt": self.prompt.version,
            "max_attempts": self.max_attempts,
            "max_subtasks": self.max_subtasks,
            "fallback": self.fallback,
        }

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        if not instruction.strip():
            raise DecompositionError("empty instruction")
        key = SubtaskCache.key(instruction, self.backend.kind, self.backend.model, self.prompt.version)
        if self.cache is not None and (hit := self.cache.get(key)) is not None:
            return Decomposition(tuple(hit), backend=self.label, cached=True)
        schema = subtasks_json_schema(self.max_subtasks)
        specs, attempts, reason = ask(
            self.backend,
            self.prompt.messages(instruction),
            schema,
            lambda text: parse_subtasks(text, self.max_subtasks, instruction=instruction),
            self.max_attempts,
            f"{self.label} for {instruction!r}",
        )
        if specs is not None:
            if self.cache is not None:
                self.cache.put(
                    key,
                    specs,
                    {
                        "instruction": instruction,
                        "backend": self.backend.kind,
                        "model": self.backend.model,
                        "prompt_version": self.prompt.version,
                    },
                )
            return Decomposition(tuple(specs), backend=self.label, attempts=tuple(attempts))
        summary = f"{self.label}: no valid decomposition of {instruction!r} after {len(attempts)} attempt(s): {reason}"
        return rules_fallback(self.label, instruction, summary, attempts, self.fallback, self.max_subtasks)


def rules_fallback(
    label: str, instruction: str, summary: str, attempts, fallback: bool, max_subtasks: int
) -> Decomposition:
    """After an LLM gave no valid answer: `DecompositionError(summary)`, or with `fallback` the rules'
    answer recorded as '<label>+rules-fallback' with the reason."""
    if not fallback:
        raise DecompositionError(summary)
    try:
        specs = decompose_rules(instruction, max_subtasks)
    except RuleParseError as e:
        raise DecompositionError(f"{summary}; the rules fallback failed too: {e}") from None
    log.warning("%s; using the rules instead", summary)
    return Decomposition(
        tuple(specs), backend=f"{label}+rules-fallback", note=summary, attempts=tuple(attempts)
    )


def ask(
    backend: ChatBackend,
    base: list[dict[str, Any]],
    schema: dict[str, Any],
    parse: Callable[[str], Any],
    max_attempts: int,
    what: str,
) -> tuple[Any, list[Attempt], str]:
    """Ask `backend` until `parse` accepts an answer, up to `max_attempts` answers; a rejected answer is
    shown to the model with the reason (context kept short: base + the last exchange). Returns (the parsed
    value or None, the attempts, the last reason)."""
    messages = list(base)
    attempts: list[Attempt] = []
    reason = ""
    for n in range(1, max_attempts + 1):
        try:
            comp = backend.complete(messages, schema, n)
        except BackendError as e:
            # The backend already retried its transport; asking again would only repeat that.
            reason = str(e)
            attempts.append(Attempt(text="", error=reason))
            break
        try:
            value = parse(comp.text)
        except SubtaskOutputError as e:
            reason = f"invalid answer: {e}"
            attempts.append(
                Attempt(comp.text[:2000], reason, comp.requests, comp.waits, comp.prompt, comp.new_tokens)
            )
            log.warning("%s: attempt %d/%d: %s", what, n, max_attempts, e)
            messages = [
                *base,
                {"role": "assistant", "content": comp.text[:2000]},
                {
                    "role": "user",
                    "content": f"That answer was rejected: {e}. Answer again with the "
                    "JSON object only, in exactly the required form.",
                },
            ]
            continue
        attempts.append(
            Attempt(comp.text[:2000], None, comp.requests, comp.waits, comp.prompt, comp.new_tokens)
        )
        return value, attempts, reason
    return None, attempts, reason


def decompose_many(
    decomposer: Decomposer, instructions: Iterable[str], progress: bool = False
) -> dict[str, Decomposition]:
    """Decompose each distinct instruction once (episodes share instructions)."""
    unique = list(dict.fromkeys(i.strip() for i in instructions))
    from sam3d import console

    out: dict[str, Decomposition] = {}
    with console.progress(
        f"decomposing ({decomposer.label})", total=len(unique), unit="instruction", enabled=progress
    ) as bar:
        for instruction in unique:
            out[instruction] = decomposer.decompose(instruction)
            bar.advance()
    return out
