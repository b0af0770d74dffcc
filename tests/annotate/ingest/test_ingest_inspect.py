"""`inspect`: counts, rates, span and details per topic, and a proposed mapping that converts as is."""

import numpy as np

from fixtures.bags import write_ros1_bag, write_ros2_bag
from sam3d.annotate.ingest.inspect import camera_key_for, inspect_path
from sam3d.annotate.ingest.mapping import load_mapping
from sam3d.annotate.ingest.ros import RosSource


def test_report_of_a_ros2_bag(ros2_mcap_bag):
    r = inspect_path(ros2_mcap_bag.path)
    by = {t.topic: t for t in r.topics}
    assert {t: by[t].count for t in by} == ros2_mcap_bag.message_counts
    assert r.message_count == ros2_mcap_bag.total_messages
    assert abs(by["/camera/front/image_raw"].rate_hz - 10.0) < 1e-6  # median: the 2 s pause does not count
    assert abs(r.duration_s - 6.01) < 1e-6 and by["/instruction"].first_s == 0.0
    assert by["/camera/front/image_raw"].detail == "rgb8 128x96; header stamps"
    assert by["/camera/side/image_raw/compressed"].detail.startswith("jpeg 80x64")


def test_proposal_for_plain_mcap_converts_as_is(foxglove_mcap, bag_episodes, tmp_path):
    r = inspect_path(foxglove_mcap.path)
    m = r.proposal
    assert [c.key for c in m.cameras] == [
        "observation.images.front",
        "observation.images.side",
        "observation.images.wrist",
    ]
    assert (m.state.topic, m.action.topic, m.instruction.topic) == (
        "/joint_states",
        "/action",
        "/instruction",
    )
    assert m.episodes.split == "gap" and m.sync.fps == 10
    path = tmp_path / "m.toml"
    path.write_text(r.mapping_text())
    eps = list(RosSource(foxglove_mcap.path, load_mapping(path)).episodes())
    assert [e.instruction for e in eps] == [e.instruction for e in bag_episodes]
    np.testing.assert_array_equal(eps[1].state, bag_episodes[1].state)


def test_zero_stamps_are_reported(tmp_path, bag_episodes):
    bag = write_ros1_bag(tmp_path / "z.bag", bag_episodes[:1], zero_stamps=True)
    by = {t.topic: t for t in inspect_path(bag.path).topics}
    assert "header stamp 0 (log time will be used)" in by["/camera/front/image_raw"].detail


def test_folder_of_mixed_recordings(tmp_path, bag_episodes):
    folder = tmp_path / "runs"
    folder.mkdir()
    write_ros1_bag(folder / "a.bag", bag_episodes[:1])
    write_ros2_bag(folder / "b", bag_episodes[1:], storage="mcap")
    r = inspect_path(folder)
    assert "2 recordings of different kinds" in r.notes[0] and r.proposal.episodes.split == "file"


def test_camera_keys_from_topics():
    taken = set()
    keys = []
    for topic in (
        "/camera/front/image_raw",
        "/robot/front/image_raw/compressed",
        "/gym/observations",
        "/cam0/color/image_raw",
    ):
        keys.append(camera_key_for(topic, taken))
        taken.add(keys[-1])
    assert keys == [
        "observation.images.front",
        "observation.images.robot_front",
        "observation.images.observations",
        "observation.images.cam0",
    ]
