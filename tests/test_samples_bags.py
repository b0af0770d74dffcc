"""The bag / MCAP / CALVIN fixtures open with the real readers (rosbags' AnyReader, mcap's make_reader,
numpy) and hold what was written."""

import json

import cv2
import numpy as np
import pytest

from fixtures.bags import ACTION_TOPIC, INSTRUCTION_TOPIC, STATE_TOPIC


def _check_ros(fixture, paths):
    from rosbags.highlevel import AnyReader

    eps = fixture.episodes
    with AnyReader(paths) as reader:
        counts = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        assert counts == fixture.message_counts
        assert reader.message_count == fixture.total_messages == 2 + 2 * 20 * 5
        by_topic = {t: [] for t in counts}
        for conn, t_ns, raw in reader.messages():
            by_topic[conn.topic].append((t_ns, reader.deserialize(raw, conn.msgtype)))
    assert [m.data for _, m in by_topic[INSTRUCTION_TOPIC]] == [e.instruction for e in eps]
    positions = np.stack([m.position for _, m in by_topic[STATE_TOPIC]])
    np.testing.assert_array_equal(positions, np.concatenate([e.state for e in eps]).astype(np.float64))
    actions = np.stack([m.data for _, m in by_topic[ACTION_TOPIC]])
    np.testing.assert_array_equal(actions, np.concatenate([e.action for e in eps]))
    stamps = [
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in by_topic["/camera/front/image_raw"]
    ]
    assert stamps == np.concatenate(fixture.frame_stamps_ns).tolist()

    front = by_topic["/camera/front/image_raw"][3][1]
    assert (front.encoding, front.height, front.width, front.step) == ("rgb8", 96, 128, 128 * 3)
    np.testing.assert_array_equal(
        front.data.reshape(96, 128, 3), eps[0].frames["observation.images.front"][3]
    )
    wrist = by_topic["/camera/wrist/image_raw"][3][1]
    assert wrist.encoding == "bgr8"
    np.testing.assert_array_equal(
        wrist.data.reshape(96, 96, 3)[..., ::-1], eps[0].frames["observation.images.wrist"][3]
    )
    side = by_topic["/camera/side/image_raw/compressed"][3][1]
    assert side.format == "jpeg"
    rgb = cv2.imdecode(side.data, cv2.IMREAD_COLOR)[..., ::-1]
    assert rgb.shape == (64, 80, 3)
    assert np.abs(rgb.astype(int) - eps[0].frames["observation.images.side"][3]).mean() < 4


@pytest.mark.parametrize("fixture_name,storage", [("ros2_sqlite_bag", ".db3"), ("ros2_mcap_bag", ".mcap")])
def test_ros2_bag_fixture_opens_with_anyreader(request, fixture_name, storage):
    fixture = request.getfixturevalue(fixture_name)
    assert (fixture.path / "metadata.yaml").exists()
    _check_ros(fixture, [fixture.path])  # the bag folder
    _check_ros(fixture, [fixture.path / f"{fixture.path.name}{storage}"])  # its bare storage file


def test_ros1_bag_fixture_opens_with_anyreader(ros1_bag):
    assert ros1_bag.path.suffix == ".bag"
    _check_ros(ros1_bag, [ros1_bag.path])


def test_ros2_mcap_storage_is_ros2_profile_mcap(ros2_mcap_bag):
    from mcap.reader import make_reader

    with open(ros2_mcap_bag.path / "bag.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == ros2_mcap_bag.total_messages
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}


def test_foxglove_mcap_fixture_opens_with_make_reader(foxglove_mcap, bag_episodes):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(foxglove_mcap.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        topics = {
            ch.topic: (ch.message_encoding, summary.schemas[ch.schema_id]) for ch in summary.channels.values()
        }
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == foxglove_mcap.message_counts
        assert summary.statistics.message_count == 2 + 2 * 20 * 5
        enc, schema = topics["/camera/front/image_raw/compressed"]
        assert (enc, schema.name, schema.encoding) == ("protobuf", "foxglove.CompressedImage", "protobuf")
        enc, schema = topics["/camera/wrist/image_raw"]
        assert (enc, schema.name) == ("protobuf", "foxglove.RawImage")
        enc, schema = topics["/camera/side/image_raw/compressed"]
        assert (enc, schema.name, schema.encoding) == ("json", "foxglove.CompressedImage", "jsonschema")
        assert json.loads(schema.data)["properties"]["data"]["contentEncoding"] == "base64"
        for topic in (STATE_TOPIC, ACTION_TOPIC, INSTRUCTION_TOPIC):
            assert topics[topic][0] == "json" and topics[topic][1].encoding == "jsonschema"

        pb = [d for _, _, _, d in reader.iter_decoded_messages(topics=["/camera/front/image_raw/compressed"])]
        assert len(pb) == 40 and pb[0].format == "jpeg" and pb[0].timestamp.seconds == 1_700_000_000
        raw = next(d for _, _, _, d in reader.iter_decoded_messages(topics=["/camera/wrist/image_raw"]))
        np.testing.assert_array_equal(
            np.frombuffer(raw.data, np.uint8).reshape(96, 96, 3),
            bag_episodes[0].frames["observation.images.wrist"][0],
        )
        texts = [json.loads(m.data)["text"] for _, _, m in reader.iter_messages(topics=[INSTRUCTION_TOPIC])]
        assert texts == [e.instruction for e in bag_episodes]
        states = [json.loads(m.data)["position"] for _, _, m in reader.iter_messages(topics=[STATE_TOPIC])]
        np.testing.assert_array_equal(np.asarray(states), np.concatenate([e.state for e in bag_episodes]))


def test_calvin_fixture_has_calvins_layout(calvin_split):
    root, episodes, windows = calvin_split
    ann = np.load(root / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert ann["info"]["indx"] == windows and len(windows) == len(episodes)
    assert ann["language"]["ann"] == [e.instruction for e in episodes]
    assert len(ann["language"]["task"]) == len(episodes)
    first, last = windows[1]
    assert last - first + 1 == episodes[1].length
    with np.load(root / f"episode_{first:07d}.npz") as npz:
        assert npz["rgb_static"].shape == (200, 200, 3) and npz["rgb_static"].dtype == np.uint8
        assert npz["rgb_gripper"].shape == (84, 84, 3)
        assert npz["robot_obs"].shape == (15,) and npz["rel_actions"].shape == (7,)
        np.testing.assert_array_equal(npz["rgb_static"], episodes[1].frames["rgb_static"][0])
    assert len(list(root.glob("episode_*.npz"))) == sum(e.length for e in episodes)
