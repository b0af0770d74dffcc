"""`sam3d subtasks`: the public interface (output format, options, exit codes)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from sam3d.cli import app

ROOT = Path(__file__).resolve().parents[3]
runner = CliRunner()


def test_json_output_is_exactly_the_documented_shape():
    r = runner.invoke(app, ["subtasks", "turn on the stove and put the moka pot on it", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == {
        "subtasks": [
            {"text": "turn on the stove", "target": "stove", "destination": None, "kind": "contact"},
            {
                "text": "put the moka pot on the stove",
                "target": "moka pot",
                "destination": "stove",
                "kind": "grasp",
            },
        ]
    }


def test_console_script_prints_only_json_and_imports_no_model_code():
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    sam3d = Path(sys.executable).with_name("sam3d")
    out = subprocess.run(
        [str(sam3d), "subtasks", "put both moka pots on the stove", "--backend", "rules", "--json"],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert [s["target"] for s in json.loads(out.stdout)["subtasks"]] == ["moka pot", "moka pot"]
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, sam3d.annotate.subtasks.cli; "
            "print(sorted(m for m in ('torch', 'transformers', 'lerobot', 'httpx') if m in sys.modules))",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert probe.stdout.strip() == "[]"


def test_table_output_and_help():
    r = runner.invoke(app, ["subtasks", "put the cup in the sink"])
    assert r.exit_code == 0 and "cup" in r.stdout and "sink" in r.stdout and "backend: rules" in r.stdout
    r = runner.invoke(app, ["subtasks", "--help"], env={"COLUMNS": "250", "TERMINAL_WIDTH": "250"})
    assert r.exit_code == 0
    for opt in (
        "--backend",
        "--json",
        "--url",
        "--model",
        "--api-key-env",
        "--timeout",
        "--retries",
        "--attempts",
        "--model-path",
        "--fallback",
        "--cache-dir",
        "--dataset",
        "--write-lerobot-language",
        "--gripper",
    ):
        assert opt in r.stdout


def test_openai_backend_through_the_cli(chat_server, tmp_path, monkeypatch):
    monkeypatch.setenv("MY_LLM_KEY", "sk-cli-secret")
    args = [
        "subtasks",
        "turn on the stove and put the moka pot on it",
        "--backend",
        "openai",
        "--url",
        chat_server.url,
        "--model",
        "served-model",
        "--api-key-env",
        "MY_LLM_KEY",
        "--cache-dir",
        str(tmp_path / "c"),
        "--json",
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["subtasks"][1]["destination"] == "stove"
    assert chat_server.seen[0].headers["Authorization"] == "Bearer sk-cli-secret"
    assert runner.invoke(app, args).exit_code == 0
    assert len(chat_server.seen) == 1  # the second run came from the cache


def test_invalid_llm_output_exit_codes(chat_server):
    chat_server.default = ("invalid_json",)
    base = [
        "subtasks",
        "put the cup in the sink",
        "--backend",
        "openai",
        "--url",
        chat_server.url,
        "--model",
        "m",
        "--no-cache",
        "--attempts",
        "2",
        "--json",
    ]
    r = runner.invoke(app, base)
    assert r.exit_code == 1 and "after 2 attempt(s)" in r.stderr and "sk-" not in r.stderr
    r = runner.invoke(app, [*base, "--fallback"])
    assert r.exit_code == 0 and json.loads(r.stdout)["subtasks"][0]["target"] == "cup"


@pytest.mark.parametrize(
    "args, message",
    [
        (["subtasks", "put it there"], "nothing before it to refer to"),
        (["subtasks", "x", "--backend", "openai"], "needs --model"),
        (["subtasks", "x", "--backend", "local"], "needs --model-path"),
        (["subtasks", "x", "--backend", "local", "--model-path", "/nonexistent"], "is not a directory"),
        (["subtasks"], "give either an INSTRUCTION or --dataset"),
        (["subtasks", "x", "--write-lerobot-language"], "need --dataset"),
        (["subtasks", "--dataset", "/nonexistent"], "not a LeRobot v3 dataset"),
        (["subtasks", "x", "--backend", "openai", "--model", "m", "--prompt", "nope"], "unknown prompt"),
    ],
)
def test_bad_input_is_a_clear_error_with_exit_2(args, message):
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and message in r.stderr and "Traceback" not in r.output


def test_dataset_mode_writes_store_records_and_language(lerobot_dataset_root, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.schemas.records import EpisodeSubtasks

    ds_root = tmp_path / "ds"
    shutil.copytree(lerobot_dataset_root, ds_root)
    out = tmp_path / "features"
    r = runner.invoke(
        app, ["subtasks", "--dataset", str(ds_root), "--out", str(out), "--write-lerobot-language", "--json"]
    )
    assert r.exit_code == 0, r.output
    episodes = json.loads(r.stdout)["episodes"]
    assert len(episodes) == 4
    for e in episodes:
        stored = EpisodeSubtasks.model_validate_json(
            (out / f"subtasks/chunk-000/episode_{e['episode_index']:06d}.json").read_text()
        )
        assert stored.model_dump() == e
    assert json.loads((out / "subtasks" / "config.json").read_text())["step"] == "subtasks"
    ds = LeRobotDataset("sam3d/synthetic", root=ds_root, video_backend="pyav")
    assert ds[0]["language_persistent"][0]["content"] == episodes[0]["subtasks"][0]["text"]
