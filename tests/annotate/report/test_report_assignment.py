"""The frame assignment in the outputs: `annotate_summary.json`'s `assignment` counts and `sam3d inspect`'s
timeline (each episode's method, and at each boundary the evidence that set it)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from sam3d.annotate.pipeline.summary import ASSIGNMENT_METHODS, assignment_counts
from sam3d.annotate.report.page import boundary_labels, write_report
from sam3d.annotate.report.stats import EpisodeStats
from sam3d.schemas.layout import episode_path
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.records import EpisodeSubtasks, Subtask


def _subtasks(e: int, method: str, boundaries: list[str] | None) -> EpisodeSubtasks:
    n = 1 if method == "single" else 2
    subs = [Subtask(text="put the cup in the sink", target="cup", kind="grasp", start_frame=0, end_frame=9)]
    if n == 2:
        subs = [
            subs[0],
            Subtask(text="close the drawer", target="drawer", kind="contact", start_frame=10, end_frame=19),
        ]
    else:
        subs = [subs[0].model_copy(update={"end_frame": 19})]
    return EpisodeSubtasks(
        episode_index=e,
        instruction="put the cup in the sink and close the drawer",
        length=20,
        subtasks=subs,
        backend="rules",
        assignment=method,
        boundaries=boundaries,
    )


def test_summary_counts_every_method_zeros_included(tmp_path):
    methods = {0: "aligned", 1: "aligned", 2: "single", 3: "proportional"}
    for e, m in methods.items():
        path = tmp_path / episode_path("subtasks", e)
        path.parent.mkdir(parents=True, exist_ok=True)
        ev = {"aligned": ["release"], "proportional": ["proportional"], "single": []}[m]
        path.write_text(_subtasks(e, m, ev).model_dump_json(indent=1))
    counts = assignment_counts(tmp_path, [0, 1, 2, 3, 4])  # episode 4 has no file: not counted
    assert list(counts) == list(ASSIGNMENT_METHODS)
    assert counts == {
        "gripper_events": 0,
        "aligned": 2,
        "vlm": 0,
        "dataset_spans": 0,
        "proportional": 1,
        "single": 1,
    }


def test_record_round_trips_kinds_and_boundaries_and_checks_their_count():
    rec = _subtasks(0, "aligned", ["release"])
    again = EpisodeSubtasks.model_validate_json(rec.model_dump_json())
    assert again == rec and [s.kind for s in again.subtasks] == ["grasp", "contact"]
    data = json.loads(rec.model_dump_json())
    assert data["boundaries"] == ["release"] and data["source_instruction"] is None
    # A store written before the fields existed still reads (no kind, no boundaries).
    for s in data["subtasks"]:
        del s["kind"]
    del data["boundaries"], data["source_instruction"]
    old = EpisodeSubtasks.model_validate(data)
    assert old.boundaries is None and old.subtasks[0].kind is None
    try:
        _subtasks(0, "aligned", ["release", "grasp"])
    except ValueError as e:
        assert "2 boundary evidence entries for 2 subtasks" in str(e)
    else:
        raise AssertionError("two boundary entries for one boundary were accepted")


def test_timeline_shows_method_and_boundary_evidence(tmp_path, sample_store):
    manifest = Manifest.model_validate_json((sample_store / "manifest.json").read_text())
    rec = _subtasks(0, "aligned", ["release"])
    stats = EpisodeStats(
        episode_index=0,
        frames=20,
        camera_frames=40,
        without_target=0,
        mean_mask_area=0.1,
        min_mask_area=0.1,
        mean_tokens=3.0,
        subtasks=[s.model_dump() for s in rec.subtasks],
        backend="rules",
        assignment="aligned",
        boundaries=["release"],
    )
    assert boundary_labels(stats) == [(10, "release")]
    html = write_report(tmp_path, sample_store, manifest, [stats], {}).read_text()
    assert "assignment <b>aligned</b>; boundaries: frame 10: release" in html
    assert "<title>boundary at frame 10: release</title>" in html and "release @10" in html


def test_inspect_report_shows_each_episodes_method(tmp_path, sample_store):
    from sam3d.cli import app

    out = tmp_path / "inspect"
    res = CliRunner().invoke(
        app, ["inspect", str(sample_store), "--out", str(out), "--worst", "0", "--no-video"]
    )
    assert res.exit_code == 0, res.output
    html = (out / "report.html").read_text()
    stats = json.loads((out / "stats.json").read_text())
    assert stats
    for s in stats:
        rec = json.loads((sample_store / episode_path("subtasks", s["episode_index"])).read_text())
        # The fixture store predates boundary evidence: each boundary is shown, its evidence as "?".
        bounds = ", ".join(f"frame {sub['start_frame']}: ?" for sub in rec["subtasks"][1:]) or "none"
        assert f"assignment <b>{rec['assignment']}</b>; boundaries: {bounds}" in html
        assert s["assignment"] == rec["assignment"] and s["boundaries"] is None
