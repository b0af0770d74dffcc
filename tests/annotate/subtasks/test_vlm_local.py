"""The VLM as a local transformers model: a real Qwen2-VL architecture built tiny with random weights,
saved and loaded through the same path as a real one. Random weights answer garbage, so these test the
mechanics: the sheets reach the model as images, garbage goes to retries (shown the rejected answer),
then to --fallback or a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest
from vlm_helpers import framed_episode, write_tiny_qwen2_vl

from sam3d.annotate.subtasks.config import SubtasksConfig, build_decomposer
from sam3d.annotate.subtasks.contact_sheet import episode_keyframes
from sam3d.annotate.subtasks.decompose import DecompositionError
from sam3d.annotate.subtasks.vlm import LocalVisionBackend, VLMDecomposer, is_vision_model, vlm_messages


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tiny_vlm") / "qwen2-vl"
    write_tiny_qwen2_vl(folder)
    return folder


def _local(path: Path, **kw) -> VLMDecomposer:
    dec = build_decomposer(SubtasksConfig(backend="local", model_path=path, max_new_tokens=12, **kw))
    assert isinstance(dec, VLMDecomposer) and isinstance(dec.backend, LocalVisionBackend)
    return dec


def test_a_local_vlm_is_recognised_and_shown_the_sheets(tiny_vlm):
    assert is_vision_model(tiny_vlm)
    ep = framed_episode(seed=0)
    dec = _local(tiny_vlm, attempts=2)
    with pytest.raises(DecompositionError, match="no valid decomposition of 'pick and place' after 2") as err:
        dec.decompose("pick and place", episode=ep)
    assert "invalid answer" in str(err.value)
    # What the model was given: the instruction and one image per camera (placeholders expanded by the
    # processor into the sheet's patches), and on the retry its own rejected answer.
    model, proc = dec.backend._load()
    first, images = dec.backend.render(
        vlm_messages(dec.prompt, "pick and place", episode_keyframes(ep), dec.sheet)
    )
    assert first.count("<|image_pad|>") == 2 and len(images) == 2 and "Instruction: pick and place" in first
    enc = proc(text=[first], images=images, return_tensors="pt")
    assert (
        enc["pixel_values"].shape[0] > 0 and int((enc["input_ids"] == model.config.image_token_id).sum()) > 2
    )


def test_retries_show_the_rejected_answer_then_fallback(tiny_vlm):
    ep = framed_episode(seed=0, instruction="put the red cube in the blue bowl")
    dec = _local(tiny_vlm, attempts=2, fallback=True)
    d = dec.decompose(ep.instruction, episode=ep)
    assert d.backend.endswith("+rules-fallback") and d.backend.startswith("vlm-local:")
    assert [(s.target, s.destination) for s in d.subtasks] == [("red cube", "blue bowl")]
    assert len(d.attempts) == 2 and all(a.error for a in d.attempts)
    first, second = (a.prompt for a in d.attempts)
    assert first.count("<|image_pad|>") == 2 and second.count("<|image_pad|>") == 2
    assert "That answer was rejected" in second and "That answer was rejected" not in first


def test_a_broken_vlm_folder_is_a_clear_error(tiny_vlm, tmp_path):
    import shutil

    from sam3d.annotate.subtasks.backends import BackendError

    broken = tmp_path / "broken"
    shutil.copytree(tiny_vlm, broken)
    (broken / "model.safetensors").unlink()
    with pytest.raises(BackendError, match="cannot load a vision-language model"):
        _local(broken).backend._load()
