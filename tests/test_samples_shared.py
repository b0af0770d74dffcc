"""Every real file in `../shared/samples/` read with the real readers, counts as the samples README states,
so the real-world quirks (a ROS 2 folder that silently yields nothing, service-event schemas nobody can
parse) are pinned in the suite. Skipped, with the reason, in a clone that has no `../shared`."""

from pathlib import Path

import numpy as np
import pytest

from sam3d.annotate.ingest.messages import open_log

# Every file under the samples folder must be covered by a test here (see test_every_sample_file_is_covered).
COVERED = {
    "README.md",
    "ros1/rosbagjs_example-lz4.bag",
    "ros1/rosbagjs_example-bz2.bag",
    "ros2/talker_sqlite3/metadata.yaml",
    "ros2/talker_sqlite3/talker.db3",
    "ros2/talker_mcap/metadata.yaml",
    "ros2/talker_mcap/talker.mcap",
    "ros2/wbag_sqlite3_split5/metadata.yaml",
    *(f"ros2/wbag_sqlite3_split5/wbag_{i}.db3" for i in range(5)),
    "ros2/cdr_test_mcap/metadata.yaml",
    "ros2/cdr_test_mcap/cdr_test_0.mcap",
    "ros2/topics_and_service_events_mcap/metadata.yaml",
    "ros2/topics_and_service_events_mcap/bag_with_topics_and_service_events.mcap",
    "lerobot/so101_wrist_v30/meta/info.json",
    "lerobot/so101_wrist_v30/meta/stats.json",
    "lerobot/so101_wrist_v30/meta/tasks.parquet",
    "lerobot/so101_wrist_v30/meta/episodes/chunk-000/file-000.parquet",
    "lerobot/so101_wrist_v30/data/chunk-000/file-000.parquet",
    "lerobot/so101_wrist_v30/videos/observation.images.wrist/chunk-000/file-000.mp4",
}


def _anyreader_counts(paths, typestore=None):
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(p) for p in paths], default_typestore=typestore) as reader:
        per_topic = {}
        for conn in reader.connections:
            per_topic[conn.topic] = per_topic.get(conn.topic, 0) + conn.msgcount
        yielded = sum(1 for _ in reader.messages())
        return reader.message_count, yielded, per_topic, reader.duration


def test_every_sample_file_is_covered(shared_samples):
    present = {str(p.relative_to(shared_samples)) for p in shared_samples.rglob("*") if p.is_file()}
    assert present == COVERED, f"new or missing sample files: {sorted(present ^ COVERED)}"


@pytest.mark.parametrize("name", ["rosbagjs_example-lz4.bag", "rosbagjs_example-bz2.bag"])
def test_ros1_turtlesim_bags(shared_samples, name):
    total, yielded, per_topic, duration = _anyreader_counts([shared_samples / "ros1" / name])
    assert total == yielded == 8647
    assert len(per_topic) == 9
    assert per_topic["/tf"] == 2688 and per_topic["/turtle1/pose"] == 1344 and per_topic["/tf_static"] == 1
    assert abs(duration / 1e9 - 21.7) < 0.05
    with open_log([shared_samples / "ros1" / name]) as log:  # ours decodes every topic of it
        assert sum(1 for _ in log.messages(sorted(log.topics))) == 8647


@pytest.mark.parametrize("folder,storage", [("talker_sqlite3", "talker.db3"), ("talker_mcap", "talker.mcap")])
def test_talker_folder_yields_nothing_through_rosbags_but_all_through_ingest(shared_samples, folder, storage):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    total, yielded, per_topic, _ = _anyreader_counts([shared_samples / "ros2" / folder], ts)
    # The quirk: metadata.yaml counts 20 messages, but its QoS differs from the storage's, so rosbags'
    # folder reader matches no connection and yields none.
    assert (total, yielded) == (20, 0)
    assert per_topic == {"/topic": 10, "/rosout": 10, "/parameter_events": 0}
    total, yielded, per_topic, _ = _anyreader_counts([shared_samples / "ros2" / folder / storage], ts)
    assert (total, yielded) == (20, 20)
    with open_log([shared_samples / "ros2" / folder]) as log:
        msgs = list(log.messages(["/topic", "/rosout"]))
    assert len(msgs) == 20
    assert [m.data.data for m in msgs if m.topic == "/topic"] == [f"Hello, world! {i}" for i in range(10)]


