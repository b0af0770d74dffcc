"""The mapping file: documented TOML validated by pydantic, clear errors, and a lossless round trip."""

import tomllib

import pytest

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.mapping import load_mapping, mapping_from_dict, render_mapping

GOOD = """
version = 1
robot_type = "so101"

[[cameras]]
topic = "/camera/front/image_raw"
key = "observation.images.front"

[[cameras]]
topic = "/camera/wrist/image_raw/compressed"
key = "observation.images.wrist"

[state]
topic = "/joint_states"
names = ["shoulder", "elbow"]

[action]
topic = "/cmd"
fields = ["linear.x", "angular.z"]

[instruction]
topic = "/instruction"
text = "pick up the cube"

[episodes]
split = "marker"
marker_topic = "/instruction"

[sync]
fps = 15
clock = "observation.images.wrist"
strategy = "hold"
tolerance_s = 0.1
stamps = "log"
"""


def test_good_mapping_loads(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text(GOOD)
    m = load_mapping(path)
    assert [c.key for c in m.cameras] == ["observation.images.front", "observation.images.wrist"]
    assert m.clock_key == "observation.images.wrist" and m.sync.fps == 15 and m.sync.strategy == "hold"
    assert m.action.fields == ["linear.x", "angular.z"] and m.state.names == ["shoulder", "elbow"]
    assert m.topics() == [
        "/camera/front/image_raw",
        "/camera/wrist/image_raw/compressed",
        "/joint_states",
        "/cmd",
        "/instruction",
    ]


def test_defaults():
    m = mapping_from_dict(
        {
            "cameras": [{"topic": "/c", "key": "observation.images.c"}],
            "state": {"topic": "/s"},
            "action": {"topic": "/a"},
            "instruction": {"text": "do it"},
        }
    )
    assert m.episodes.split == "file" and m.sync.strategy == "nearest" and m.sync.stamps == "auto"
    assert m.sync.fps is None and m.sync.tolerance_s is None and m.clock_key == "observation.images.c"


@pytest.mark.parametrize(
    "change,expected",
    [
        (lambda d: d.pop("cameras"), "cameras: Field required"),
        (lambda d: d["cameras"][0].update(key="front"), "observation.images.<name>"),
        (lambda d: d["episodes"].pop("marker_topic"), "needs `marker_topic`"),
        (lambda d: d["sync"].update(clock="observation.images.side"), "not one of the camera keys"),
        (lambda d: d["sync"].update(strategy="linear"), "sync.strategy"),
        (lambda d: d["state"].update(colour="red"), "state.colour: Extra inputs are not permitted"),
        (lambda d: d.update(instruction={}), "instruction"),
        (lambda d: d["cameras"].append(dict(d["cameras"][0])), "camera keys repeat"),
        (lambda d: d["action"].update(field="data"), "either `field` or `fields`"),
    ],
)
def test_invalid_mappings_say_what_and_where(tmp_path, change, expected):
    data = tomllib.loads(GOOD)
    change(data)
    with pytest.raises(IngestError) as info:
        mapping_from_dict(data, source=tmp_path / "m.toml")
    assert expected in str(info.value) and "m.toml" in str(info.value)


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[cameras]\ntopic = ")
    with pytest.raises(IngestError, match="not valid TOML"):
        load_mapping(bad)
    with pytest.raises(IngestError, match="not found"):
        load_mapping(tmp_path / "none.toml")


def test_render_round_trips_with_comments(tmp_path):
    m = mapping_from_dict(tomllib.loads(GOOD))
    text = render_mapping(m, ["proposed for x.bag", 'a "quoted" word'], {"sync": "fps from the camera"})
    assert text.startswith("# proposed for x.bag\n") and "# fps from the camera\n[sync]" in text
    path = tmp_path / "again.toml"
    path.write_text(text)
    assert load_mapping(path) == m
