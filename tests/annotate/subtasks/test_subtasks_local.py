"""The local transformers backend with tiny real LlamaForCausalLM checkpoints loaded by path."""

from __future__ import annotations

import json
import pickle

import pytest

from sam3d.annotate.subtasks.backends import BackendError, LocalCausalLMBackend, load_local_causal_lm
from sam3d.annotate.subtasks.decompose import DecompositionError, LLMDecomposer, SubtaskCache


def test_trained_tiny_model_answers_through_the_chat_template(tiny_lms, tmp_path):
    backend = LocalCausalLMBackend(path=tiny_lms.trained_path, max_new_tokens=64)
    cache = SubtaskCache(tmp_path / "cache")
    d = LLMDecomposer(backend=backend, cache=cache).decompose(tiny_lms.instruction)
    assert [(s.target, s.destination) for s in d.subtasks] == [("red cube", "blue bowl")]
    assert d.backend == f"local:{tiny_lms.trained_path}" and len(d.attempts) == 1
    (att,) = d.attempts
    # The prompt went through the tokenizer's chat template: its role markers, the system prompt, the
    # instruction, and the generation prompt at the end.
    assert att.prompt.startswith("<|system|>You split a robot manipulation instruction")
    assert f"<|user|>Instruction: {tiny_lms.instruction}" in att.prompt
    assert att.prompt.endswith("<|assistant|>")
    assert 0 < att.new_tokens < 64  # stopped at the end-of-turn token, before the budget
    assert json.loads(att.text)["subtasks"][0]["target"] == "red cube"
    again = LLMDecomposer(backend=LocalCausalLMBackend(path=tiny_lms.trained_path), cache=cache)
    assert again.decompose(tiny_lms.instruction).cached


def test_random_model_output_is_untrusted_retried_then_a_clear_error(tiny_lms):
    backend = LocalCausalLMBackend(path=tiny_lms.random_path, max_new_tokens=24)
    with pytest.raises(DecompositionError) as err:
        LLMDecomposer(backend=backend, max_attempts=3).decompose("put both moka pots on the stove")
    msg = str(err.value)
    assert f"local:{tiny_lms.random_path}" in msg and "after 3 attempt(s)" in msg and "invalid answer" in msg


def test_random_model_with_fallback_records_the_rules(tiny_lms):
    backend = LocalCausalLMBackend(path=tiny_lms.random_path, max_new_tokens=24)
    d = LLMDecomposer(backend=backend, max_attempts=2, fallback=True).decompose(
        "put both moka pots on the stove"
    )
    assert [(s.target, s.destination) for s in d.subtasks] == [("moka pot", "stove")] * 2
    assert d.backend == f"local:{tiny_lms.random_path}+rules-fallback"
    assert "2 attempt(s)" in d.note and "invalid answer" in d.note
    first, second = d.attempts
    # Both answers came from real generation (greedy, then sampled) and were rejected.
    assert first.error and second.error and first.new_tokens >= 1 and second.new_tokens >= 1
    # The retry's prompt carries the rejected answer and the reason back to the model.
    assert "That answer was rejected" in second.prompt and "<|assistant|>" in second.prompt


def test_greedy_first_attempt_is_deterministic(tiny_lms):
    messages = [{"role": "user", "content": "Instruction: open the drawer"}]
    a = LocalCausalLMBackend(path=tiny_lms.random_path, max_new_tokens=12).complete(messages, {}, 1)
    b = LocalCausalLMBackend(path=tiny_lms.random_path, max_new_tokens=12).complete(messages, {}, 1)
    assert a.text == b.text and a.new_tokens == b.new_tokens


def test_backend_pickles_without_its_weights(tiny_lms):
    backend = LocalCausalLMBackend(path=tiny_lms.random_path, max_new_tokens=4)
    backend.complete([{"role": "user", "content": "x"}], {}, 1)
    clone = pickle.loads(pickle.dumps(backend))
    assert clone == backend and clone._loaded == {}


def test_missing_path_is_a_clear_error(tmp_path):
    with pytest.raises(BackendError, match="not a directory"):
        load_local_causal_lm(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BackendError, match="cannot load a causal LM"):
        load_local_causal_lm(tmp_path / "empty")


def test_checkpoint_that_does_not_match_its_config_is_an_error(tiny_lms, tmp_path):
    """Never a silently random model: weights saved for one shape under a config of another."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_lms.random_path, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["num_hidden_layers"] = 3  # layer 2 has no weights in the checkpoint
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(BackendError, match="does not match its config"):
        load_local_causal_lm(bad)
