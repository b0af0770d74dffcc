"""A vision-language decomposer: the instruction plus one contact sheet of keyframes per camera (times
burned in, `contact_sheet.py`) go to a VLM, which names the subtasks with detector-groundable targets,
even when the instruction names none ("pick and place"), and optionally when each one happens.

Backends: any OpenAI-compatible endpoint serving a vision model (`OpenAIChatBackend`: the sheets travel
as `image_url` content parts holding PNG data URLs), or a local transformers image-text-to-text model
(`LocalVisionBackend`: AutoProcessor + AutoModelForImageTextToText from a save_pretrained folder). The
answer is untrusted like a text LLM's: schema, limits, retries with the rejected answer shown, then
`--fallback` to the rules or an error. The disk cache is keyed by the keyframes' digest as well as the
instruction, backend, model and prompt version.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from sam3d.annotate.subtasks.backends import (
    Completion,
    LocalCausalLMBackend,
    load_local_pretrained,
)
from sam3d.annotate.subtasks.contact_sheet import (
    Keyframes,
    SheetConfig,
    decode_data_url,
    episode_keyframes,
    png_data_url,
    sheets,
)
from sam3d.annotate.subtasks.decompose import (
    Decomposition,
    DecompositionError,
    SubtaskCache,
    ask,
    rules_fallback,
)
from sam3d.annotate.subtasks.output import (
    DEFAULT_MAX_SUBTASKS,
    SubtaskOutputError,
    _extract_json,
    parse_subtasks,
    subtasks_json_schema,
)
from sam3d.annotate.subtasks.prompt import Prompt, load_prompt
from sam3d.schemas.records import SubtaskSpec

log = logging.getLogger(__name__)

VLM_PROMPT = "vlm-decompose-v1"


def vlm_json_schema(max_subtasks: int = DEFAULT_MAX_SUBTASKS) -> dict[str, Any]:
    """The subtasks schema plus each subtask's `start_s` / `end_s` (seconds, or null)."""
    schema = subtasks_json_schema(max_subtasks)
    item = schema["properties"]["subtasks"]["items"]
    for name in ("start_s", "end_s"):
        item["properties"][name] = {"type": ["number", "null"], "minimum": 0}
    item["required"] = [*item["required"], "start_s", "end_s"]
    return schema


def parse_vlm_answer(
    text: str, keyframes: Keyframes, max_subtasks: int = DEFAULT_MAX_SUBTASKS
) -> tuple[list[SubtaskSpec], tuple[tuple[int, int] | None, ...] | None]:
    """Validate a VLM answer -> (subtasks, per-subtask inclusive frame spans or None). Times are seconds
    as the sheets label them; a span that ends before it starts or lies outside the episode is rejected
    (the model sees why and answers again)."""
    value = _extract_json(text)
    if not isinstance(value, dict) or not isinstance(value.get("subtasks"), list):
        raise SubtaskOutputError('answer does not match the schema at (root): needs {"subtasks": [...]}')
    times: list[tuple[Any, Any]] = []
    plain = []
    for i, item in enumerate(value["subtasks"]):
        if not isinstance(item, dict):
            raise SubtaskOutputError(f"answer does not match the schema at subtasks/{i}: not an object")
        item = dict(item)
        times.append((item.pop("start_s", None), item.pop("end_s", None)))
        plain.append(item)
    # Targets need not appear in the instruction: naming them from the frames is the point.
    specs = parse_subtasks(json.dumps({"subtasks": plain}), max_subtasks, instruction=None)
    duration = (keyframes.length - 1) / keyframes.fps
    slack = 1.0 / keyframes.fps + 1e-6
    spans: list[tuple[int, int] | None] = []
    for i, (a, b) in enumerate(times):
        if a is None and b is None:
            spans.append(None)
            continue
        if not all(isinstance(t, int | float) and not isinstance(t, bool) for t in (a, b)):
            raise SubtaskOutputError(f"subtask {i}: start_s and end_s must both be seconds, or both null")
        if a < 0 or b > duration + slack:
            raise SubtaskOutputError(
                f"subtask {i}: {a:g}-{b:g} s lies outside the episode (0-{duration:.2f} s)"
            )
        if b < a:
            raise SubtaskOutputError(f"subtask {i}: ends ({b:g} s) before it starts ({a:g} s)")
        last = keyframes.length - 1
        spans.append((min(last, round(a * keyframes.fps)), min(last, round(b * keyframes.fps))))
    return specs, (tuple(spans) if any(s is not None for s in spans) else None)


