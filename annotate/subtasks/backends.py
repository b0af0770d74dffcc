"""LLM backends for decomposition: any OpenAI-compatible chat endpoint over HTTP, and a local transformers
causal LM loaded from a path. Both turn chat messages into raw answer text; validating that text is the
decomposer's job (`output.parse_subtasks`)."""

from __future__ import annotations

import email.utils
import logging
import os
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from sam3d.errors import FailedError

log = logging.getLogger(__name__)

# Statuses worth retrying: rate limited, server overloaded or restarting. Anything else (400 bad request,
# 401 bad key, 404 wrong URL or model) will not get better by asking again.
RETRY_STATUSES = {408, 409, 429, 500, 502, 503, 504}


class BackendError(FailedError, RuntimeError):
    """The backend could not produce an answer (endpoint unreachable, refused, or the model failed)."""


@dataclass(frozen=True)
class Completion:
    text: str
    requests: int = 1  # HTTP requests made for this answer (1 + transport retries)
    waits: tuple[float, ...] = ()  # seconds slept before each retry
    prompt: str | None = None  # the rendered prompt, where the backend renders one (local)
    new_tokens: int | None = None  # tokens generated, where known


class ChatBackend(Protocol):
    """Turns chat messages into the model's answer text. `attempt` counts from 1; later attempts may sample."""

    kind: str  # "openai" or "local": the backend part of the cache key
    model: str  # model name or path: the model part of the cache key

    @property
    def label(self) -> str: ...

    def complete(
        self, messages: list[dict[str, str]], schema: dict[str, Any], attempt: int
    ) -> Completion: ...


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a `Retry-After` header (delta-seconds or an HTTP date), or None if absent/bad."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass(frozen=True)
class OpenAIChatBackend:
    """An OpenAI-compatible `/chat/completions` endpoint (OpenAI, vLLM, ollama, llama.cpp server, ...).

    The answer is requested as JSON matching the subtasks schema (`response_format` json_schema, strict).
    The API key is read from the environment variable named by `api_key_env` at request time; it is never
    stored on this object, logged or put in an error message.
    """

    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = "default"
    api_key_env: str | None = "OPENAI_API_KEY"
    timeout_s: float = 60.0
    max_retries: int = 4  # transport retries per answer (timeouts, connection errors, RETRY_STATUSES)
    backoff_s: float = 1.0  # first backoff; doubles per retry
    max_backoff_s: float = 30.0
    max_retry_after_s: float = 300.0  # a server asking for longer than this is an error, not a wait
    jitter: float = 0.1  # +- fraction of each backoff, so many workers do not retry in lockstep
    temperature: float = 0.0
    max_tokens: int = 1024
    json_schema: bool = True  # False: ask for {"type": "json_object"} (servers without schema support)
    sleep: Callable[[float], None] = field(default=time.sleep, repr=False, compare=False)
    kind: str = field(default="openai", init=False)

    @property
    def label(self) -> str:
        return f"openai:{self.model}"

    @property
    def url(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env, "") if self.api_key_env else ""
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def _backoff(self, retry: int) -> float:
        wait = min(self.max_backoff_s, self.backoff_s * 2 ** (retry - 1))
        if self.jitter:
            wait *= 1 + random.uniform(-self.jitter, self.jitter)
        return max(0.0, wait)

    def complete(self, messages: list[dict[str, str]], schema: dict[str, Any], attempt: int) -> Completion:
        import httpx

        body: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            # A retry after an invalid answer samples, so it does not repeat the same mistake.
            "temperature": self.temperature if attempt <= 1 else max(self.temperature, 0.7),
            "max_tokens": self.max_tokens,
        }
        if self.json_schema:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "subtasks", "strict": True, "schema": schema},
            }
        else:
            body["response_format"] = {"type": "json_object"}
        waits: list[float] = []
        requests = 0
        last = ""
        with httpx.Client(timeout=self.timeout_s, headers=self._headers()) as client:
            while True:
                requests += 1
                retry_after: float | None = None
                try:
                    log.debug("POST %s model=%s (request %d)", self.url, self.model, requests)
                    resp = client.post(self.url, json=body)
                except httpx.TimeoutException:
                    last = f"no answer within {self.timeout_s:g} s"
                except httpx.TransportError as e:
                    last = f"{type(e).__name__}: {e}"
                else:
                    if resp.status_code == 200:
                        return Completion(_content(resp), requests=requests, waits=tuple(waits))
                    last = f"HTTP {resp.status_code}: {resp.text[:200]!r}"
                    if resp.status_code not in RETRY_STATUSES:
                        raise BackendError(f"{self.url} refused the request: {last}")
                    retry_after = parse_retry_after(resp.headers.get("Retry-After"))
                if requests > self.max_retries:
                    raise BackendError(f"{self.url}: giving up after {requests} requests; last: {last}")
                if retry_after is not None:
                    if retry_after > self.max_retry_after_s:
                        raise BackendError(
                            f"{self.url} asks to retry after {retry_after:g} s (limit {self.max_retry_after_s:g} s);"
                            f" last: {last}"
                        )
                    wait = retry_after
                else:
                    wait = self._backoff(requests)
                log.warning("%s: %s; retrying in %.2f s", self.url, last, wait)
                waits.append(wait)
                self.sleep(wait)


