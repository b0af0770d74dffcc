"""Instruction overrides: `--instruction TEXT` (every episode's instruction) and `--task-map FILE.toml` (a
map from each dataset task string to an instruction, or to an explicit list of subtasks).

    [tasks]
    "pick and place" = "pick up the cube and place it in the box"   # task string -> instruction
    [tasks."wipe"]                                                   # task string -> explicit subtasks
    subtasks = [{ text = "pick up the towel", target = "towel" },
                { text = "wipe the table with the towel", target = "towel", destination = "table" }]

A task the map does not name keeps its own text. Explicit subtasks bypass the decomposer (recorded as
backend "task-map"). `OverrideDecomposer` wraps any decomposer with them; what it describes (the
instruction, the map's entries) is part of the subtasks step's config, so changing an override
invalidates that step's cache and nothing else.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sam3d.annotate.subtasks.decompose import Decomposer, Decomposition
from sam3d.annotate.subtasks.kinds import subtask_kind
from sam3d.annotate.subtasks.phrases import clean_phrase
from sam3d.errors import UserError
from sam3d.schemas.records import SubtaskSpec

TASK_MAP_BACKEND = "task-map"  # EpisodeSubtasks.backend of explicit subtasks
_SUBTASK_KEYS = {"text", "target", "destination"}


class TaskMapError(UserError, ValueError):
    """A task map that is not in the documented form; the message names the file and the key."""


@dataclass(frozen=True)
class TaskMap:
    """Dataset task string -> an instruction (str) or explicit subtasks (a tuple of SubtaskSpec)."""

    path: Path
    tasks: dict[str, str | tuple[SubtaskSpec, ...]]

    def describe(self) -> dict[str, Any]:
        """The map's content (not its path): what the step's config records and hashes."""
        return {
            k: v if isinstance(v, str) else [s.model_dump(exclude_none=True) for s in v]
            for k, v in sorted(self.tasks.items())
        }

    def digest(self) -> str:
        blob = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _key(task: str) -> str:
    return " ".join(task.split())


def _unknown_key(table: dict, known: set[str]) -> str | None:
    """The first (in sorted order) key of a TOML table that is not one of `known`, or None."""
    return min(set(table) - known, default=None)


def load_task_map(path: str | Path) -> TaskMap:
    """Read and validate a task map; any deviation from the form is a `TaskMapError` naming the key."""
    path = Path(path)
    where = f"--task-map {path}"
    if not path.is_file():
        raise TaskMapError(f"{where}: no such file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise TaskMapError(f"{where}: not valid TOML ({e})") from None
    if (extra := _unknown_key(data, {"tasks"})) is not None:
        raise TaskMapError(f"{where}: unknown key {extra!r} (the map is a [tasks] table)")
    tasks = data.get("tasks")
    if not isinstance(tasks, dict) or not tasks:
        raise TaskMapError(f"{where}: needs a [tasks] table mapping task strings to instructions or subtasks")
    out: dict[str, str | tuple[SubtaskSpec, ...]] = {}
    for task, value in tasks.items():
        at = f"{where}: tasks.{json.dumps(task, ensure_ascii=False)}"
        if not _key(task):
            raise TaskMapError(f"{at}: empty task string")
        if _key(task) in out:
            raise TaskMapError(
                f"{at}: the task is mapped twice (task strings compare with whitespace collapsed)"
            )
        if isinstance(value, str):
            if not value.strip():
                raise TaskMapError(f"{at}: empty instruction")
            out[_key(task)] = " ".join(value.split())
            continue
        if not isinstance(value, dict):
            raise TaskMapError(f"{at}: expected an instruction (a string) or a table with subtasks = [...]")
        if (unknown := _unknown_key(value, {"subtasks"})) is not None:
            raise TaskMapError(f"{at}.{unknown}: unknown key (a task's table holds subtasks = [...])")
        out[_key(task)] = parse_subtasks(value.get("subtasks"), f"{at}.subtasks", TaskMapError)
    return TaskMap(path=path, tasks=out)


def parse_subtasks(items: Any, at: str, error: type[Exception]) -> tuple[SubtaskSpec, ...]:
    """A TOML list of `{text, target, destination}` tables -> subtask specs (each with the kind its text
    implies); anything else is `error` naming the item and key under `at` (a task map's or an edits
    file's `subtasks`)."""
    if not isinstance(items, list) or not items:
        raise error(f"{at}: expected a non-empty list of {{text, target, destination}}")
    specs = []
    for i, item in enumerate(items):
        here = f"{at}[{i}]"
        if not isinstance(item, dict):
            raise error(f"{here}: expected a table {{text, target, destination}}")
        if (bad := _unknown_key(item, _SUBTASK_KEYS)) is not None:
            raise error(f"{here}.{bad}: unknown key (text, target, destination)")
        for name in ("text", "target"):
            if not isinstance(item.get(name), str) or not item[name].strip():
                raise error(f"{here}.{name}: required, a non-empty string")
        dest = item.get("destination")
        if dest is not None and (not isinstance(dest, str) or not dest.strip()):
            raise error(f"{here}.destination: a non-empty string when given")
        target = clean_phrase(item["target"].lower())
        if not target:
            raise error(f"{here}.target: {item['target']!r} names no object")
        text = " ".join(item["text"].split())
        specs.append(
            SubtaskSpec(
                text=text,
                target=target,
                destination=clean_phrase(dest.lower()) or None if dest else None,
                kind=subtask_kind(text, target),
            )
        )
    return tuple(specs)


@dataclass(frozen=True)
class OverrideDecomposer:
    """`inner` with the overrides applied: `instruction` replaces every episode's; else a `task_map` entry
    replaces the task it names (an instruction goes to `inner`; explicit subtasks are the answer)."""

    inner: Decomposer
    instruction: str | None = None
    task_map: TaskMap | None = None

    @property
    def sees_frames(self) -> bool:
        return bool(getattr(self.inner, "sees_frames", False))

    @property
    def label(self) -> str:
        return self.inner.label

    def describe(self) -> dict[str, Any]:
        d = dict(self.inner.describe())
        override: dict[str, Any] = {}
        if self.instruction is not None:
            override["instruction"] = self.instruction
        if self.task_map is not None:
            override["task_map"] = self.task_map.describe()
        if override:
            d["override"] = override
        return d

    def effective(self, instruction: str) -> str | tuple[SubtaskSpec, ...]:
        """What the episode's `instruction` becomes: an instruction, or explicit subtasks."""
        if self.instruction is not None:
            return self.instruction
        if self.task_map is not None:
            return self.task_map.tasks.get(_key(instruction), instruction)
        return instruction

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        eff = self.effective(instruction)
        if not isinstance(eff, str):
            return Decomposition(
                eff, backend=TASK_MAP_BACKEND, instruction=", then ".join(s.text for s in eff)
            )
        d = self.inner.decompose(eff, episode=episode) if self.sees_frames else self.inner.decompose(eff)
        return replace(d, instruction=eff) if eff != instruction.strip() else d


def with_overrides(decomposer: Decomposer, instruction: str | None, task_map: Path | None) -> Decomposer:
    """`decomposer` wrapped with the overrides, or unchanged (same config, same cache keys) without any."""
    if instruction is not None and task_map is not None:
        raise TaskMapError("give --instruction or --task-map, not both")
    if instruction is not None and not instruction.strip():
        raise TaskMapError("--instruction: empty")
    if instruction is None and task_map is None:
        return decomposer
    tm = load_task_map(task_map) if task_map is not None else None
    text = " ".join(instruction.split()) if instruction is not None else None
    return OverrideDecomposer(decomposer, instruction=text, task_map=tm)
