"""`sam3d annotate` end to end with the tiny preset: the store, the summary, resume, selection, sharding,
and a changed setting recomputing only what depends on it."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
from pipeline_helpers import annotate, copy_store, diff_stores, verify_code

SUMMARY_KEYS = {
    "episodes",
    "frames",
    "camera_frames",
    "calls",
    "seconds",
    "frames_without_target",
    "mean_mask_area",
    "store_bytes",
}


def test_store_and_summary(reference_store, small_episodes):
    from sam3d.schemas.store import StoreReader

    assert verify_code(reference_store) == 0
    s = json.loads((reference_store / "annotate_summary.json").read_text())
    assert set(s) >= SUMMARY_KEYS
    assert set(s["calls"]) == {"llm", "detector", "segmenter", "teacher"}
    assert {"decode", "llm", "detector", "segmenter", "teacher", "write"} <= set(s["seconds"])
    frames = sum(ep.length for ep in small_episodes)
    assert (s["episodes"], s["frames"], s["camera_frames"]) == (3, frames, frames)
    assert s["calls"]["llm"] == 0  # the rules decomposer is no model
    # The teacher runs once per camera-frame that has object tokens; SAM2 at least once per camera-frame.
    reader = StoreReader(reference_store)
    with_tokens = sum(int((np.asarray(reader.rows(e).column("token_count")) > 0).sum()) for e in reader.done)
    assert s["calls"]["teacher"] == with_tokens
    assert s["calls"]["segmenter"] >= frames
    # K = 25 > every subtask's length: one keyframe per subtask and camera, plus at most one re-detection.
    n_sub = sum(len(ep.subtask_spans) for ep in small_episodes)
    assert n_sub <= s["calls"]["detector"] <= 2 * n_sub
    assert s["store_bytes"] > 0 and 0 < s["mean_mask_area"] <= 1
    # Subtasks follow the gripper events of the scripted episodes (the rules + temporal assignment).
    for e, ep in enumerate(small_episodes):
        sub = reader.subtasks(e)
        assert [x.target for x in sub.subtasks] == [t for t, _ in ep.targets]
        rows = reader.rows(e)
        assert rows.num_rows == ep.length
        assert rows.column("index").to_pylist()[0] == sum(x.length for x in small_episodes[:e])


def test_rerun_is_a_no_op_and_resume_finishes(tmp_path, small_dataset, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    before = (out / "journal.jsonl").read_bytes()
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    assert code == 0, output
    assert "3 of 3 episodes already done, 0 to go" in output
    assert (out / "journal.jsonl").read_bytes() == before
    s = json.loads((out / "annotate_summary.json").read_text())
    assert s["run"]["episodes_annotated"] == 0 and s["episodes"] == 3


def test_episode_range_then_extend(tmp_path, small_dataset, reference_store):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--episodes", "1:2")
    assert code == 0, output
    m = json.loads((out / "manifest.json").read_text())
    assert m["episodes"] == [1]
    # The same settings over a wider range extend the planned episodes; episode 1 is not redone.
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--episodes", "0:")
    assert code == 0, output
    assert json.loads((out / "manifest.json").read_text())["episodes"] == [0, 1, 2]
    assert diff_stores(out, reference_store) == []


def test_shards_make_the_same_store(tmp_path, small_dataset, reference_store):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--shard", "1/2")
    assert code == 0, output  # this shard's part is done; the store is consistent but incomplete
    assert verify_code(out) == 3
    assert json.loads((out / "annotate_summary.json").read_text())["episodes"] == 1  # episode 1
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--shard", "0/2")
    assert code == 0, output
    assert verify_code(out) == 0
    # Shards finish in any order; the canonical journal makes the store the single run's, byte for byte.
    assert diff_stores(out, reference_store) == []


def test_changed_setting_recomputes_only_what_depends_on_it(tmp_path, small_dataset, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    # Without --overwrite a store made with other settings is refused, naming what differs.
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--tau", "0.2")
    assert code == 2
    assert "token_mask differs" in output and "--overwrite" in output
    assert verify_code(out) == 0
    # A token-mask threshold: subtasks and grounding come from the step cache, no detector or SAM2 call.
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--tau", "0.2", "--overwrite"
    )
    assert code == 0, output
    s = json.loads((out / "annotate_summary.json").read_text())
    assert s["run"]["cache_hits"] == {"subtasks": 3, "grounding": 3, "teacher": 0}
    assert s["seconds"]["detector"] == 0 and s["seconds"]["segmenter"] == 0
    ref_tokens = sum(json.loads(line).get("tokens", 0) for line in (reference_store / "journal.jsonl").open())
    new_tokens = sum(json.loads(line).get("tokens", 0) for line in (out / "journal.jsonl").open())
    assert new_tokens > ref_tokens  # a lower tau admits more cells
    # A detector threshold: the subtasks are reused, the grounding is recomputed.
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--box-threshold", "0.3", "--overwrite"
    )
    assert code == 0, output
    s = json.loads((out / "annotate_summary.json").read_text())
    assert s["run"]["cache_hits"] == {"subtasks": 3, "grounding": 0, "teacher": 0}
    assert s["seconds"]["detector"] > 0


def test_two_cameras_rows_in_camera_order(tmp_path, two_camera_dataset):
    out = tmp_path / "store"
    code, output = annotate(
        str(two_camera_dataset), "--out", str(out), "--preset", "tiny", "--episodes", "0:2"
    )
    assert code == 0, output
    m = json.loads((out / "manifest.json").read_text())
    assert m["cameras"] == ["observation.images.front", "observation.images.wrist"]
    t = pq.read_table(out / "frames/chunk-000/episode_000000.parquet")
    assert t.column("camera").to_pylist()[:4] == m["cameras"] * 2
    assert t.column("mask_height").to_pylist()[:2] == [96, 96] and t.column("mask_width").to_pylist()[:2] == [
        128,
        96,
    ]
    # --camera selects (and orders) cameras; a new store since the camera list is part of the contract.
    code, output = annotate(
        str(two_camera_dataset),
        "--out",
        str(tmp_path / "wrist"),
        "--preset",
        "tiny",
        "--episodes",
        "0",
        "--camera",
        "observation.images.wrist",
    )
    assert code == 0, output
    assert json.loads((tmp_path / "wrist/manifest.json").read_text())["cameras"] == [
        "observation.images.wrist"
    ]


def test_dry_run_writes_nothing_and_bounds_the_real_calls(tmp_path, small_dataset, reference_store):
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--dry-run", "--gpu", "a100"
    )
    assert code == 0, output
    assert not out.exists()
    assert "dry run: 3 episodes, 24 frames, 24 camera-frames" in output
    assert "GPU-hours on one A100" in output and "store on disk" in output
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    est = run(
        AnnotateConfig(dataset=str(small_dataset), out=out, preset="tiny", dry_run=True), echo=lambda *a: None
    )
    real = json.loads((reference_store / "annotate_summary.json").read_text())["calls"]
    assert est["calls"]["teacher"] >= real["teacher"]
    assert est["calls"]["detector"] >= real["detector"]
    assert est["calls"]["segmenter"] >= real["segmenter"] * 0.9
    assert est["gpu_hours"]["total"] > 0
    # The estimate from a finished store uses its measured object-token coverage.
    est2 = run(
        AnnotateConfig(dataset=str(small_dataset), out=reference_store, preset="tiny", dry_run=True),
        echo=lambda *a: None,
    )
    assert est2["assumed_object_token_coverage"] != est["assumed_object_token_coverage"]