def _content(resp: Any) -> str:
    """The answer text of a chat-completions response; a malformed body reads as an invalid answer ("")."""
    try:
        data = resp.json()
        content = data["choices"][0]["message"].get("content")
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        return resp.text
    return content if isinstance(content, str) else ""


@dataclass(frozen=True)
class LocalCausalLMBackend:
    """A transformers causal LM and its tokenizer loaded from a local directory (no hub access).

    The prompt goes through the tokenizer's chat template when it has one, else a plain
    "System/User/Assistant" layout. Attempt 1 decodes greedily; later attempts sample (seeded), so a retry
    can produce a different answer.
    """

    path: Path
    max_new_tokens: int = 512
    device: str = "cpu"
    dtype: str = "auto"
    seed: int = 0
    kind: str = field(default="local", init=False)
    _loaded: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        # Workers (Ray, multiprocessing) get the path, not the loaded weights or the lock.
        return {k: v for k, v in self.__dict__.items() if k not in ("_loaded", "_lock")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "_loaded", {})
        object.__setattr__(self, "_lock", threading.Lock())

    @property
    def model(self) -> str:
        return str(Path(self.path).resolve())

    @property
    def label(self) -> str:
        return f"local:{self.path}"

    def _load(self) -> tuple[Any, Any]:
        with self._lock:
            if not self._loaded:
                self._loaded.update(
                    zip(
                        ("model", "tokenizer"),
                        load_local_causal_lm(self.path, self.device, self.dtype),
                        strict=True,
                    )
                )
        return self._loaded["model"], self._loaded["tokenizer"]

    def render(self, messages: list[dict[str, str]]) -> str:
        """The prompt text the model sees."""
        _, tok = self._load()
        if getattr(tok, "chat_template", None):
            return tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        parts = [f"{m['role'].capitalize()}: {m['content']}" for m in messages]
        return "\n\n".join(parts) + "\n\nAssistant:"

    def complete(self, messages: list[dict[str, str]], schema: dict[str, Any], attempt: int) -> Completion:
        model, tok = self._load()
        prompt = self.render(messages)
        # A chat template already contains the special tokens it needs.
        enc = tok(prompt, return_tensors="pt", add_special_tokens=not getattr(tok, "chat_template", None))
        return self._generate(model, tok, enc, prompt, attempt, "local model")

    def _generate(self, model: Any, tok: Any, enc: Any, prompt: str, attempt: int, what: str) -> Completion:
        """Generate from the encoded prompt: greedy on attempt 1, seeded sampling after (a retry can then
        produce a different answer)."""
        import torch

        enc = {k: v.to(model.device) if hasattr(v, "to") else v for k, v in enc.items()}
        pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        gen_kwargs: dict[str, Any] = {"max_new_tokens": self.max_new_tokens, "pad_token_id": pad}
        if attempt <= 1:
            gen_kwargs["do_sample"] = False
        else:
            gen_kwargs.update(do_sample=True, temperature=0.7, top_p=0.95)
            torch.manual_seed(self.seed + attempt)
        try:
            with torch.inference_mode():
                out = model.generate(**enc, **gen_kwargs)
        except Exception as e:  # noqa: BLE001 - any generation failure is this backend's failure
            raise BackendError(f"{what} {self.path}: generation failed: {type(e).__name__}: {e}") from e
        new = out[0, enc["input_ids"].shape[1] :]
        text = tok.decode(new, skip_special_tokens=True)
        return Completion(text, prompt=prompt, new_tokens=int(new.shape[0]))


def load_local_causal_lm(path: str | Path, device: str = "cpu", dtype: str = "auto") -> tuple[Any, Any]:
    """Load a causal LM and tokenizer from a local directory; a checkpoint that does not fit its config
    (missing or unexpected weights) is an error, never a silently random model."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    return load_local_pretrained(path, AutoModelForCausalLM, AutoTokenizer, "a causal LM", device, dtype)


def load_local_pretrained(
    path: str | Path, model_cls: Any, preprocessor_cls: Any, what: str, device: str, dtype: str
) -> tuple[Any, Any]:
    """`model_cls` and `preprocessor_cls` (transformers' `Auto*` classes) from a `save_pretrained` folder,
    offline; missing, unexpected or mismatched weights are a `BackendError`."""
    path = Path(path)
    if not path.is_dir():
        raise BackendError(f"local model path {path} is not a directory (expected a save_pretrained folder)")
    try:
        pre = preprocessor_cls.from_pretrained(path, local_files_only=True)
        model, info = model_cls.from_pretrained(
            path, local_files_only=True, dtype=dtype, output_loading_info=True
        )
    except (OSError, ValueError, KeyError, RuntimeError) as e:
        raise BackendError(f"cannot load {what} from {path}: {e}") from e
    bad = {k: v for k, v in info.items() if k in ("missing_keys", "unexpected_keys", "mismatched_keys") and v}
    if bad:
        detail = "; ".join(f"{k}: {sorted(map(str, v))[:5]}" for k, v in bad.items())
        raise BackendError(f"checkpoint at {path} does not match its config ({detail})")
    model.to(device).eval()
    return model, pre
