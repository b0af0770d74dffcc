"""Bags and MCAP through the mapping: every storage form, both split modes, exact values back."""

import pickle
import shutil

import numpy as np
import pytest

from fixtures.bags import BASE_TIME_NS, jpeg_roundtrip, write_ros1_bag, write_ros2_bag
from sam3d.annotate.ingest import Source, open_source
from sam3d.annotate.ingest.mapping import mapping_from_dict
from sam3d.annotate.ingest.ros import RosSource

FRONT, WRIST, SIDE = "observation.images.front", "observation.images.wrist", "observation.images.side"


def ros_mapping(split="gap", **sync):
    return mapping_from_dict(
        {
            "cameras": [
                {"topic": "/camera/front/image_raw", "key": FRONT},
                {"topic": "/camera/wrist/image_raw", "key": WRIST},
                {"topic": "/camera/side/image_raw/compressed", "key": SIDE},
            ],
            "state": {"topic": "/joint_states"},
            "action": {"topic": "/action"},
            "instruction": {"topic": "/instruction"},
            "episodes": {"split": split, **({"marker_topic": "/instruction"} if split == "marker" else {})},
            "sync": sync,
        }
    )


def check_episodes(source, synthetic, jpeg=(SIDE,), check_frames=True):
    assert isinstance(source, Source)
    eps = list(source.episodes())  # the source is done: each episode still reads its frames on its own
    assert [e.episode_index for e in eps] == list(range(len(synthetic)))
    for ep, syn in zip(eps, synthetic, strict=True):
        assert ep.instruction == syn.instruction and ep.fps == syn.fps and ep.length == syn.length
        assert ep.camera_keys == (FRONT, WRIST, SIDE)
        np.testing.assert_array_equal(ep.state, syn.state)  # exact: values are taken, never interpolated
        np.testing.assert_array_equal(ep.action, syn.action)
        np.testing.assert_allclose(ep.timestamps, np.arange(syn.length) / syn.fps)
        assert ep.state_names == ("x", "y", "z", "gripper") and ep.info["dropped_ticks"] == 0
        if not check_frames:
            continue
        for key in ep.camera_keys:
            frames = list(ep.frames(key))
            assert len(frames) == syn.length and frames[0].dtype == np.uint8
            want = [jpeg_roundtrip(f) if key in jpeg else f for f in syn.frames[key]]
            for got, exp in zip(frames, want, strict=True):
                np.testing.assert_array_equal(got, exp)
    return eps


@pytest.mark.parametrize("split", ["gap", "marker"])
def test_ros2_folders_and_bare_storage(ros2_sqlite_bag, ros2_mcap_bag, bag_episodes, split):
    m = ros_mapping(split)
    check_episodes(RosSource(ros2_sqlite_bag.path, m), bag_episodes, check_frames=split == "gap")
    check_episodes(RosSource(ros2_sqlite_bag.path / "bag.db3", m), bag_episodes, check_frames=False)
    check_episodes(RosSource(ros2_mcap_bag.path, m), bag_episodes, check_frames=False)
    check_episodes(
        open_source(ros2_mcap_bag.path / "bag.mcap", m), bag_episodes, check_frames=split == "marker"
    )


def test_ros1_bag(ros1_bag, bag_episodes):
    eps = check_episodes(open_source(ros1_bag.path, ros_mapping("marker")), bag_episodes)
    assert eps[0].info["stamps"]["/camera/front/image_raw"] == "header"
    assert eps[0].info["stamps"]["/action"] == "log"  # Float32MultiArray has no header


def test_plain_foxglove_mcap(foxglove_mcap, bag_episodes):
    m = mapping_from_dict(
        {
            "cameras": [
                {"topic": "/camera/front/image_raw/compressed", "key": FRONT},
                {"topic": "/camera/wrist/image_raw", "key": WRIST},
                {"topic": "/camera/side/image_raw/compressed", "key": SIDE},
            ],
            "state": {"topic": "/joint_states", "field": "position"},
            "action": {"topic": "/action"},
            "instruction": {"topic": "/instruction"},
            "episodes": {"split": "gap", "gap_s": 0.5},
        }
    )
    check_episodes(open_source(foxglove_mcap.path, m), bag_episodes, jpeg=(FRONT,))  # side: PNG, lossless


