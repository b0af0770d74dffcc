"""The OpenAI-compatible backend against a real HTTP server on 127.0.0.1 (see conftest.chat_server)."""

from __future__ import annotations

import email.utils
import json
import logging
import time

import pytest

from sam3d.annotate.subtasks.backends import BackendError, OpenAIChatBackend, parse_retry_after
from sam3d.annotate.subtasks.decompose import DecompositionError, LLMDecomposer, SubtaskCache

INSTRUCTION = "turn on the stove and put the moka pot on it"
EXPECTED = [("stove", None), ("moka pot", "stove")]


def _decomposer(server, **kw) -> LLMDecomposer:
    backend_kw = {k: kw.pop(k) for k in list(kw) if k in OpenAIChatBackend.__dataclass_fields__}
    backend_kw.setdefault("backoff_s", 0.05)
    backend_kw.setdefault("jitter", 0.0)
    backend = OpenAIChatBackend(base_url=server.url, model="test-model", **backend_kw)
    return LLMDecomposer(backend=backend, **kw)


def _pairs(d):
    return [(s.target, s.destination) for s in d.subtasks]


def test_good_answer_and_request_shape(chat_server, monkeypatch):
    monkeypatch.setenv("SAM3D_TEST_KEY", "sk-secret-123")
    d = _decomposer(chat_server, api_key_env="SAM3D_TEST_KEY").decompose(INSTRUCTION)
    assert _pairs(d) == EXPECTED and d.backend == "openai:test-model" and not d.cached
    assert len(chat_server.seen) == 1
    req = chat_server.seen[0]
    assert req.path == "/v1/chat/completions"
    assert req.headers["Authorization"] == "Bearer sk-secret-123"
    assert req.body["model"] == "test-model"
    assert [m["role"] for m in req.body["messages"]] == ["system", "user"]
    assert INSTRUCTION in req.body["messages"][1]["content"]
    fmt = req.body["response_format"]
    assert fmt["type"] == "json_schema" and fmt["json_schema"]["strict"] is True
    assert fmt["json_schema"]["schema"]["required"] == ["subtasks"]


def test_invalid_json_is_retried_with_feedback(chat_server):
    chat_server.play(("invalid_json",))
    d = _decomposer(chat_server).decompose(INSTRUCTION)
    assert _pairs(d) == EXPECTED
    assert len(chat_server.seen) == 2 and len(d.attempts) == 2
    assert "invalid JSON" in d.attempts[0].error and d.attempts[1].error is None
    # The retry shows the model its rejected answer and why, and samples instead of decoding greedily.
    retry = chat_server.seen[1].body
    assert [m["role"] for m in retry["messages"]] == ["system", "user", "assistant", "user"]
    assert "rejected" in retry["messages"][3]["content"] and retry["temperature"] > 0


@pytest.mark.parametrize(
    "content, why",
    [
        ('{"subtasks": [{"text": "do it", "target": "", "destination": null}]}', "schema"),
        ('{"subtasks": [{"text": "do it", "destination": null}]}', "target"),
        (
            json.dumps(
                {"subtasks": [{"text": f"step {i}", "target": "cup", "destination": None} for i in range(40)]}
            ),
            "more than the limit",
        ),
        ('{"subtasks": []}', "schema"),
        ("__import__('os').system('echo pwned')", "no JSON object"),
    ],
)
def test_untrusted_answers_are_rejected_then_error(chat_server, content, why):
    chat_server.default = ("content", content)
    with pytest.raises(DecompositionError) as err:
        _decomposer(chat_server, max_attempts=3).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 3
    assert "after 3 attempt(s)" in str(err.value) and why in str(err.value)
    assert INSTRUCTION in str(err.value)


def test_rules_fallback_is_recorded(chat_server):
    chat_server.default = ("invalid_json",)
    d = _decomposer(chat_server, max_attempts=2, fallback=True).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 2
    assert _pairs(d) == EXPECTED  # the rules' answer
    assert d.backend == "openai:test-model+rules-fallback"
    assert "invalid JSON" in d.note and "2 attempt(s)" in d.note


def test_timeout_is_retried(chat_server):
    chat_server.play(("sleep", 1.5))
    t0 = time.monotonic()
    d = _decomposer(chat_server, timeout_s=0.3).decompose(INSTRUCTION)
    assert _pairs(d) == EXPECTED
    assert len(chat_server.seen) == 2
    assert d.attempts[0].requests == 2 and d.attempts[0].waits == (0.05,)
    assert time.monotonic() - t0 < 1.4  # the client gave up on the slow answer, it did not wait it out


def test_timeouts_exhaust_retries_with_a_clear_error(chat_server):
    chat_server.default = ("sleep", 1.0)
    with pytest.raises(DecompositionError, match=r"giving up after 3 requests; last: no answer within 0.2 s"):
        _decomposer(chat_server, timeout_s=0.2, max_retries=2).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 3  # 1 + 2 retries, and no further answer asked for


def test_500_is_retried_with_exponential_backoff(chat_server):
    chat_server.play(("status", 500), ("status", 503))
    slept: list[float] = []
    d = _decomposer(chat_server, backoff_s=0.05, sleep=lambda s: (slept.append(s), time.sleep(s))).decompose(
        INSTRUCTION
    )
    assert _pairs(d) == EXPECTED
    assert len(chat_server.seen) == 3
    assert slept == [0.05, 0.1] and d.attempts[0].waits == (0.05, 0.1)


