"""LLM answers are untrusted data: parsed as JSON (never evaluated), checked against a JSON Schema and
against limits, and normalised into `SubtaskSpec`s. Anything else is a `SubtaskOutputError` naming why."""

from __future__ import annotations

import json
import re
from typing import Any

import jsonschema

from sam3d.annotate.subtasks.phrases import DETERMINERS, TOKEN_RE, clean_phrase, singular
from sam3d.annotate.subtasks.rules import DEFAULT_MAX_SUBTASKS  # one limit for the rules and the LLMs
from sam3d.schemas.records import SubtaskSpec

MAX_TEXT_CHARS = 300
MAX_PHRASE_CHARS = 80


def subtasks_json_schema(max_subtasks: int = DEFAULT_MAX_SUBTASKS) -> dict[str, Any]:
    """The JSON Schema of an answer, as sent to the endpoint (OpenAI `response_format` strict mode: every
    property required, no additional properties; `destination` may be null)."""
    return {
        "type": "object",
        "properties": {
            "subtasks": {
                "type": "array",
                "minItems": 1,
                "maxItems": max_subtasks,
                "items": {
                    "type": "object",
                    "properties": {
                        "text": {"type": "string", "minLength": 1, "maxLength": MAX_TEXT_CHARS},
                        "target": {"type": "string", "minLength": 1, "maxLength": MAX_PHRASE_CHARS},
                        "destination": {"type": ["string", "null"], "maxLength": MAX_PHRASE_CHARS},
                    },
                    "required": ["text", "target", "destination"],
                    "additionalProperties": False,
                },
            }
        },
        "required": ["subtasks"],
        "additionalProperties": False,
    }


class SubtaskOutputError(ValueError):
    """An answer that is not a valid decomposition (the reason is the message)."""


_FENCE = re.compile(r"^```[a-zA-Z]*\s*(.*?)\s*```$", re.S)


def _extract_json(text: str) -> Any:
    text = text.strip()
    fence = _FENCE.match(text)
    if fence:  # models often wrap JSON in a code fence despite being told not to
        text = fence.group(1)
    start = text.find("{")
    if start < 0:
        raise SubtaskOutputError(f"no JSON object in the answer: {_preview(text)}")
    try:
        # raw_decode: the first complete JSON value; trailing prose after it is ignored.
        value, _ = json.JSONDecoder().raw_decode(text, start)
    except json.JSONDecodeError as e:
        raise SubtaskOutputError(f"invalid JSON ({e.msg} at char {e.pos}): {_preview(text)}") from None
    return value


def _preview(text: str, n: int = 120) -> str:
    text = text.replace("\n", " ")
    return repr(text if len(text) <= n else text[:n] + "...")


def _content_words(text: str) -> set[str]:
    return {singular(w) for w in TOKEN_RE.findall(text.lower()) if w.isalnum() and w not in DETERMINERS}


def _grounded(phrase: str, instruction_words: set[str]) -> bool:
    words = _content_words(phrase) - {"of", "and"}
    return bool(words & instruction_words)


def parse_subtasks(
    text: str, max_subtasks: int = DEFAULT_MAX_SUBTASKS, instruction: str | None = None
) -> list[SubtaskSpec]:
    """Validate an LLM answer and return its subtasks (targets/destinations normalised like the rules').
    With `instruction`, every target and destination must share a word with it: a detector is prompted
    with these phrases, so an object the instruction never names is a hallucination, not a target."""
    value = _extract_json(text)
    validator = jsonschema.Draft202012Validator(subtasks_json_schema(max_subtasks))
    errors = sorted(validator.iter_errors(value), key=lambda e: list(e.absolute_path))
    if errors:
        e = errors[0]
        where = "/".join(str(p) for p in e.absolute_path) or "(root)"
        if isinstance(value, dict) and isinstance(value.get("subtasks"), list):
            n = len(value["subtasks"])
            if n > max_subtasks:
                raise SubtaskOutputError(f"{n} subtasks, more than the limit of {max_subtasks}")
        raise SubtaskOutputError(f"answer does not match the schema at {where}: {e.message}")
    specs = []
    for i, item in enumerate(value["subtasks"]):
        target = clean_phrase(item["target"].lower())
        if not target:
            raise SubtaskOutputError(f"subtask {i}: no target (got {item['target']!r})")
        dest = item["destination"]
        dest = clean_phrase(dest.lower()) if isinstance(dest, str) else None
        if dest in {"", "null", "none", "n/a", "-"}:
            dest = None
        text_i = " ".join(item["text"].split())
        if not text_i:
            raise SubtaskOutputError(f"subtask {i}: empty text")
        if instruction is not None:
            words = _content_words(instruction)
            for role, phrase in (("target", target), ("destination", dest)):
                if phrase is not None and not _grounded(phrase, words):
                    raise SubtaskOutputError(
                        f"subtask {i}: {role} {phrase!r} is not named in the instruction"
                    )
        specs.append(SubtaskSpec(text=text_i, target=target, destination=dest))
    return specs