def test_one_file_per_episode_folder(tmp_path, bag_episodes):
    folder = tmp_path / "recordings"
    folder.mkdir()
    write_ros1_bag(folder / "a.bag", bag_episodes[:1])
    write_ros2_bag(folder / "b", bag_episodes[1:], storage="mcap")  # kinds may differ between episodes
    eps = check_episodes(RosSource(folder, ros_mapping("file")), bag_episodes, check_frames=False)
    assert eps[0].origin.endswith("a.bag") and eps[1].origin.endswith("b")


def test_split_ros1_recording_over_two_files(tmp_path, bag_episodes):
    folder = tmp_path / "split"
    folder.mkdir()
    first = write_ros1_bag(folder / "run_0.bag", bag_episodes[:1])
    later = int(first.frame_stamps_ns[0][-1]) + 3 * 10**9
    write_ros1_bag(folder / "run_1.bag", bag_episodes[1:], start_ns=later)
    check_episodes(RosSource(folder, ros_mapping("gap")), bag_episodes, check_frames=False)


def test_zero_header_stamps_fall_back_to_log_time(tmp_path, bag_episodes):
    bag = write_ros2_bag(tmp_path / "zero", bag_episodes, storage="mcap", zero_stamps=True)
    eps = check_episodes(RosSource(bag.path, ros_mapping("gap")), bag_episodes, check_frames=False)
    assert set(eps[0].info["stamps"].values()) == {"log"}


def test_row_padding_and_more_encodings(tmp_path, bag_episodes):
    enc = {FRONT: "bgra8", WRIST: "mono8", SIDE: "png"}
    bag = write_ros1_bag(tmp_path / "padded.bag", bag_episodes[:1], encodings=enc, pad=5)
    m = mapping_from_dict(
        {
            "cameras": [
                {"topic": "/camera/front/image_raw", "key": FRONT},
                {"topic": "/camera/wrist/image_raw", "key": WRIST},
                {"topic": "/camera/side/image_raw/compressed", "key": SIDE},
            ],
            "state": {"topic": "/joint_states"},
            "action": {"topic": "/action"},
            "instruction": {"topic": "/instruction"},
        }
    )
    ep = next(RosSource(bag.path, m).episodes())
    syn = bag_episodes[0]
    np.testing.assert_array_equal(ep.frame(FRONT, 7), syn.frames[FRONT][7])
    np.testing.assert_array_equal(ep.frame(SIDE, 7), syn.frames[SIDE][7])
    grey = ep.frame(WRIST, 7)
    assert grey.shape == (96, 96, 3) and (grey[..., 0] == grey[..., 2]).all()


def test_frames_in_any_order_and_resampling(ros2_mcap_bag, bag_episodes):
    ep = next(RosSource(ros2_mcap_bag.path, ros_mapping("gap")).episodes())
    syn = bag_episodes[0].frames[FRONT]
    got = list(ep.frames(FRONT, [5, 2, 5, 19]))
    for g, i in zip(got, [5, 2, 5, 19], strict=True):
        np.testing.assert_array_equal(g, syn[i])
    with pytest.raises(IndexError):
        list(ep.frames(FRONT, [20]))
    with pytest.raises(KeyError):
        ep.frames("observation.images.top")
    # Twice the camera rate: every frame used twice, never an invented one in between.
    fast = next(RosSource(ros2_mcap_bag.path, ros_mapping("gap", fps=20, tolerance_s=0.06)).episodes())
    assert fast.fps == 20 and fast.length == 39
    np.testing.assert_array_equal(fast.state[::2], bag_episodes[0].state)
    np.testing.assert_array_equal(fast.state[1::2], bag_episodes[0].state[:-1])
    frames = list(fast.frames(FRONT, [2, 3]))
    np.testing.assert_array_equal(frames[0], frames[1])
    # `hold` takes the latest message at or before each tick: the state is stamped 2 ms after each frame,
    # so the first tick has no state yet and is dropped (and counted), not filled in.
    held = next(
        RosSource(ros2_mcap_bag.path, ros_mapping("gap", strategy="hold", tolerance_s=0.15)).episodes()
    )
    assert (
        held.length == 19
        and held.info["dropped_ticks"] == 1
        and held.info["dropped_by_topic"]["/joint_states"] == 1
    )
    np.testing.assert_array_equal(held.state, bag_episodes[0].state[:-1])


