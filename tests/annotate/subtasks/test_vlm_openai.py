"""The VLM through an OpenAI-compatible endpoint (a real HTTP server on 127.0.0.1): it receives the
instruction and one contact sheet per camera as real `image_url` parts (PNG data URLs that decode), and
its scripted answer, naming a target for "pick and place", is what the subtasks record holds."""

from __future__ import annotations

import base64
import io
import json

import pytest
from PIL import Image
from vlm_helpers import framed_episode

from sam3d.annotate.subtasks.config import SubtasksConfig, build_decomposer
from sam3d.annotate.subtasks.decompose import DecompositionError
from sam3d.annotate.subtasks.step import SubtaskStep
from sam3d.annotate.subtasks.vlm import VLMDecomposer

ANSWER = {
    "subtasks": [
        {
            "text": "pick up the red cube and place it in the blue bowl",
            "target": "red cube",
            "destination": "blue bowl",
            "start_s": 0.0,
            "end_s": 1.2,
        }
    ]
}


def _vlm(chat_server, tmp_path, **kw) -> VLMDecomposer:
    cfg = SubtasksConfig(
        backend="openai",
        url=chat_server.url,
        model="vision-test",
        vision="yes",
        cache_dir=tmp_path / "cache",
        **kw,
    )
    dec = build_decomposer(cfg)
    assert isinstance(dec, VLMDecomposer) and dec.sees_frames
    return dec


def _images(body: dict) -> list[Image.Image]:
    parts = body["messages"][1]["content"]
    out = []
    for p in parts:
        if p["type"] == "image_url":
            url = p["image_url"]["url"]
            assert url.startswith("data:image/png;base64,")
            img = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
            img.load()
            out.append(img)
    return out


def test_vlm_sees_the_sheets_and_its_target_lands_in_the_subtasks(chat_server, tmp_path):
    chat_server.default = ("content", json.dumps(ANSWER))
    dec = _vlm(chat_server, tmp_path)
    ep = framed_episode(seed=0)
    record = SubtaskStep(decomposer=dec).subtasks(ep)
    assert [(s.target, s.destination) for s in record.subtasks] == [("red cube", "blue bowl")]
    assert record.backend == "vlm-openai:vision-test" and record.instruction == "pick and place"

    (seen,) = chat_server.seen
    body = seen.body
    text = " ".join(p["text"] for p in body["messages"][1]["content"] if p["type"] == "text")
    assert "Instruction: pick and place" in text and "observation.images.wrist" in text
    images = _images(body)
    assert len(images) == 2 and all(im.format == "PNG" and im.width == 4 * 256 for im in images)
    # Two rows of four keyframes under a 20-pixel header; the times are burned in (not blank tiles).
    assert images[0].height == 20 + 2 * 192 and images[1].height == 20 + 2 * 256
    schema = body["response_format"]["json_schema"]["schema"]
    assert {"start_s", "end_s"} <= set(schema["properties"]["subtasks"]["items"]["required"])

    # The disk cache is keyed by the frames: the same episode is answered from it, another is asked.
    again = SubtaskStep(decomposer=dec).subtasks(ep)
    assert again.subtasks == record.subtasks and len(chat_server.seen) == 1
    SubtaskStep(decomposer=dec).subtasks(framed_episode(seed=1))
    assert len(chat_server.seen) == 2


def test_vlm_spans_become_frames(chat_server, tmp_path):
    answer = {
        "subtasks": [
            {"text": "pick up the cube", "target": "cube", "destination": None, "start_s": 0.0, "end_s": 0.8},
            {
                "text": "put the cube in the box",
                "target": "cube",
                "destination": "box",
                "start_s": 0.9,
                "end_s": 1.9,
            },
        ]
    }
    chat_server.default = ("content", json.dumps(answer))
    ep = framed_episode(seed=0)  # 20 frames at 10 fps
    d = _vlm(chat_server, tmp_path).decompose("pick and place", episode=ep)
    assert d.spans == ((0, 8), (9, 19))
    assert [s.target for s in d.subtasks] == ["cube", "cube"]


def test_rejected_answers_are_shown_then_fallback_or_error(chat_server, tmp_path):
    backwards = json.loads(json.dumps(ANSWER))
    backwards["subtasks"][0].update(start_s=1.5, end_s=0.5)
    chat_server.play(("content", "I see a robot."), ("content", json.dumps(backwards)))
    chat_server.default = ("content", "still no JSON")
    ep = framed_episode(seed=0)
    dec = _vlm(chat_server, tmp_path, attempts=2)
    with pytest.raises(DecompositionError, match="no valid decomposition of 'pick and place' after 2") as err:
        dec.decompose("pick and place", episode=ep)
    assert "ends (0.5 s) before it starts (1.5 s)" in str(err.value)
    second = chat_server.seen[1].body["messages"]
    assert second[-2] == {"role": "assistant", "content": "I see a robot."}
    assert "That answer was rejected: no JSON object" in second[-1]["content"]
    assert len(_images(chat_server.seen[1].body)) == 2  # a retry shows the sheets again

    # --fallback: the rules, when they can read the instruction; else the error says both failed.
    fallback = _vlm(chat_server, tmp_path, attempts=1, fallback=True)
    d = fallback.decompose("put the cube in the box", episode=ep)
    assert d.backend == "vlm-openai:vision-test+rules-fallback" and "no JSON object" in d.note
    with pytest.raises(DecompositionError, match="the rules fallback failed too"):
        fallback.decompose("pick and place", episode=ep)


def test_sam3d_subtasks_dataset_with_a_vlm(chat_server, tmp_path, lerobot_dataset_factory, episodes_factory):
    """`sam3d subtasks --dataset ROOT --llm openai --vision yes`: episodes read with their frames, the
    answer's target in the EpisodeSubtasks records written under --out."""
    import dataclasses

    from typer.testing import CliRunner

    from sam3d.cli import app

    eps = [
        dataclasses.replace(e, instruction="pick and place")
        for e in episodes_factory(2, n_frames=8, cameras={"observation.images.front": (32, 32)})
    ]
    root = lerobot_dataset_factory(eps)
    untimed = {"subtasks": [dict(ANSWER["subtasks"][0], start_s=None, end_s=None)]}
    chat_server.default = ("content", json.dumps(untimed))
    out = tmp_path / "out"
    args = [
        "subtasks",
        "--dataset",
        str(root),
        "--llm",
        "openai",
        "--vision",
        "yes",
        "--url",
        chat_server.url,
    ]
    args += ["--model", "vision-test", "--no-cache", "--out", str(out), "--json"]
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    records = [json.loads(p.read_text()) for p in sorted((out / "subtasks").rglob("episode_*.json"))]
    assert len(records) == 2 and all(r["subtasks"][0]["target"] == "red cube" for r in records)
    assert len(chat_server.seen) == 2 and all(len(_images(s.body)) == 1 for s in chat_server.seen)