def vlm_messages(prompt: Prompt, instruction: str, keyframes: Keyframes, config: SheetConfig) -> list[dict]:
    """OpenAI chat messages: the system text, then the user text and one `image_url` part per camera."""
    parts: list[dict[str, Any]] = [
        {"type": "text", "text": prompt.user_template.replace("{instruction}", instruction.strip())}
    ]
    for cam, image in sheets(keyframes, config).items():
        parts.append({"type": "text", "text": f"Camera {cam}:"})
        parts.append({"type": "image_url", "image_url": {"url": png_data_url(image)}})
    return [{"role": "system", "content": prompt.system}, {"role": "user", "content": parts}]


@dataclass(frozen=True)
class VLMDecomposer:
    """Decompose an episode's instruction by showing a VLM its contact sheets (see the module docstring)."""

    backend: Any  # OpenAIChatBackend or LocalVisionBackend: complete(messages, schema, attempt)
    prompt: Prompt = field(default_factory=lambda: load_prompt(VLM_PROMPT))
    max_attempts: int = 3
    max_subtasks: int = DEFAULT_MAX_SUBTASKS
    fallback: bool = False
    cache: SubtaskCache | None = None
    sheet: SheetConfig = SheetConfig()
    sees_frames: ClassVar[bool] = True

    @property
    def label(self) -> str:
        return f"vlm-{self.backend.label}"

    def describe(self) -> dict[str, Any]:
        return {
            "backend": f"vlm-{self.backend.kind}",
            "model": self.backend.model,
            "prompt": self.prompt.version,
            "max_attempts": self.max_attempts,
            "max_subtasks": self.max_subtasks,
            "fallback": self.fallback,
            "sheet": self.sheet.describe(),
        }

    def cache_key(self, instruction: str, keyframes: Keyframes) -> str:
        blob = json.dumps(
            [
                instruction.strip(),
                f"vlm-{self.backend.kind}",
                self.backend.model,
                self.prompt.version,
                keyframes.digest(),
                self.sheet.describe(),
            ],
            separators=(",", ":"),
        )
        return hashlib.sha256(blob.encode()).hexdigest()

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        if not instruction.strip():
            raise DecompositionError("empty instruction")
        keyframes = episode_keyframes(episode, self.sheet)
        key = self.cache_key(instruction, keyframes)
        if self.cache is not None and (entry := self.cache.get_entry(key)) is not None:
            spans = entry.get("spans")
            return Decomposition(
                tuple(SubtaskSpec.model_validate(s) for s in entry["subtasks"]),
                backend=self.label,
                cached=True,
                spans=None if spans is None else tuple(None if s is None else (s[0], s[1]) for s in spans),
            )
        result, attempts, reason = ask(
            self.backend,
            vlm_messages(self.prompt, instruction, keyframes, self.sheet),
            vlm_json_schema(self.max_subtasks),
            lambda text: parse_vlm_answer(text, keyframes, self.max_subtasks),
            self.max_attempts,
            f"{self.label} for {instruction!r}",
        )
        if result is not None:
            specs, spans = result
            if self.cache is not None:
                self.cache.put(
                    key,
                    specs,
                    {
                        "instruction": instruction,
                        "backend": f"vlm-{self.backend.kind}",
                        "model": self.backend.model,
                        "prompt_version": self.prompt.version,
                        "frames": keyframes.digest(),
                        "spans": None if spans is None else [None if s is None else list(s) for s in spans],
                    },
                )
            return Decomposition(tuple(specs), backend=self.label, attempts=tuple(attempts), spans=spans)
        summary = f"{self.label}: no valid decomposition of {instruction!r} after {len(attempts)} attempt(s): {reason}"
        return rules_fallback(self.label, instruction, summary, attempts, self.fallback, self.max_subtasks)


