"""Bad input: each is a clear error naming file, topic, episode and message index, or with
skip_bad_episodes a recorded skip with its reason."""

import math

import numpy as np
import pytest

from fixtures.bags import write_foxglove_mcap, write_ros1_bag, write_ros2_bag
from sam3d.annotate.ingest import open_source
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.inspect import inspect_path
from sam3d.annotate.ingest.mapping import mapping_from_dict
from sam3d.annotate.ingest.messages import open_log
from sam3d.annotate.ingest.ros import RosSource

CAMS = [
    {"topic": "/camera/front/image_raw", "key": "observation.images.front"},
    {"topic": "/camera/wrist/image_raw", "key": "observation.images.wrist"},
]


def mapping(**over):
    data = {
        "cameras": CAMS,
        "state": {"topic": "/joint_states"},
        "action": {"topic": "/action"},
        "instruction": {"topic": "/instruction"},
        "episodes": {"split": "gap"},
    }
    data.update(over)
    return mapping_from_dict(data)


def edited_bag(tmp_path, episodes, edit, name="bad", storage="mcap"):
    return write_ros2_bag(tmp_path / name, episodes, storage=storage, edit=edit)


def truncate(src, dst, fraction):
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def test_truncated_ros1_bag(tmp_path, ros1_bag):
    cut = truncate(ros1_bag.path, tmp_path / "cut.bag", 0.6)
    with pytest.raises(IngestError) as info:
        list(RosSource(cut, mapping()).episodes())
    assert info.value.file == str(cut) and "truncated or damaged" in str(info.value)


@pytest.mark.parametrize("kind", ["plain", "ros2"])
def test_truncated_mcap_without_summary(tmp_path, bag_episodes, kind):
    if kind == "plain":
        full = write_foxglove_mcap(tmp_path / "full.mcap", bag_episodes, chunk_size=16 * 1024).path
        m = mapping(cameras=[{"topic": "/camera/wrist/image_raw", "key": "observation.images.wrist"}])
    else:
        full = write_ros2_bag(tmp_path / "full", bag_episodes, storage="mcap").path / "full.mcap"
        m = mapping()
    cut = truncate(full, tmp_path / "cut.mcap", 0.8)  # inside the second episode
    with open_log([cut]) as log:
        assert log.truncated_at_ns is not None
    source = open_source(cut, m)
    eps = []
    with pytest.raises(IngestError) as info:
        for ep in source.episodes():
            eps.append(ep)
            assert ep.length == 20 and len(list(ep.frames("observation.images.wrist"))) == 20
    assert len(eps) == 1  # the episode before the cut is whole and readable
    err = info.value
    assert err.file == str(cut) and err.episode == 1 and err.index is not None and "truncated" in str(err)

    skipping = open_source(cut, m, skip_bad_episodes=True)
    assert [e.episode_index for e in skipping.episodes()] == [0]
    assert len(skipping.skipped) == 1 and skipping.skipped[0].episode_index == 1
    assert "truncated" in skipping.skipped[0].reason


def test_missing_mapped_topic(ros2_sqlite_bag):
    m = mapping(cameras=[*CAMS, {"topic": "/camera/top/image_raw", "key": "observation.images.top"}])
    with pytest.raises(IngestError) as info:
        list(RosSource(ros2_sqlite_bag.path, m).episodes())
    err = info.value
    assert err.topic == "/camera/top/image_raw" and "bag" in err.file
    assert "topics present" in str(err) and "/camera/front/image_raw" in str(err)


def test_camera_silent_in_one_episode(tmp_path, bag_episodes):
    bag = edited_bag(
        tmp_path, bag_episodes, lambda e, t, topic, f: None if e == 1 and "wrist" in topic else f
    )
    with pytest.raises(IngestError) as info:
        list(RosSource(bag.path, mapping()).episodes())
    assert (info.value.episode, info.value.topic) == (1, "/camera/wrist/image_raw")
    assert "no messages in this episode" in str(info.value)


def test_zero_length_episode_after_sync(ros2_mcap_bag):
    # The state is stamped 2 ms after each frame: with a 1 ms tolerance no tick keeps every stream.
    with pytest.raises(IngestError) as info:
        list(RosSource(ros2_mcap_bag.path, mapping(sync={"tolerance_s": 0.001})).episodes())
    assert info.value.episode == 0 and "zero-length episode" in str(info.value)
    assert "/joint_states" in str(info.value)