def test_instruction_fallback_text_and_carry_over(tmp_path, bag_episodes):
    silent = write_ros2_bag(
        tmp_path / "quiet",
        bag_episodes,
        storage="mcap",
        edit=lambda e, t, topic, f: None if topic == "/instruction" and e == 1 else f,
    )
    eps = list(RosSource(silent.path, ros_mapping("gap")).episodes())
    assert [e.instruction for e in eps] == [bag_episodes[0].instruction] * 2  # persists until a new one
    shutil.rmtree(silent.path)


def test_episode_arrays_are_small_and_frames_stream(ros2_mcap_bag):
    ep = next(RosSource(ros2_mcap_bag.path, ros_mapping("gap")).episodes())
    it = ep.frames(FRONT)
    first = next(it)
    assert first.shape == (96, 128, 3)
    assert ep.state.nbytes + ep.action.nbytes + ep.timestamps.nbytes < 2000  # images are not held
    assert BASE_TIME_NS <= ep.info["first_tick_ns"] < BASE_TIME_NS + 10**9


def test_frame_sets_read_every_camera_in_one_pass(ros1_bag, bag_episodes):
    ep = list(RosSource(ros1_bag.path, ros_mapping("gap")).episodes())[1]
    sets = list(ep.frame_sets())
    assert len(sets) == ep.length and set(sets[0]) == set(ep.camera_keys)
    for key in ep.camera_keys:
        for got, alone in zip((s[key] for s in sets), ep.frames(key), strict=True):
            np.testing.assert_array_equal(got, alone)
    picked = list(ep.frame_sets([3, 3, 11]))
    np.testing.assert_array_equal(picked[2][WRIST], bag_episodes[1].frames[WRIST][11])
    with pytest.raises(ValueError, match="ascending"):
        ep.frame_sets([4, 2])


def test_episodes_pickle_and_repeated_frames_share_no_memory(ros1_bag, bag_episodes):
    """An episode goes to a worker by pickle and reads its frames there (`ros_frames.WindowFrames`); a frame
    asked for twice comes back twice, equal but never the same array."""
    ep = pickle.loads(pickle.dumps(list(RosSource(ros1_bag.path, ros_mapping("gap")).episodes())[1]))
    a, b, c = ep.frames(WRIST, [4, 4, 9])
    np.testing.assert_array_equal(a, bag_episodes[1].frames[WRIST][4])
    np.testing.assert_array_equal(c, bag_episodes[1].frames[WRIST][9])
    np.testing.assert_array_equal(a, b)
    assert not np.shares_memory(a, b)
    first, again = ep.frame_sets([7, 7])
    for key in ep.camera_keys:
        np.testing.assert_array_equal(first[key], again[key])
        assert not np.shares_memory(first[key], again[key])


@pytest.mark.parametrize("compression", ["message", "file"])
def test_zstd_compressed_ros2_folder(tmp_path, bag_episodes, compression):
    bag = write_ros2_bag(tmp_path / "zstd", bag_episodes, storage="sqlite3", compression=compression)
    check_episodes(RosSource(bag.path, ros_mapping("gap")), bag_episodes, check_frames=False)
