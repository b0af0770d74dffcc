"""Subtasks written into LeRobot 0.6 language columns and read back with lerobot itself."""

from __future__ import annotations

import json
import shutil

import pytest

from sam3d.annotate.subtasks.lerobot_language import (
    LanguageWriteError,
    read_lerobot_episodes,
    read_lerobot_subtask_spans,
    write_lerobot_language,
)
from sam3d.annotate.subtasks.step import SubtaskStep


@pytest.fixture
def dataset(lerobot_dataset_root, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(lerobot_dataset_root, root)
    return root


def test_step_over_the_lerobot_fixture(dataset, synthetic_episodes):
    inputs = list(read_lerobot_episodes(dataset))
    assert [i.instruction for i in inputs] == [e.instruction for e in synthetic_episodes]
    assert inputs[0].action_names == ("dx", "dy", "dz", "grip") and inputs[0].spans == ()
    step = SubtaskStep()
    for inp, ep in zip(inputs, synthetic_episodes, strict=True):
        rec = step.subtasks(inp)
        assert rec.backend == "rules"
        assert [(s.target, s.destination) for s in rec.subtasks] == [tuple(p) for p in ep.targets]
        for sub, (start, end) in zip(rec.subtasks, ep.subtask_spans, strict=True):
            assert abs(sub.start_frame - start) <= 2 and abs(sub.end_frame - end) <= 2


def test_write_and_read_back_with_lerobot(dataset):
    from lerobot.datasets.language_render import active_at
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    step = SubtaskStep()
    records = [step.subtasks(i) for i in read_lerobot_episodes(dataset)]
    written = write_lerobot_language(dataset, records)
    assert written and all(p.is_file() for p in written)
    info = json.loads((dataset / "meta" / "info.json").read_text())
    assert info["features"]["language_persistent"]["dtype"] == "language"

    ds = LeRobotDataset("sam3d/synthetic", root=dataset, video_backend="pyav")
    by_ep = {r.episode_index: r for r in records}
    for i in range(0, len(ds), 3):
        item = ds[i]
        ep, frame = int(item["episode_index"]), int(item["frame_index"])
        rows = item["language_persistent"]
        assert [r["content"] for r in rows] == [s.text for s in by_ep[ep].subtasks]
        active = active_at(float(item["timestamp"]), persistent=rows, style="subtask")
        assert active["content"] == by_ep[ep].subtasks[by_ep[ep].subtask_of_frame(frame)].text

    # Our own reader recovers the spans, and a rerun uses them as dataset spans.
    spans = read_lerobot_subtask_spans(dataset)
    for r in records:
        assert [(s.start, s.end, s.text) for s in spans[r.episode_index]] == [
            (s.start_frame, s.end_frame, s.text) for s in r.subtasks
        ]
    again = [step.subtasks(i) for i in read_lerobot_episodes(dataset)]
    two = [r for r in again if len(r.subtasks) == 2]
    assert two and all(r.assignment == "dataset_spans" for r in two)
    assert [r.subtasks for r in again] == [r.subtasks for r in records]


def test_rewrite_replaces_subtasks_and_keeps_other_rows(dataset):
    """Rows of other styles (here a `plan` row lerobot-annotate would write) survive; subtasks are replaced."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    step = SubtaskStep()
    records = [step.subtasks(i) for i in read_lerobot_episodes(dataset)]
    write_lerobot_language(dataset, records)
    (shard,) = sorted((dataset / "data").rglob("*.parquet"))
    table = pq.read_table(shard)
    plan = {
        "role": "assistant",
        "content": "1. do it",
        "style": "plan",
        "timestamp": 0.0,
        "camera": None,
        "tool_calls": None,
    }
    rows = [[*r, plan] for r in table.column("language_persistent").to_pylist()]
    table = table.set_column(
        table.column_names.index("language_persistent"), "language_persistent", pa.array(rows)
    )
    pq.write_table(table, shard)

    edited = records[0].model_copy(
        update={"subtasks": [records[0].subtasks[0].model_copy(update={"text": "new"})]}
    )
    write_lerobot_language(dataset, [edited])
    spans = read_lerobot_subtask_spans(dataset)
    assert [s.text for s in spans[0]] == ["new"]
    assert [s.text for s in spans[2]] == [s.text for s in records[2].subtasks]  # untouched episode
    after = pq.read_table(shard).column("language_persistent").to_pylist()
    assert all(any(r["style"] == "plan" for r in rows) for rows in after)


def test_bad_inputs_are_clear_and_write_nothing(dataset, tmp_path):
    step = SubtaskStep()
    records = [step.subtasks(i) for i in read_lerobot_episodes(dataset)]
    before = {p: p.read_bytes() for p in (dataset / "data").rglob("*.parquet")}
    with pytest.raises(LanguageWriteError, match=r"no episode\(s\) \[7\]"):
        write_lerobot_language(dataset, [records[0].model_copy(update={"episode_index": 7})])
    short = records[1].model_copy(
        update={"length": 29, "subtasks": [records[1].subtasks[0].model_copy(update={"end_frame": 28})]}
    )
    with pytest.raises(LanguageWriteError, match="episode 1 has 30 frames but its subtasks cover 29"):
        write_lerobot_language(dataset, [short])
    with pytest.raises(LanguageWriteError, match="given twice"):
        write_lerobot_language(dataset, [records[0], records[0]])
    with pytest.raises(LanguageWriteError, match="not a LeRobot v3 dataset"):
        write_lerobot_language(tmp_path, records)
    assert {p: p.read_bytes() for p in (dataset / "data").rglob("*.parquet")} == before


def test_ingest_source_sees_the_written_subtasks_as_spans(dataset):
    """The annotate pipeline reads episodes through `sam3d.annotate.ingest`: after --write-lerobot-language its
    episodes carry the subtasks as dataset spans, and the step reuses them."""
    from sam3d.annotate.ingest import open_source

    step = SubtaskStep()
    records = {r.episode_index: r for r in (step.subtasks(i) for i in read_lerobot_episodes(dataset))}
    write_lerobot_language(dataset, records.values())
    for ep in open_source(dataset).episodes():
        want = [(s.start_frame, s.end_frame, s.text) for s in records[ep.episode_index].subtasks]
        assert [(s.start, s.end, s.text) for s in ep.spans] == want
        again = step.subtasks(ep)
        assert again.subtasks == records[ep.episode_index].subtasks
        assert again.assignment == ("dataset_spans" if len(want) > 1 else "single")
