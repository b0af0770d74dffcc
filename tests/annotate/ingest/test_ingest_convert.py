"""Bag / MCAP -> LeRobot v3 with lerobot's own writer (frames encoded by `encode.FrameEncoder`): the round trip,
atomic output, and the CLI."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fixtures.bags import BAG_MAPPING, jpeg_roundtrip, psnr, write_ros1_bag
from sam3d.annotate.ingest import open_source
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.convert import REPORT_NAME, ConvertConfig, run
from sam3d.cli import app

ROOT = Path(__file__).resolve().parents[3]
runner = CliRunner(env={"COLUMNS": "240"})  # wide enough that rich does not fold topic names


@pytest.fixture(scope="module")
def converted(tmp_path_factory, ros2_mcap_bag):
    tmp = tmp_path_factory.mktemp("convert")
    (tmp / "m.toml").write_text(BAG_MAPPING)
    report = run(ConvertConfig(src=str(ros2_mcap_bag.path), out=tmp / "dataset", mapping=tmp / "m.toml"))
    return tmp, report


def test_bag_to_lerobot_round_trip(converted, ros2_mcap_bag, bag_episodes):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp, report = converted
    out = tmp / "dataset"
    synced = [e.length for e in open_source(ros2_mcap_bag.path, tmp / "m.toml").episodes()]
    ds = LeRobotDataset("local/dataset", root=out, video_backend="pyav")  # offline, from the folder alone
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == sum(synced) == report.frames == 40
    assert ds.meta.fps == 10 and ds.meta.total_tasks == 2
    assert ds.meta.video_keys == [
        "observation.images.front",
        "observation.images.wrist",
        "observation.images.side",
    ]
    assert ds.meta.features["observation.state"]["names"] == ["x", "y", "z", "gripper"]
    assert {"observation.state", "action", "observation.images.front"} <= set(ds.meta.stats)
    np.testing.assert_allclose(
        ds.meta.stats["observation.state"]["max"],
        np.max(np.concatenate([e.state for e in bag_episodes]), axis=0),
        rtol=1e-6,
    )
    for i in (0, 13, 27, 39):  # lerobot's own __getitem__ on a few frames
        item = ds[i]
        ep, t = int(item["episode_index"]), int(item["frame_index"])
        syn = bag_episodes[ep]
        assert item["task"] == syn.instruction
        np.testing.assert_array_equal(item["observation.state"].numpy(), syn.state[t])  # exact
        np.testing.assert_array_equal(item["action"].numpy(), syn.action[t])
        img = (item["observation.images.front"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        assert psnr(img, syn.frames["observation.images.front"][t]) >= 35.0
    worst = math.inf
    for ep, syn in zip(open_source(out).episodes(), bag_episodes, strict=True):  # every frame, streamed
        assert ep.instruction == syn.instruction
        np.testing.assert_array_equal(ep.state, syn.state)
        np.testing.assert_array_equal(ep.action, syn.action)
        for key in ds.meta.video_keys:
            for img, src in zip(ep.frames(key), syn.frames[key], strict=True):
                worst = min(worst, psnr(img, jpeg_roundtrip(src) if key.endswith("side") else src))
    assert worst >= 35.0, f"worst frame PSNR {worst:.1f} dB"

    doc = json.loads((out / "meta" / REPORT_NAME).read_text())
    assert [e["length"] for e in doc["episodes"]] == synced and doc["skipped"] == []
    assert doc["mapping"]["episodes"]["split"] == "marker" and doc["config"]["vcodec"] == "h264"
    assert [e["dropped_ticks"] for e in doc["episodes"]] == [0, 0]


def test_existing_output_is_refused_and_overwrite_replaces_it(converted, ros2_mcap_bag):
    tmp, _ = converted
    with pytest.raises(IngestError, match="output exists"):
        run(ConvertConfig(src=str(ros2_mcap_bag.path), out=tmp / "dataset", mapping=tmp / "m.toml"))
    first = (tmp / "dataset" / "meta" / "info.json").stat().st_mtime_ns
    run(
        ConvertConfig(
            src=str(ros2_mcap_bag.path),
            out=tmp / "dataset",
            mapping=tmp / "m.toml",
            overwrite=True,
            max_episodes=1,
        )
    )
    info = json.loads((tmp / "dataset" / "meta" / "info.json").read_text())
    assert (
        info["total_episodes"] == 1 and (tmp / "dataset" / "meta" / "info.json").stat().st_mtime_ns != first
    )
    assert [p.name for p in tmp.iterdir() if p.name.startswith(".")] == []  # no partial or old folder left


@pytest.fixture(scope="module")
def nan_bag(tmp_path_factory, bag_episodes):
    def poison(e, t, topic, f):
        if e == 1 and t == 6 and topic == "/joint_states":
            f["position"] = np.array(f["position"], copy=True)
            f["position"][0] = np.nan
        return f

    return write_ros1_bag(tmp_path_factory.mktemp("nan") / "nan.bag", bag_episodes, edit=poison)


def test_cli_inspect_then_convert_and_bad_episode(tmp_path, nan_bag, bag_episodes):
    m = tmp_path / "proposed.toml"
    r = runner.invoke(app, ["ingest", "inspect", str(nan_bag.path), "--mapping-out", str(m)])
    assert r.exit_code == 0, r.output
    assert "/camera/front/image_raw" in r.stdout and "sensor_msgs/msg/Image" in r.stdout and m.exists()
    r = runner.invoke(app, ["ingest", "inspect", str(nan_bag.path), "--mapping-out", str(m)])
    assert r.exit_code == 2 and "--overwrite" in r.output

    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "convert", str(nan_bag.path), "--mapping", str(m), "--out", str(out)])
    assert r.exit_code == 2
    assert (
        "/joint_states" in r.output
        and "episode 1" in r.output
        and "message 6" in r.output
        and "NaN" in r.output
    )
    assert not out.exists() and list(tmp_path.glob(".ds.*")) == []  # nothing half-written

    r = runner.invoke(
        app,
        [
            "ingest",
            "convert",
            str(nan_bag.path),
            "--mapping",
            str(m),
            "--out",
            str(out),
            "--skip-bad-episodes",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "skipped episode 1" in r.output
    doc = json.loads((out / "meta" / REPORT_NAME).read_text())
    assert [e["source_episode"] for e in doc["episodes"]] == [0]
    assert doc["skipped"][0]["episode_index"] == 1 and "NaN" in doc["skipped"][0]["reason"]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["total_frames"] == bag_episodes[0].length


def test_cli_errors_exit_nonzero_with_a_message(tmp_path, ros1_bag):
    r = runner.invoke(app, ["ingest", "convert", str(ros1_bag.path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "needs a mapping file" in r.output and "sam3d ingest inspect" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[[cameras]]\ntopic = '/x'\nkey = 'front'\n")
    r = runner.invoke(
        app, ["ingest", "convert", str(ros1_bag.path), "--mapping", str(bad), "--out", str(tmp_path / "o")]
    )
    assert (
        r.exit_code == 2 and "observation.images.<name>" in r.output and "state: Field required" in r.output
    )
    r = runner.invoke(app, ["ingest", "inspect", str(tmp_path / "nothing.bag")])
    assert r.exit_code == 2 and "no such file" in r.output


def test_inspect_lists_counts_rates_and_span(ros2_sqlite_bag):
    r = runner.invoke(app, ["ingest", "inspect", str(ros2_sqlite_bag.path)])
    assert r.exit_code == 0, r.output
    for needle in (
        "/joint_states",
        "sensor_msgs/msg/JointState",
        "40",
        "10.00",
        "rgb8 128x96",
        "jpeg 80x64",
        "[[cameras]]",
        'split = "gap"',
        "fps = 10",
    ):
        assert needle in r.stdout, needle


def test_ingest_cli_imports_fast():
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, sam3d.annotate.ingest.cli; "
            "print(sorted(m for m in ('torch', 'lerobot', 'rosbags', 'mcap', 'cv2') if m in sys.modules))",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert probe.stdout.strip() == "[]"
    for cmd in (["ingest", "--help"], ["ingest", "inspect", "--help"], ["ingest", "convert", "--help"]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 0 and "--help" in r.output
    r = runner.invoke(app, ["ingest", "convert", "--help"])
    for opt in ("--mapping", "--out", "--skip-bad-episodes", "--overwrite", "--vcodec", "--pix-fmt", "--crf"):
        assert opt in r.output
