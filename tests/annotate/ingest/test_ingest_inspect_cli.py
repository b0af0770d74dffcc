"""`sam3d ingest inspect` as a user runs it: one line per topic whatever the width, `--json` for scripts."""

import json

import pytest
from typer.testing import CliRunner

from sam3d.annotate.ingest.mapping import load_mapping
from sam3d.cli import app


@pytest.mark.parametrize("columns", ["60", "20"])
def test_table_never_wraps_a_topic_name(ros2_mcap_bag, columns):
    """Piped (not a terminal) at a narrow width: `grep TOPIC` finds the topic's whole row."""
    r = CliRunner().invoke(app, ["ingest", "inspect", str(ros2_mcap_bag.path)], env={"COLUMNS": columns})
    assert r.exit_code == 0, r.output
    rows = {line.split()[0]: line.split() for line in r.stdout.splitlines() if line.startswith("/")}
    counts = ros2_mcap_bag.message_counts
    assert {t for t in rows if t in counts} == set(counts)
    for topic, n in counts.items():
        assert rows[topic][2] == str(n)  # topic, type, count on one line
    assert rows["/camera/front/image_raw"][1] == "sensor_msgs/msg/Image"
    assert rows["/camera/front/image_raw"][-4:] == ["rgb8", "128x96;", "header", "stamps"]
    assert "proposed mapping" in r.stdout and "[[cameras]]" in r.stdout


def test_json_report_and_its_mapping(ros2_mcap_bag, tmp_path):
    r = CliRunner().invoke(app, ["ingest", "inspect", str(ros2_mcap_bag.path), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)  # stdout is the JSON alone (the progress spinner is on stderr)
    by = {t["topic"]: t for t in report["topics"]}
    assert {t: by[t]["count"] for t in by} == ros2_mcap_bag.message_counts
    assert report["message_count"] == ros2_mcap_bag.total_messages
    assert by["/camera/front/image_raw"]["type"] == "sensor_msgs/msg/Image"
    assert abs(by["/camera/front/image_raw"]["rate_hz"] - 10.0) < 1e-6
    (tmp_path / "m.toml").write_text(report["proposed_mapping"])
    mapping = load_mapping(tmp_path / "m.toml")
    assert "/camera/front/image_raw" in [c.topic for c in mapping.cameras]


def test_existing_mapping_out_is_refused_and_left_alone(ros2_mcap_bag, tmp_path):
    out = tmp_path / "m.toml"
    out.write_text("mine\n")
    args = ["ingest", "inspect", str(ros2_mcap_bag.path), "--mapping-out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "--overwrite" in r.output and out.read_text() == "mine\n"
    r = CliRunner().invoke(app, [*args, "--overwrite", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["proposed_mapping"] == out.read_text()
