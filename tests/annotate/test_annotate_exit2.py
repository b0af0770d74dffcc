"""`sam3d annotate` and `sam3d subtasks` stopping on bad input (exit 2) leave no --out folder behind, or
the folder they found, as they found it (issue 15's papercut; issue 13's vague instruction)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from typer.testing import CliRunner

from sam3d.cli import app

MISSING_TOPIC = (
    '[[cameras]]\ntopic = "/camera/nope/image_raw"\nkey = "observation.images.front"\n'
    '[state]\ntopic = "/joint_states"\n[action]\ntopic = "/action"\n[instruction]\ntopic = "/instruction"\n'
)


def _sam3d(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args), catch_exceptions=False)
    return res.exit_code, res.output


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    from fixtures.bags import write_ros1_bag
    from sam3d.demo.sample import make_episode

    path = tmp_path_factory.mktemp("bag") / "run.bag"
    cams = {"observation.images.front": (32, 32)}
    write_ros1_bag(
        path, [make_episode(seed=0, n_frames=4, cameras=cams)], encodings={"observation.images.front": "rgb8"}
    )
    return path


@pytest.fixture(scope="module")
def vague_dataset(tmp_path_factory) -> Path:
    """Two 6-frame episodes whose task is the SO-101 sample's: 'pick and place'."""
    from sam3d.demo.sample import make_episode, write_lerobot_dataset

    cams = {"observation.images.front": (32, 32)}
    eps = [
        dataclasses.replace(make_episode(seed=i, n_frames=6, cameras=cams), instruction="pick and place")
        for i in range(2)
    ]
    root = tmp_path_factory.mktemp("vague") / "ds"
    write_lerobot_dataset(root, eps)
    return root


def test_missing_topic_leaves_no_out_folder(tmp_path, bag):
    mapping = tmp_path / "m.toml"
    mapping.write_text(MISSING_TOPIC)
    out = tmp_path / "store"
    code, output = _sam3d(
        "annotate",
        str(bag),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--mapping",
        str(mapping),
        "--no-progress",
    )
    assert code == 2 and "/camera/nope/image_raw" in output, output
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_missing_topic_leaves_a_found_folder_as_found(tmp_path, bag):
    mapping = tmp_path / "m.toml"
    mapping.write_text(MISSING_TOPIC)
    out = tmp_path / "store"
    out.mkdir()
    code, output = _sam3d(
        "annotate",
        str(bag),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--mapping",
        str(mapping),
        "--no-progress",
    )
    assert code == 2, output
    assert out.is_dir() and list(out.iterdir()) == []


def test_vague_instruction_is_exit_2_naming_episode_and_ways_out(tmp_path, vague_dataset):
    out = tmp_path / "store"
    code, output = _sam3d(
        "annotate", str(vague_dataset), "--out", str(out), "--preset", "tiny", "--no-progress"
    )
    assert code == 2, output
    text = " ".join(output.split())
    for name in ("episode 0", "'pick and place'", "--instruction", "--task-map", "--llm"):
        assert name in text, f"{name!r} not in {text}"
    assert "Traceback" not in output and not out.exists()


def test_subtasks_dataset_exit_2_writes_no_out(tmp_path, vague_dataset):
    out = tmp_path / "subtasks_out"
    code, output = _sam3d("subtasks", "--dataset", str(vague_dataset), "--out", str(out))
    assert code == 2 and "--task-map" in " ".join(output.split()), output
    assert not out.exists()
    bad_map = tmp_path / "map.toml"
    bad_map.write_text('[tasks]\n"pick and place" = 3\n')
    code, output = _sam3d(
        "subtasks", "--dataset", str(vague_dataset), "--out", str(out), "--task-map", str(bad_map)
    )
    assert code == 2 and str(bad_map) in output and 'tasks."pick and place"' in output, output
    assert not out.exists()


def test_subtasks_dataset_with_overrides(tmp_path, vague_dataset):
    import json

    code, output = _sam3d(
        "subtasks",
        "--dataset",
        str(vague_dataset),
        "--instruction",
        "pick up the cube and place it in the box",
        "--json",
    )
    assert code == 0, output
    eps = json.loads(output)["episodes"]
    assert [e["source_instruction"] for e in eps] == ["pick and place"] * 2
    assert all([(s["target"], s["destination"]) for s in e["subtasks"]] == [("cube", "box")] for e in eps)
    task_map = tmp_path / "map.toml"
    task_map.write_text(
        '[tasks."pick and place"]\nsubtasks = [{ text = "pick up the cube", target = "cube" },\n'
        '  { text = "put the cube in the box", target = "cube", destination = "box" }]\n'
    )
    code, output = _sam3d("subtasks", "--dataset", str(vague_dataset), "--task-map", str(task_map), "--json")
    assert code == 0, output
    eps = json.loads(output)["episodes"]
    assert all(e["backend"] == "task-map" and len(e["subtasks"]) == 2 for e in eps)
    assert eps[0]["subtasks"][1]["destination"] == "box"