def test_talker_mcap_storage_with_make_reader(shared_samples):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(shared_samples / "ros2" / "talker_mcap" / "talker.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        assert reader.get_summary().statistics.message_count == 20
        texts = [d.data for _, _, _, d in reader.iter_decoded_messages(topics=["/topic"])]
    assert len(texts) == 10 and texts[0] == "Hello, world! 0"


def test_split_bag_over_five_files(shared_samples):
    from rosbags.typesys import Stores, get_typestore

    folder = shared_samples / "ros2" / "wbag_sqlite3_split5"
    # An old sqlite3 bag without stored definitions: rosbags needs a default typestore.
    total, yielded, per_topic, _ = _anyreader_counts([folder], get_typestore(Stores.ROS2_HUMBLE))
    assert total == yielded == 6074
    assert sorted(per_topic) == ["AAA", "BBB", "CCC", "DDD", "EEE", "FFF", "GGG", "HHH"]
    with open_log([folder]) as log:
        assert len(log.files) == 1 and log.message_count == 6074
        times = [m.log_ns for m in log.messages(sorted(log.topics))]
    assert len(times) == 6074 and times == sorted(times)  # merged across the five files in time order


def test_custom_types_with_embedded_definitions(shared_samples):
    total, yielded, per_topic, _ = _anyreader_counts([shared_samples / "ros2" / "cdr_test_mcap"])
    assert total == yielded == 7
    assert per_topic == {"/array_topic": 4, "/test_topic": 3}
    with open_log([shared_samples / "ros2" / "cdr_test_mcap"]) as log:
        assert log.topics["/array_topic"].msgtype == "test_msgs/msg/Arrays"
        msgs = list(log.messages(["/array_topic", "/test_topic"]))
    assert len(msgs) == 7


def test_service_events_bag(shared_samples):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader, AnyReaderError

    folder = shared_samples / "ros2" / "topics_and_service_events_mcap"
    with pytest.raises(AnyReaderError, match="Could not parse"), AnyReader([folder]):
        pass
    path = folder / "bag_with_topics_and_service_events.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        stats = reader.get_summary().statistics
        assert stats.message_count == 10
        with pytest.raises(Exception) as info:  # mcap_ros2's vendored rosidl parser
            list(reader.iter_decoded_messages(topics=["/test_service1/_service_event"]))
        assert type(info.value).__name__ == "InvalidFieldDefinition"
    with open_log([folder]) as log:  # ours reads the two plain topics and names the two it cannot
        assert {t for t, i in log.topics.items() if i.problem} == {
            "/test_service1/_service_event",
            "/test_service2/_service_event",
        }
        assert len(list(log.messages(["/test_topic1", "/test_topic2"]))) == 2


def test_lerobot_so101_sample(shared_samples):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = shared_samples / "lerobot" / "so101_wrist_v30"
    ds = LeRobotDataset("nimiCurtis/so101", root=root, video_backend="pyav")
    assert (ds.meta.total_episodes, ds.meta.total_frames, ds.meta.fps) == (6, 1782, 30)
    assert ds.meta.video_keys == ["observation.images.wrist"]
    assert ds.meta.features["observation.images.wrist"]["info"]["video.codec"] == "av1"
    item = ds[1000]
    assert item["observation.images.wrist"].shape == (3, 360, 640)
    assert item["observation.state"].shape == (6,) and item["task"] == "pick and place"
    assert np.isfinite(item["action"].numpy()).all()