def test_non_monotonic_header_stamps(tmp_path, bag_episodes):
    def back_in_time(e, t, topic, f):
        if e == 1 and t == 7 and topic == "/camera/front/image_raw":
            f["stamp"] -= 250_000_000  # 2.5 frames earlier than its place in the log
        return f

    bag = edited_bag(tmp_path, bag_episodes, back_in_time)
    source = RosSource(bag.path, mapping())
    with pytest.raises(IngestError) as info:
        list(source.episodes())
    err = info.value
    assert (err.episode, err.topic, err.index) == (1, "/camera/front/image_raw", 7)
    assert "non-monotonic" in str(err) and str(bag.path) in str(err)
    assert "message 7" in str(err) and "episode 1" in str(err)


@pytest.mark.parametrize("role,topic", [("state", "/joint_states"), ("action", "/action")])
def test_nan_in_state_or_action(tmp_path, bag_episodes, role, topic):
    def poison(e, t, tp, f):
        if e == 0 and t == 4 and tp == topic:
            key = "position" if role == "state" else "data"
            f[key] = np.array(f[key], copy=True)
            f[key][1] = math.nan
        return f

    bag = write_ros1_bag(tmp_path / "nan.bag", bag_episodes, edit=poison)
    with pytest.raises(IngestError) as info:
        list(RosSource(bag.path, mapping()).episodes())
    assert (info.value.episode, info.value.topic, info.value.index) == (0, topic, 4)
    assert "NaN" in str(info.value)

    skipping = RosSource(bag.path, mapping(), skip_bad_episodes=True)
    assert [e.episode_index for e in skipping.episodes()] == [1]
    assert skipping.skipped[0].episode_index == 0 and skipping.skipped[0].topic == topic
    assert "NaN" in skipping.skipped[0].reason


def test_unsupported_encoding_is_named(tmp_path, bag_episodes):
    def bayer(e, t, topic, f):
        if topic == "/camera/wrist/image_raw":
            f["encoding"] = "bayer_rggb8"
        return f

    bag = edited_bag(tmp_path, bag_episodes, bayer)
    with pytest.raises(IngestError) as info:
        next(RosSource(bag.path, mapping()).episodes())
    assert info.value.topic == "/camera/wrist/image_raw" and "bayer_rggb8" in str(info.value)


def test_plain_mcap_cdr_type_that_cannot_be_built(tmp_path):
    """A ROS 2 CDR channel in a plain MCAP whose schema does not parse is listed with its problem and
    refused only when asked for; the other channels still decode."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "cdr.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        text = w.register_channel(
            "/text", "cdr", w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        )
        broken = w.register_channel(
            "/broken", "cdr", w.register_schema("pkg/msg/Broken", "ros2msg", b"int32[ ::: }")
        )
        hello = store.serialize_cdr(store.types["std_msgs/msg/String"]("hello"), "std_msgs/msg/String")
        w.add_message(text, log_time=1, data=hello, publish_time=1)
        w.add_message(broken, log_time=2, data=b"\0\1\0\0", publish_time=2)
        w.finish()
    with open_log([path]) as log:
        assert log.topics["/broken"].problem.startswith(
            "type pkg/msg/Broken could not be built from its definition"
        )
        assert [m.data.data for m in log.messages(["/text"])] == ["hello"]
        with pytest.raises(IngestError, match="topic cannot be decoded") as info:
            log.require(["/broken"])
    assert info.value.topic == "/broken"


def test_real_service_events_bag(shared_samples):
    folder = shared_samples / "ros2" / "topics_and_service_events_mcap"
    report = inspect_path(folder)  # opens, lists everything, and says which topics cannot be decoded
    problems = {t.topic: t.problem for t in report.topics if t.problem}
    assert set(problems) == {"/test_service1/_service_event", "/test_service2/_service_event"}
    assert all("test_msgs/srv/BasicTypes_Event" in p for p in problems.values())
    assert report.proposal is None  # no camera in it
    m = mapping(
        cameras=[{"topic": "/test_topic1", "key": "observation.images.x"}],
        state={"topic": "/test_service1/_service_event", "field": "int8_value"},
        action={"topic": "/test_topic2"},
        instruction={"text": "t"},
        episodes={"split": "file"},
    )
    with pytest.raises(IngestError) as info:
        list(RosSource(folder, m).episodes())
    assert info.value.topic == "/test_service1/_service_event" and "cannot be decoded" in str(info.value)
    assert "topics_and_service_events_mcap" in str(
        info.value
    ) and "MSG: test_msgs/srv/BasicTypes_Event" in str(info.value)


def test_real_talker_folder_does_not_yield_zero(shared_samples):
    report = inspect_path(shared_samples / "ros2" / "talker_sqlite3")
    counts = {t.topic: t.count for t in report.topics}
    assert counts == {"/topic": 10, "/rosout": 10, "/parameter_events": 0}
    assert report.message_count == 20
