"""Message fields: dotted paths, type defaults, joint names, header stamps and instruction text, on rosbags
message objects (built by rosbags' own typestore) and JSON dicts alike."""

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from sam3d.annotate.ingest import IngestError
from sam3d.annotate.ingest.fields import get_path, header_stamp_ns, text_of, vector_of
from sam3d.annotate.ingest.mapping import VectorMap

STORE = get_typestore(Stores.ROS2_HUMBLE)
JOINT_STATE = "sensor_msgs/msg/JointState"


def joint_state(names, position, sec=0, nanosec=0):
    t = STORE.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec, nanosec), frame_id="")
    empty = np.zeros(0, np.float64)
    return t[JOINT_STATE](header, list(names), np.asarray(position, np.float64), empty, empty)


def test_dotted_paths_on_objects_dicts_and_lists():
    msg = joint_state(["a", "b"], [1.0, 2.0], sec=3, nanosec=4)
    assert get_path(msg, "header.stamp.sec") == 3
    assert get_path({"pose": {"position": {"x": 1.5}}}, "pose.position.x") == 1.5
    # Over a list of messages a path applies to each item; a list of numbers is a value.
    assert get_path({"joints": [{"position": 1}, {"position": 2}]}, "joints.position") == [1, 2]
    assert get_path({"data": [1, 2]}, "data") == [1, 2]
    with pytest.raises(IngestError, match=r"no field 'pose.x' \(keys: \['y'\]\)"):
        get_path({"pose": {"y": 0}}, "pose.x")
    with pytest.raises(IngestError, match="no field 'velocityy'"):
        get_path(msg, "velocityy")


def test_vectors_by_type_default_fields_and_joint_names():
    msg = joint_state(["shoulder", "elbow", "gripper"], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(vector_of(msg, VectorMap(topic="/j"), JOINT_STATE), [0.1, 0.2, 0.3])
    picked = vector_of(msg, VectorMap(topic="/j", names=["gripper", "shoulder"]), JOINT_STATE)
    np.testing.assert_array_equal(picked, [0.3, 0.1])
    with pytest.raises(IngestError, match=r"joint names \['wrist'\] not in"):
        vector_of(msg, VectorMap(topic="/j", names=["wrist"]), JOINT_STATE)
    twist = {"linear": {"x": 1.0, "y": 0.0}, "angular": {"z": -2.0}}
    both = vector_of(twist, VectorMap(topic="/a", fields=["linear.x", "angular.z"]), "geometry_msgs/Twist")
    assert both.dtype == np.float64 and both.tolist() == [1.0, -2.0]
    assert vector_of({"values": [4, 5]}, VectorMap(topic="/a"), "sam3d.Action").tolist() == [4.0, 5.0]
    with pytest.raises(IngestError, match="no default field for message type 'geometry_msgs/Twist'"):
        vector_of(twist, VectorMap(topic="/a"), "geometry_msgs/Twist")


def test_header_stamps_in_ns():
    assert header_stamp_ns(joint_state([], [], sec=2, nanosec=5)) == 2 * 10**9 + 5
    assert header_stamp_ns({"timestamp": {"sec": 1, "nsec": 7}}) == 10**9 + 7  # foxglove JSON
    assert header_stamp_ns({"header": {"stamp": {"sec": 1, "nanosec": 8}}}) == 10**9 + 8
    assert header_stamp_ns({"data": 1}) is None
    assert header_stamp_ns(STORE.types["std_msgs/msg/String"]("x")) is None


def test_instruction_text():
    assert text_of(STORE.types["std_msgs/msg/String"]("pick the cube"), None) == "pick the cube"
    assert text_of({"text": "open the drawer"}, None) == "open the drawer"
    assert text_of({"task": {"name": "stack"}}, "task.name") == "stack"
    with pytest.raises(IngestError, match="set instruction.field"):
        text_of({"task": "stack"}, None)
