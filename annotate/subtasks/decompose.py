"""Instruction -> ordered subtasks, through the rules or an LLM backend, with validation, retries, an
optional recorded fallback to the rules, and a disk cache keyed by (instruction, backend, model, prompt
version): LIBERO's 1693 episodes share 40 instructions, so a run makes 40 calls, not 1693."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from sam3d.annotate.subtasks.backends import BackendError, ChatBackend
from sam3d.annotate.subtasks.output import (
    DEFAULT_MAX_SUBTASKS,
    SubtaskOutputError,
    parse_subtasks,
    subtasks_json_schema,
)
from sam3d.annotate.subtasks.prompt import Prompt, load_prompt
from sam3d.annotate.subtasks.rules import RULES_VERSION, RuleParseError, decompose_rules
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
    note: str | None = None  # why a fallback was taken
    attempts: tuple[Attempt, ...] = ()
    cached: bool = False


class Decomposer(Protocol):
    label: str

    def decompose(self, instruction: str) -> Decomposition: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class RuleDecomposer:
    """The deterministic rules (`rules.decompose_rules`); the default when no LLM is configured."""

    label: str = field(default="rules", init=False)

    def decompose(self, instruction: str) -> Decomposition:
        try:
            return Decomposition(tuple(decompose_rules(instruction)), backend=self.label)
        except RuleParseError as e:
            raise DecompositionError(f"rules: {e}") from None

    def describe(self) -> dict[str, Any]:
        return {"backend": "rules", "rules_version": RULES_VERSION}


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
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return [SubtaskSpec.model_validate(s) for s in data["subtasks"]]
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

    def decompose(self, instruction: str) -> Decomposition:
        if not instruction.strip():
            raise DecompositionError("empty instruction")
        key = SubtaskCache.key(instruction, self.backend.kind, self.backend.model, self.prompt.version)
        if self.cache is not None and (hit := self.cache.get(key)) is not None:
            return Decomposition(tuple(hit), backend=self.label, cached=True)
        base = self.prompt.messages(instruction)
        messages = list(base)
        schema = subtasks_json_schema(self.max_subtasks)
        attempts: list[Attempt] = []
        reason = ""
        for n in range(1, self.max_attempts + 1):
            try:
                comp = self.backend.complete(messages, schema, n)
            except BackendError as e:
                # The backend already retried its transport; asking again would only repeat that.
                reason = str(e)
                attempts.append(Attempt(text="", error=reason))
                break
            try:
                specs = parse_subtasks(comp.text, self.max_subtasks, instruction=instruction)
            except SubtaskOutputError as e:
                reason = f"invalid answer: {e}"
                attempts.append(
                    Attempt(comp.text[:2000], reason, comp.requests, comp.waits, comp.prompt, comp.new_tokens)
                )
                log.warning("%s: attempt %d/%d for %r: %s", self.label, n, self.max_attempts, instruction, e)
                # Show the model its mistake once; keep the context short (base + last exchange).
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
        if not self.fallback:
            raise DecompositionError(summary)
        try:
            specs = decompose_rules(instruction)
        except RuleParseError as e:
            raise DecompositionError(f"{summary}; the rules fallback failed too: {e}") from None
        log.warning("%s; using the rules instead", summary)
        return Decomposition(
            tuple(specs), backend=f"{self.label}+rules-fallback", note=summary, attempts=tuple(attempts)
        )


def decompose_many(
    decomposer: Decomposer, instructions: Iterable[str], progress: bool = False
) -> dict[str, Decomposition]:
    """Decompose each distinct instruction once (episodes share instructions)."""
    unique = list(dict.fromkeys(i.strip() for i in instructions))
    out: dict[str, Decomposition] = {}
    if progress:
        from rich.progress import track

        it: Iterable[str] = track(unique, description=f"decomposing ({decomposer.label})")
    else:
        it = unique
    for instruction in it:
        out[instruction] = decomposer.decompose(instruction)
    return out
