"""LeRobot datasets as people have them (`fixtures.layouts`: written by lerobot's own writer with real
datasets' feature specs), each through `sam3d ingest inspect`, a tiny one-episode `sam3d annotate` and
`sam3d verify`: openpi's LIBERO layout (`image`, `wrist_image`, `state`, `actions`), pusht's
`observation.image` as `image` dtype, a 26-D dexterous-hand state with nested names; a partial v3.0 copy;
a partial v2.1 copy through `sam3d ingest convert`. No output carries a Python traceback."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from fixtures.layouts import drop_episode_videos, write_layout, write_v21
from sam3d.cli import app

INSTRUCTION = "pick up the red block and place it on the plate"


def sam3d(*args) -> tuple[int, str]:
    res = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    assert "Traceback" not in res.output, res.output
    return res.exit_code, " ".join(res.output.split())


def annotate_one(root, out, episode: int = 0) -> tuple[int, str]:
    return sam3d(
        "annotate", root, "--out", out, "--preset", "tiny", "--episodes", episode, "--instruction", INSTRUCTION,
        "--no-progress",
    )  # fmt: skip


@pytest.mark.parametrize(
    ("layout", "cameras", "state", "action"),
    [
        ("libero_openpi", ["image", "wrist_image"], "state", "actions"),
        ("pusht", ["observation.image"], "observation.state", "action"),
        ("dexhand", ["observation.images.cam_left_high"], "observation.state", "action"),
    ],
)
def test_layout_inspects_annotates_verifies_and_trains(tmp_path, layout, cameras, state, action):
    root = write_layout(tmp_path / layout, layout, n_episodes=2, n_frames=4)
    code, output = sam3d("ingest", "inspect", root)
    assert code == 0, output
    assert f"cameras: {', '.join(cameras)} (" in output and f"state: {state} [" in output
    assert f"action: {action} [" in output and "episodes present: 0, 1" in output
    if layout == "libero_openpi":  # the options override the choice
        code, output = sam3d(
            "ingest", "inspect", root, "--camera-keys", "wrist_image", "--action-key", "actions"
        )
        assert code == 0 and "cameras: wrist_image (--camera-keys" in output, output
        code, output = sam3d("ingest", "inspect", root, "--state-key", "image")
        assert code == 2 and "--state-key image: not a float vector" in output, output

    store = tmp_path / "store"
    code, output = annotate_one(root, store)
    assert code == 0, output
    assert sam3d("verify", store)[0] == 0
    m = json.loads((store / "manifest.json").read_text())
    assert m["cameras"] == cameras
    assert (m["source"].get("state_key", "observation.state"), m["source"].get("action_key", "action")) == (
        state,
        action,
    )

    run = tmp_path / "run"
    code, output = sam3d(
        "train", "--cache", store, "--out", run, "--steps", 1, "--batch-size", 2, "--allow-incomplete"
    )
    if layout == "dexhand":  # 26 values: more than the tiny preset's pi0 takes; refused by name
        assert code == 2 and "state has 26 values" in output and "max_state_dim" in output, output
        return
    assert code == 0, output
    resolved = json.loads((run / "train_config.json").read_text())["store"]
    # pi0's image inputs in the dataset's order, as lerobot's make_policy orders config.image_features.
    assert resolved["cameras"] == cameras
    assert resolved["camera_order"] == [
        c if c.startswith("observation.") else f"observation.images.{c}" for c in cameras
    ]
    if layout == "libero_openpi":  # lerobot-train's path says what it cannot rename, not silently wrong
        code, output = sam3d("train", "--cache", store, "--out", tmp_path / "lr", "--print-lerobot-command")
        assert code == 0 and "lerobot-train" in output, output
        assert "keys are not lerobot's own names (image -> observation.images.image," in output, output


def test_partial_v3_copy(tmp_path):
    """An interrupted download: the present episode annotates and verifies, an absent one is exit 2 naming
    its file, inspect lists both, the manifest and verify record the absent ones."""
    root = write_layout(tmp_path / "ds", "libero_openpi", n_episodes=10, n_frames=2, file_per_episode=True)
    gone = drop_episode_videos(root, keep=3)
    code, output = sam3d("ingest", "inspect", root)
    assert code == 0, output
    assert "episodes present: 0, 1, 2" in output and "episodes absent (files missing): 3, 4, 5" in output

    store = tmp_path / "store"
    code, output = annotate_one(root, store, 0)
    assert code == 0, output
    code, output = sam3d("verify", store)
    assert code == 0 and "7 source episode(s) were absent" in output, output
    assert json.loads((store / "manifest.json").read_text())["source"]["absent_episodes"] == list(
        range(3, 10)
    )
    summary = json.loads((store / "annotate_summary.json").read_text())
    assert summary["absent_episodes"] == list(range(3, 10))

    # Training owes only the present episodes: the absent ones are neither trained on nor missing.
    code, output = sam3d(
        "train", "--cache", store, "--out", tmp_path / "run", "--steps", 1, "--batch-size", 2
    )
    assert code == 2 and "2 of the dataset's 3 episodes have no targets (episodes 1, 2)" in output, output
    code, output = sam3d(
        "train",
        "--cache",
        store,
        "--out",
        tmp_path / "run",
        "--steps",
        1,
        "--batch-size",
        2,
        "--allow-incomplete",
    )
    assert code == 0, output
    resolved = json.loads((tmp_path / "run" / "train_config.json").read_text())["store"]
    assert (resolved["episodes"], resolved["episodes_left_out"]) == ([0], [1, 2])
    assert resolved["episodes_absent"] == list(range(3, 10))

    missing = tmp_path / "missing"
    code, output = annotate_one(root, missing, 5)
    assert code == 2 and "episode 5 is absent" in output, output
    assert str(root / "videos" / "image" / "chunk-000" / "file-005.mp4") in output
    assert root / "videos" / "image" / "chunk-000" / "file-005.mp4" in gone
    assert not missing.exists()


def test_partial_v21_copy_reaches_a_verified_store(tmp_path):
    v3 = write_layout(tmp_path / "v3", "dexhand", n_episodes=3, n_frames=3)
    v21 = write_v21(v3, tmp_path / "v21")
    (v21 / "videos/chunk-000/observation.images.cam_left_high/episode_000001.mp4").unlink()

    code, output = annotate_one(v21, tmp_path / "refused")
    assert code == 2 and f"sam3d ingest convert {v21} --out DIR" in output, output

    v30 = tmp_path / "v30"
    code, output = sam3d("ingest", "convert", v21, "--out", v30)
    assert code == 0 and "1 episode(s) absent from the v2.1 copy: 1" in output, output
    report = json.loads((v30 / "meta" / "sam3d_ingest.json").read_text())
    assert [e["source_episode"] for e in report["episodes"]] == [0, 2]
    code, output = sam3d("ingest", "inspect", v30)
    assert code == 0 and "2 episodes" in output and "state: observation.state [26]" in output, output
    store = tmp_path / "store"
    code, output = annotate_one(v30, store, 1)
    assert code == 0, output
    assert sam3d("verify", store)[0] == 0


def test_broken_local_folders_name_the_file(tmp_path, small_dataset):
    """Local means local: a v3.0 info.json without the v3 metadata names the missing file (no network
    error); a meta/info.json that is not LeRobot's says so."""
    root = tmp_path / "relabelled"
    shutil.copytree(small_dataset, root)
    (root / "meta" / "tasks.parquet").unlink()
    code, output = sam3d("ingest", "inspect", root)
    assert code == 2 and "meta/tasks.parquet is missing" in output and "Error" not in output, output

    other = tmp_path / "other"
    (other / "meta").mkdir(parents=True)
    (other / "meta" / "info.json").write_text('{"name": "not lerobot"}')
    code, output = sam3d("annotate", other, "--out", tmp_path / "o", "--preset", "tiny")
    assert code == 2 and "not a LeRobot dataset" in output, output
