"""LeRobot v3 through lerobot's own LeRobotDataset: the fixture, the real AV1 sample, and bad datasets."""

import json
import shutil

import numpy as np
import pytest

from sam3d.annotate.ingest import Source, open_source
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.lerobot import LeRobotSource, _language_spans


def _lerobot_frame(ds, index, key):
    return (ds[index][key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def test_fixture_episodes(lerobot_dataset_root, synthetic_episodes):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    source = open_source(lerobot_dataset_root)
    assert (
        isinstance(source, LeRobotSource)
        and isinstance(source, Source)
        and source.camera_keys == tuple(synthetic_episodes[0].frames)
    )
    eps = list(source.episodes())
    assert [e.episode_index for e in eps] == [0, 1, 2, 3]
    ds = LeRobotDataset("sam3d/synthetic", root=lerobot_dataset_root, video_backend="pyav")
    for ep, syn in zip(eps, synthetic_episodes, strict=True):
        assert ep.instruction == syn.instruction and ep.fps == syn.fps and ep.length == syn.length
        np.testing.assert_array_equal(ep.state, syn.state)
        np.testing.assert_array_equal(ep.action, syn.action)
        np.testing.assert_allclose(ep.timestamps, np.arange(syn.length) / syn.fps, atol=1e-6)
        assert ep.state_names == ("x", "y", "z", "gripper") and ep.spans == ()
    ep = eps[2]
    frames = list(ep.frames("observation.images.front"))
    assert len(frames) == ep.length and frames[0].shape == (96, 128, 3) and frames[0].dtype == np.uint8
    base = ep.info["dataset_from_index"]
    for t in (0, 17, 29):  # the same pixels lerobot's own __getitem__ decodes
        np.testing.assert_array_equal(frames[t], _lerobot_frame(ds, base + t, "observation.images.front"))
    assert (
        np.abs(frames[5].astype(int) - synthetic_episodes[2].frames["observation.images.front"][5]).mean() < 8
    )


def test_real_so101_sample_every_frame(shared_samples):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = shared_samples / "lerobot" / "so101_wrist_v30"
    source = open_source(root)
    lengths, decoded = [], 0
    for ep in source.episodes():
        lengths.append(ep.length)
        assert ep.instruction == "pick and place" and ep.fps == 30 and ep.state.shape == (ep.length, 6)
        for frame in ep.frames("observation.images.wrist"):
            assert frame.shape == (360, 640, 3)
            decoded += 1
        if ep.episode_index == 3:
            picked = list(ep.frames("observation.images.wrist", [10, 200]))
            start = ep.info["dataset_from_index"]
            state3 = ep.state
    assert lengths == [383, 386, 379, 382, 90, 162] and decoded == sum(lengths) == 1782
    ds = LeRobotDataset("nimiCurtis/so101", root=root, video_backend="pyav")
    for got, t in zip(picked, [10, 200], strict=True):
        np.testing.assert_array_equal(got, _lerobot_frame(ds, start + t, "observation.images.wrist"))
        np.testing.assert_array_equal(state3[t], ds[start + t]["observation.state"].numpy())


def test_v2_dataset_names_the_convert_command(tmp_path, lerobot_dataset_root):
    root = tmp_path / "old"
    shutil.copytree(lerobot_dataset_root / "meta", root / "meta")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(IngestError) as err:
        open_source(root)
    assert f"sam3d ingest convert {root} --out DIR" in str(err.value) and "v2.1" in str(err.value)
    assert err.value.file == str(root)


def test_hub_id_offline_says_how_to_use_a_local_copy(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(IngestError) as err:
        open_source("sam3d-tests/not-a-cached-dataset")
    msg = str(err.value)
    assert "sam3d-tests/not-a-cached-dataset" in msg and "local folder" in msg and "hf download" in msg


def test_missing_video_file(tmp_path, lerobot_dataset_root):
    root = tmp_path / "partial"
    shutil.copytree(lerobot_dataset_root, root)
    video = next((root / "videos" / "observation.images.wrist").rglob("*.mp4"))
    video.unlink()
    # Every episode is in that one video file: none is present, and the error names the file.
    with pytest.raises(IngestError, match="no episode of the local copy is complete") as err:
        open_source(root)
    assert str(video) in str(err.value)
    with pytest.raises(IngestError, match="episode 1 is absent from this local copy") as err:
        LeRobotSource(root, episodes=[1])
    assert err.value.episode == 1 and str(video) in str(err.value)


def test_subtask_spans_from_lerobot_language_columns(tmp_path, lerobot_dataset_root, synthetic_episodes):
    from sam3d.annotate.subtasks.lerobot_language import write_lerobot_language
    from sam3d.schemas.records import EpisodeSubtasks, Subtask

    root = tmp_path / "annotated"
    shutil.copytree(lerobot_dataset_root, root)
    record = EpisodeSubtasks(
        episode_index=1,
        instruction=synthetic_episodes[1].instruction,
        length=30,
        backend="rules",
        assignment="proportional",
        subtasks=[
            Subtask(text="pick up the green block", target="green block", start_frame=0, end_frame=11),
            Subtask(
                text="place it on the plate",
                target="green block",
                destination="yellow plate",
                start_frame=12,
                end_frame=29,
            ),
        ],
    )
    write_lerobot_language(root, [record])
    eps = {e.episode_index: e for e in open_source(root).episodes()}
    spans = [(s.start, s.end, s.text, s.kind) for s in eps[1].spans]
    assert spans == [
        (0, 11, "pick up the green block", "subtask"),
        (12, 29, "place it on the plate", "subtask"),
    ]
    assert eps[0].spans == ()


def test_language_span_rule():
    ts = np.arange(10) / 10
    rows = [
        {"style": "subtask", "timestamp": 0.5, "content": "b"},
        {"style": "plan", "timestamp": 0.0},
        {"style": "subtask", "timestamp": 0.0, "content": "a"},
    ]
    assert [(s.start, s.end, s.text) for s in _language_spans(rows, ts)] == [(0, 4, "a"), (5, 9, "b")]


def test_image_feature_dataset(tmp_path, synthetic_episodes):
    from sam3d.demo.sample import make_episode, write_lerobot_dataset

    eps = [make_episode(seed=7, n_frames=6)]
    write_lerobot_dataset(tmp_path / "images", eps, use_videos=False)
    ep = next(open_source(tmp_path / "images").episodes())
    frames = list(ep.frames("observation.images.wrist", [0, 5]))
    np.testing.assert_array_equal(frames[1], eps[0].frames["observation.images.wrist"][5])  # PNG: lossless
