"""Fixtures of the subtasks tests: a real chat-completions HTTP server on 127.0.0.1 that plays a script of
behaviours, and tiny real transformers causal LMs (Llama architecture) saved to disk."""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

GOOD_ANSWER = {
    "subtasks": [
        {"text": "turn on the stove", "target": "stove", "destination": None},
        {"text": "put the moka pot on the stove", "target": "moka pot", "destination": "stove"},
    ]
}


@dataclass
class Seen:
    t: float
    path: str
    headers: dict[str, str]
    body: dict[str, Any]


@dataclass
class ChatServer:
    """Each request pops the next behaviour; when the script is empty, `default` is played.
    Behaviours: ("good", answer_dict) | ("content", raw_text) | ("invalid_json",) | ("sleep", seconds)
    | ("status", code) | ("429", retry_after_header) | ("answer_from", function of the request body)."""

    url: str
    script: deque = field(default_factory=deque)
    default: tuple = ("good", GOOD_ANSWER)
    seen: list[Seen] = field(default_factory=list)
    replies: list[float] = field(default_factory=list)  # when each reply was sent

    def play(self, *behaviours: tuple) -> None:
        self.script.extend(behaviours)


def _completion(content: str, model: str) -> bytes:
    return json.dumps(
        {
            "id": "chatcmpl-test",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": model,
            "choices": [
                {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
            ],
            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
        }
    ).encode()


@pytest.fixture
def chat_server():
    state: dict[str, ChatServer] = {}
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):  # keep pytest output clean
            pass

        def _send(self, code: int, body: bytes, headers: dict[str, str] | None = None) -> None:
            try:
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(body)
                state["s"].replies.append(time.monotonic())
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client gave up (a timeout test)

        def do_POST(self):  # noqa: N802 - http.server's naming
            s = state["s"]
            length = int(self.headers.get("Content-Length", 0))
            body = json.loads(self.rfile.read(length) or b"{}")
            with lock:
                s.seen.append(Seen(time.monotonic(), self.path, dict(self.headers), body))
                behaviour = s.script.popleft() if s.script else s.default
            if self.path != "/v1/chat/completions":
                return self._send(404, b'{"error": "not found"}')
            kind = behaviour[0]
            model = body.get("model", "")
            if kind == "good":
                return self._send(200, _completion(json.dumps(behaviour[1]), model))
            if kind == "content":
                return self._send(200, _completion(behaviour[1], model))
            if kind == "answer_from":  # a function of the request: a server that looks at what it got
                return self._send(200, _completion(json.dumps(behaviour[1](body)), model))
            if kind == "invalid_json":
                return self._send(
                    200, _completion('{"subtasks": [{"text": "turn on the stove", "target": ', model)
                )
            if kind == "sleep":
                time.sleep(behaviour[1])
                return self._send(200, _completion(json.dumps(GOOD_ANSWER), model))
            if kind == "status":
                return self._send(behaviour[1], b'{"error": {"message": "server error"}}')
            if kind == "429":
                return self._send(
                    429, b'{"error": {"message": "rate limited"}}', {"Retry-After": behaviour[1]}
                )
            raise AssertionError(f"unknown behaviour {behaviour}")

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    httpd.daemon_threads = True
    state["s"] = ChatServer(url=f"http://127.0.0.1:{httpd.server_address[1]}/v1")
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield state["s"]
    finally:
        httpd.shutdown()
        httpd.server_close()


# --- tiny local causal LMs -----------------------------------------------------------------------------

TRAINED_INSTRUCTION = "put the red cube in the blue bowl"
TRAINED_ANSWER = json.dumps(
    {
        "subtasks": [
            {"text": "put the red cube in the blue bowl", "target": "red cube", "destination": "blue bowl"}
        ]
    }
)
CHAT_TEMPLATE = (
    "{% for m in messages %}<|{{ m['role'] }}|>{{ m['content'] }}<|end|>{% endfor %}"
    "{% if add_generation_prompt %}<|assistant|>{% endif %}"
)


@dataclass(frozen=True)
class TinyLMs:
    random_path: Path  # random weights: its answers are garbage (the untrusted-output path)
    trained_path: Path  # the same weights with an output head fitted to answer `instruction`
    instruction: str = TRAINED_INSTRUCTION


@pytest.fixture(scope="session")
def tiny_lms(tmp_path_factory) -> TinyLMs:
    """A byte-level BPE tokenizer with a chat template and two 1-layer LlamaForCausalLM checkpoints, saved
    with save_pretrained and loaded back by path like a user's model. In the "trained" one the output head
    is fitted to one (prompt, answer) pair so greedy generation emits a valid answer: it proves the whole
    prompt -> chat template -> generate -> decode -> validate path with a real model class."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    from sam3d.annotate.subtasks.prompt import load_prompt

    prompt = load_prompt()
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=512,
        special_tokens=["<|bos|>", "<|pad|>", "<|system|>", "<|user|>", "<|assistant|>", "<|end|>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator([prompt.system, prompt.user_template, TRAINED_ANSWER], trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe, bos_token="<|bos|>", eos_token="<|end|>", pad_token="<|pad|>"
    )
    tok.chat_template = CHAT_TEMPLATE
    cfg = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=1024,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
        pad_token_id=tok.pad_token_id,
        tie_word_embeddings=False,
    )
    root = tmp_path_factory.mktemp("tiny_lms")
    torch.manual_seed(0)
    model = LlamaForCausalLM(cfg)
    model.save_pretrained(root / "random")
    tok.save_pretrained(root / "random")

    text = tok.apply_chat_template(
        prompt.messages(TRAINED_INSTRUCTION), tokenize=False, add_generation_prompt=True
    )
    p_ids = tok(text, add_special_tokens=False)["input_ids"]
    a_ids = tok(TRAINED_ANSWER, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
    ids = torch.tensor([p_ids + a_ids])
    # Fit only the output head, in closed form: the frozen random body maps each answer position to a
    # hidden state (64-d, in general position), and least squares makes the head score the next answer
    # token 10 and every other token 0 there. Greedy decoding then replays the answer exactly (its inputs
    # are the same tokens), at the cost of one forward pass instead of a training loop.
    with torch.no_grad():
        hidden = model.model(input_ids=ids).last_hidden_state[0, len(p_ids) - 1 : -1]  # (A, D)
        target = torch.zeros(len(a_ids), cfg.vocab_size)
        target[torch.arange(len(a_ids)), torch.tensor(a_ids)] = 10.0
        model.lm_head.weight.copy_((torch.linalg.pinv(hidden) @ target).T)
    model.save_pretrained(root / "trained")
    tok.save_pretrained(root / "trained")
    return TinyLMs(random_path=root / "random", trained_path=root / "trained")
