"""The way out the vague-task message offers, tried as a new user would on the real SO-101 sample (task
"pick and place"): the command it gives for an OpenAI-compatible endpoint annotates and verifies, against a
scripted server on 127.0.0.1 that answers from the image it receives (the frames show a white letter D).
An endpoint is shown the frames when the instruction names no target (`--llm-vision auto`), and a target
taken from the frames is accepted."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil

import pytest
from PIL import Image
from typer.testing import CliRunner

from sam3d.cli import app

SEEN_TARGET = "white letter d"


def _answer_from_images(body: dict) -> dict:
    """What a VLM serving these frames would say: with an image, the object it shows; without one, a
    guess the instruction does not name either (and that is what gets rejected)."""
    parts = body["messages"][-1]["content"]
    images = []
    for p in parts if isinstance(parts, list) else []:
        if p.get("type") == "image_url":
            img = Image.open(io.BytesIO(base64.b64decode(p["image_url"]["url"].split(",", 1)[1])))
            img.load()
            images.append(img)
    if not images:
        return {
            "subtasks": [{"text": "pick up the white letter d", "target": SEEN_TARGET, "destination": None}]
        }
    return {
        "subtasks": [
            {
                "text": f"pick up the {SEEN_TARGET} and place it down",
                "target": SEEN_TARGET,
                "destination": None,
                "start_s": None,
                "end_s": None,
            }
        ]
    }


def _sam3d(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args), catch_exceptions=False)
    return res.exit_code, " ".join(res.output.split())


@pytest.mark.slow  # two annotate runs of the real SO-101 sample: 1.5 to 3 minutes on 2 cores
@pytest.mark.timeout(1800)
def test_vague_task_message_command_annotates_with_an_endpoint(shared_samples, chat_server, tmp_path):
    ds = str(shared_samples / "lerobot" / "so101_wrist_v30")
    common = ["--preset", "tiny", "--episodes", "4:5", "--no-progress"]
    common += ["--models-dir", str(tmp_path / "models"), "--step-cache", str(tmp_path / "step_cache")]
    code, output = _sam3d("annotate", ds, "--out", str(tmp_path / "A0"), *common)
    assert code == 2, output
    offered = re.search(r"\(an OpenAI-compatible endpoint: (--llm openai [^)]*)\)", output)
    assert offered, output
    flags = offered.group(1).replace("URL", chat_server.url).replace("NAME", "vision-test").split()
    assert flags[flags.index("--llm-vision") + 1] == "yes"
    i = flags.index("--llm-vision")
    chat_server.default = ("answer_from", _answer_from_images)
    # The command as the message gives it; then without --llm-vision: the instruction names no target, so
    # the frames are what the answer rests on and auto shows them too.
    for name, given in (("given", flags), ("auto", flags[:i] + flags[i + 2 :])):
        chat_server.seen.clear()
        shutil.rmtree(tmp_path / "step_cache" / "llm", ignore_errors=True)  # ask the server again
        out = tmp_path / name
        code, output = _sam3d("annotate", ds, "--out", str(out), *given, *common)
        assert code == 0, f"{name}: {output}"
        assert _sam3d("verify", str(out))[0] == 0
        asked = [s.body for s in chat_server.seen]
        assert asked and all(
            any(p.get("type") == "image_url" for p in b["messages"][-1]["content"]) for b in asked
        ), f"{name}: the endpoint was not shown the frames"
        record = json.loads(next((out / "subtasks").rglob("episode_000004.json")).read_text())
        assert [s["target"] for s in record["subtasks"]] == [SEEN_TARGET]


def test_an_instruction_that_names_its_target_goes_to_the_text_llm(chat_server, tmp_path):
    """auto with an instruction that names its targets: no frames are needed, the text LLM answers."""
    from sam3d.annotate.subtasks.config import SubtasksConfig, build_decomposer

    dec = build_decomposer(SubtasksConfig(backend="openai", url=chat_server.url, model="m", retries=0))
    chat_server.default = (
        "good",
        {"subtasks": [{"text": "pick up the cube", "target": "cube", "destination": "box"}]},
    )
    d = dec.decompose("pick up the cube and place it in the box", episode=object())
    assert [s.target for s in d.subtasks] == ["cube"]
    assert isinstance(chat_server.seen[-1].body["messages"][-1]["content"], str)  # text only, no image


def test_auto_shows_the_frames_when_the_instruction_names_no_target(chat_server, tmp_path):
    """The default tier's version of the test above: `--llm openai` with vision auto, an instruction that
    names no target and an episode with frames: the request carries the contact sheets, and the target the
    server reads off them is accepted."""
    from vlm_helpers import framed_episode

    from sam3d.annotate.subtasks.config import SubtasksConfig, build_decomposer

    dec = build_decomposer(SubtasksConfig(backend="openai", url=chat_server.url, model="m", retries=0))
    chat_server.default = ("answer_from", _answer_from_images)
    d = dec.decompose("pick and place", episode=framed_episode())
    parts = chat_server.seen[-1].body["messages"][-1]["content"]
    assert [p["type"] for p in parts].count("image_url") == 2  # one sheet per camera
    assert [s.target for s in d.subtasks] == [SEEN_TARGET]