@dataclass(frozen=True)
class FramesWhenVague:
    """`--llm openai --llm-vision auto`: an instruction that names its targets goes to the text LLM; one
    that names none ("pick and place": the rules find no target in it) goes to the VLM with the episode's
    frames, since the frames are all its answer can rest on (and a target seen in them is accepted)."""

    text: Any  # LLMDecomposer
    vision: VLMDecomposer
    max_subtasks: int = DEFAULT_MAX_SUBTASKS
    sees_frames: ClassVar[bool] = True
    frames_optional: ClassVar[bool] = True  # an instruction alone is decomposed by the text LLM

    @property
    def label(self) -> str:
        return self.text.label

    def describe(self) -> dict[str, Any]:
        return {"vision": "auto: when the instruction names no target", **self.vision.describe()}

    def vague(self, instruction: str) -> bool:
        from sam3d.annotate.subtasks.clauses import RuleParseError
        from sam3d.annotate.subtasks.decompose import RuleDecomposer

        try:
            RuleDecomposer(max_subtasks=self.max_subtasks).decompose(instruction)
        except RuleParseError:
            return True
        return False

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        if episode is not None and self.vague(instruction):
            return self.vision.decompose(instruction, episode)
        return self.text.decompose(instruction)


def is_vision_model(path: str | Path) -> bool:
    """Does the save_pretrained folder hold a vision-language model (its config has a vision part)?"""
    try:
        cfg = json.loads((Path(path) / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and "vision_config" in cfg


@dataclass(frozen=True)
class LocalVisionBackend(LocalCausalLMBackend):
    """A transformers image-text-to-text model and its processor loaded from a local folder (no hub).

    OpenAI-format messages are turned into the processor's chat format (`image_url` data URLs decoded to
    images, in order); attempt 1 decodes greedily, later attempts sample (seeded). The fields, pickling
    and generation are the text backend's."""

    def _load(self) -> tuple[Any, Any]:
        with self._lock:
            if not self._loaded:
                model, proc = load_local_vlm(self.path, self.device, self.dtype)
                self._loaded.update(model=model, processor=proc)
        return self._loaded["model"], self._loaded["processor"]

    @staticmethod
    def to_processor_messages(messages: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[Any]]:
        """OpenAI messages -> (the processor's chat messages, the images in order)."""
        out, images = [], []
        for m in messages:
            content = m["content"]
            if isinstance(content, str):
                out.append({"role": m["role"], "content": [{"type": "text", "text": content}]})
                continue
            parts = []
            for p in content:
                if p.get("type") == "image_url":
                    images.append(decode_data_url(p["image_url"]["url"]))
                    parts.append({"type": "image"})
                else:
                    parts.append({"type": "text", "text": p.get("text", "")})
            out.append({"role": m["role"], "content": parts})
        return out, images

    def render(self, messages: list[dict[str, Any]]) -> tuple[str, list[Any]]:
        """The prompt text the model sees (image placeholders in place) and the images."""
        _, proc = self._load()
        chat, images = self.to_processor_messages(messages)
        return proc.apply_chat_template(chat, tokenize=False, add_generation_prompt=True), images

    def complete(self, messages: list[dict[str, Any]], schema: dict[str, Any], attempt: int) -> Completion:
        model, proc = self._load()
        prompt, images = self.render(messages)
        enc = proc(text=[prompt], images=images or None, return_tensors="pt")
        return self._generate(model, getattr(proc, "tokenizer", proc), enc, prompt, attempt, "local VLM")


def load_local_vlm(path: str | Path, device: str = "cpu", dtype: str = "auto") -> tuple[Any, Any]:
    """Load an image-text-to-text model and its processor from a local folder; a checkpoint that does not
    fit its config (missing or unexpected weights) is an error, never a silently random model."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    return load_local_pretrained(
        path, AutoModelForImageTextToText, AutoProcessor, "a vision-language model", device, dtype
    )