def test_persistent_500_is_an_error_naming_the_status(chat_server):
    chat_server.default = ("status", 500)
    with pytest.raises(DecompositionError, match="HTTP 500"):
        _decomposer(chat_server, max_retries=3).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 4


def test_429_honours_retry_after(chat_server):
    chat_server.play(("429", "1"))
    d = _decomposer(chat_server, backoff_s=0.01).decompose(INSTRUCTION)
    assert _pairs(d) == EXPECTED
    assert len(chat_server.seen) == 2
    assert d.attempts[0].waits == (1.0,)
    # Measured on the server: the retry came at least Retry-After seconds after the 429 was sent.
    assert chat_server.seen[1].t - chat_server.replies[0] >= 0.95


def test_429_retry_after_beyond_the_limit_is_an_error(chat_server):
    chat_server.default = ("429", "3600")
    with pytest.raises(DecompositionError, match="retry after 3600 s"):
        _decomposer(chat_server, max_retry_after_s=60).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 1


def test_client_errors_are_not_retried_and_never_show_the_key(chat_server, monkeypatch, caplog):
    monkeypatch.setenv("SAM3D_TEST_KEY", "sk-secret-456")
    chat_server.default = ("status", 401)
    caplog.set_level(logging.DEBUG)
    backend = OpenAIChatBackend(base_url=chat_server.url, model="m", api_key_env="SAM3D_TEST_KEY")
    with pytest.raises(DecompositionError) as err:
        LLMDecomposer(backend=backend).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 1 and "HTTP 401" in str(err.value)
    assert chat_server.seen[0].headers["Authorization"] == "Bearer sk-secret-456"
    for text in (str(err.value), caplog.text, repr(backend)):
        assert "sk-secret-456" not in text


def test_unreachable_endpoint_is_a_clear_error():
    backend = OpenAIChatBackend(base_url="http://127.0.0.1:9/v1", model="m", max_retries=1, backoff_s=0.01)
    with pytest.raises(BackendError, match=r"127.0.0.1:9/v1/chat/completions: giving up after 2 requests"):
        backend.complete([{"role": "user", "content": "x"}], {}, 1)


def test_no_key_env_sends_no_authorization(chat_server, monkeypatch):
    monkeypatch.delenv("SAM3D_UNSET_KEY", raising=False)
    _decomposer(chat_server, api_key_env="SAM3D_UNSET_KEY").decompose(INSTRUCTION)
    assert "Authorization" not in chat_server.seen[0].headers


def test_cache_one_call_per_instruction(chat_server, tmp_path):
    """1693 episodes over 40 instructions make 40 calls: here 12 episodes over 3 instructions make 3, and a
    second run with the same cache makes none; another model or prompt version asks again."""
    from sam3d.annotate.subtasks.prompt import Prompt, load_prompt
    from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep

    # The server always answers the stove/moka pot decomposition: instructions that name those objects.
    instructions = [
        "put the moka pot on the stove",
        "switch the stove on, then put the moka pot on it",
        INSTRUCTION,
    ]
    episodes = [EpisodeInput(i, instructions[i % 3], None, None, 10) for i in range(12)]
    cache = SubtaskCache(tmp_path / "cache")
    for _ in range(2):
        step = SubtaskStep(decomposer=_decomposer(chat_server, cache=cache))
        records = [step.subtasks(ep) for ep in episodes]
        assert len(chat_server.seen) == 3
    assert {r.backend for r in records} == {"openai:test-model"}
    assert len(list((tmp_path / "cache").rglob("*.json"))) == 3
    assert _decomposer(chat_server, cache=cache).decompose(INSTRUCTION).cached
    backend = OpenAIChatBackend(base_url=chat_server.url, model="other-model")
    LLMDecomposer(backend=backend, cache=cache).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 4
    p = load_prompt()
    edited = Prompt(name=p.name, system=p.system + "\nBe brief.", user_template=p.user_template)
    assert edited.version != p.version
    _decomposer(chat_server, cache=cache, prompt=edited).decompose(INSTRUCTION)
    assert len(chat_server.seen) == 5


def test_fallbacks_are_not_cached(chat_server, tmp_path):
    chat_server.default = ("invalid_json",)
    cache = SubtaskCache(tmp_path / "cache")
    _decomposer(chat_server, cache=cache, fallback=True, max_attempts=1).decompose(INSTRUCTION)
    assert not list((tmp_path / "cache").rglob("*.json"))


def test_corrupt_cache_entry_is_rewritten(chat_server, tmp_path):
    cache = SubtaskCache(tmp_path / "cache")
    _decomposer(chat_server, cache=cache).decompose(INSTRUCTION)
    (entry,) = (tmp_path / "cache").rglob("*.json")
    entry.write_text("{not json")
    d = _decomposer(chat_server, cache=cache).decompose(INSTRUCTION)
    assert not d.cached and len(chat_server.seen) == 2 and json.loads(entry.read_text())["subtasks"]


def test_parse_retry_after_forms():
    assert parse_retry_after("2") == 2.0
    assert parse_retry_after("0.5") == 0.5
    assert parse_retry_after(None) is None and parse_retry_after("soon") is None
    now = time.time()
    date = email.utils.formatdate(now + 30, usegmt=True)
    assert 28 <= parse_retry_after(date, now=now) <= 31
