"""CALVIN's raw format: each language window is an episode with its instruction."""

import shutil

import numpy as np
import pytest

from fixtures.calvin import calvin_rel_actions, calvin_robot_obs
from sam3d.annotate.ingest import Source, detect_format, open_source
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.calvin import CalvinSource


def test_windows_become_episodes(calvin_split):
    root, episodes, windows = calvin_split
    assert detect_format(root) == "calvin"
    source = open_source(root)
    assert isinstance(source, CalvinSource) and isinstance(source, Source)
    eps = list(source.episodes())
    assert len(eps) == len(windows) == 2
    for ep, syn, (first, last) in zip(eps, episodes, windows, strict=True):
        assert ep.instruction == syn.instruction and ep.length == last - first + 1 == syn.length
        assert ep.camera_keys == ("observation.images.rgb_static", "observation.images.rgb_gripper")
        np.testing.assert_array_equal(ep.state, calvin_robot_obs(syn.state))
        np.testing.assert_array_equal(ep.action, calvin_rel_actions(syn.action))
        assert ep.state.shape == (syn.length, 15) and ep.action.shape == (syn.length, 7)
        assert ep.fps == 30 and ep.info["frame_ids"] == [first, last]
        (span,) = ep.spans
        assert (span.start, span.end, span.text, span.kind) == (
            0,
            syn.length - 1,
            syn.instruction,
            "calvin_window",
        )
        assert span.label == syn.instruction.replace(" ", "_")
        static = list(ep.frames("observation.images.rgb_static"))
        assert len(static) == syn.length
        for got, want in zip(static, syn.frames["rgb_static"], strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(
            ep.frame("observation.images.rgb_gripper", 3), syn.frames["rgb_gripper"][3]
        )


def test_missing_frame_file(tmp_path, calvin_split):
    root, _, windows = calvin_split
    copy = tmp_path / "training"
    shutil.copytree(root, copy)
    first, _ = windows[1]
    (copy / f"episode_{first + 4:07d}.npz").unlink()
    with pytest.raises(IngestError) as err:
        list(CalvinSource(copy).episodes())
    assert (
        err.value.episode == 1 and err.value.index == 4 and f"episode_{first + 4:07d}.npz" in str(err.value)
    )
    skipping = CalvinSource(copy, skip_bad_episodes=True)
    assert [e.episode_index for e in skipping.episodes()] == [0]
    assert skipping.skipped[0].episode_index == 1 and "frame file missing" in skipping.skipped[0].reason


def test_nan_in_robot_obs(tmp_path, calvin_split):
    root, _, windows = calvin_split
    copy = tmp_path / "training"
    shutil.copytree(root, copy)
    path = copy / f"episode_{windows[0][0] + 2:07d}.npz"
    data = dict(np.load(path))
    data["robot_obs"][3] = np.nan
    np.savez_compressed(path, **data)
    with pytest.raises(IngestError) as err:
        next(CalvinSource(copy).episodes())
    assert (err.value.episode, err.value.index, err.value.topic) == (0, 2, "robot_obs")


def test_not_a_calvin_folder(tmp_path):
    with pytest.raises(IngestError, match="auto_lang_ann.npy"):
        CalvinSource(tmp_path)
