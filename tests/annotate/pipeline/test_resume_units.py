"""The pieces resuming rests on: episode selection, the journal after a kill, --overwrite and the step
cache, bag inputs converted once."""

from __future__ import annotations

import json

import pytest
from pipeline_helpers import annotate, copy_store, diff_stores, verify_code

from sam3d.annotate.pipeline import journal
from sam3d.annotate.pipeline.plan import EpisodeRange, PlanError, Shard


def test_episode_range_and_shard():
    assert EpisodeRange.parse("0:100") == EpisodeRange(0, 100)
    assert EpisodeRange.parse("5:") == EpisodeRange(5, None)
    assert EpisodeRange.parse(":3") == EpisodeRange(0, 3)
    assert EpisodeRange.parse("7") == EpisodeRange(7, 8)
    assert EpisodeRange(2, 5).select([0, 1, 2, 3, 4, 5, 6], "ds") == [2, 3, 4]
    with pytest.raises(PlanError, match="no episode of ds"):
        EpisodeRange(10, 12).select([0, 1], "ds")
    eps = list(range(10))
    shards = [Shard.parse(f"{r}/3").select(eps) for r in range(3)]
    assert sorted(sum(shards, [])) == eps and shards[1] == [1, 4, 7]


def test_cut_off_journal_line_is_dropped_then_the_run_resumes(tmp_path, small_dataset, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    lines = (out / "journal.jsonl").read_text().splitlines(keepends=True)
    # A kill during the last episode's `done` append: its files are there, its line cut in the middle.
    (out / "journal.jsonl").write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    # And one during a step-cache write: a half-written temporary file under a unique name.
    entry = next((out / "step_cache").glob("grounding-*/chunk-000/episode_000002-*.json"))
    (entry.parent / f".{entry.stem}.k1ll3d.json.tmp").write_bytes(entry.read_bytes()[:10])
    assert verify_code(out) == 3
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    assert code == 0, output
    assert "dropped a line cut off by a killed run" in output
    assert "2 of 3 episodes already done, 1 to go" in output
    assert verify_code(out) == 0
    assert diff_stores(out, reference_store) == []


def test_a_kill_during_a_top_level_write_leaves_a_store_that_resumes(
    tmp_path, small_dataset, reference_store
):
    """A kill while the manifest, the journal (canonicalised at the end), the summary or a conversion was
    being written leaves that write's temporary beside the store: the resume takes it for what it is, the
    finished store has none of them, and a file that is no temporary of ours is still refused."""
    out = copy_store(reference_store, tmp_path / "store")
    (out / "annotate_summary.json").unlink()  # killed while the summary was written: it is not there yet
    leftovers = [
        ".annotate_summary.k1ll3d.json.tmp",
        ".journal.k1ll3d.jsonl.tmp",
        ".manifest.k1ll3d.json.tmp",
        ".sam3d_annotate_source.k1ll3d.json.tmp",
    ]
    for name in leftovers:
        (out / name).write_text('{"cut')
    partial = out / ".dataset.partial-4242.tmp" / "meta"  # a conversion's folder, killed half-way
    partial.mkdir(parents=True)
    (partial / "info.json").write_text("{")
    (out / "frames" / "chunk-000" / ".episode_000001.k1ll3d.parquet.tmp").write_bytes(b"PAR1")
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    assert code == 0, output
    assert verify_code(out) == 0
    assert diff_stores(out, reference_store) == []  # the leftovers are gone, the summary is back

    (out / ".notes.k1ll3d.txt.tmp").write_text("mine")  # hidden and .tmp, but no temporary of a store file
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    assert code == 2 and ".notes.k1ll3d.txt.tmp" in output and "not a feature store's" in output


def test_temporary_names(tmp_path):
    from sam3d.schemas.fileio import atomic_path, temporary_of

    assert temporary_of(".journal.abc123.jsonl.tmp") == "journal"
    assert temporary_of(".dataset.partial-17.tmp") == "dataset"
    assert temporary_of(".dataset.old-17.tmp") == "dataset"
    for name in ("journal.jsonl", ".tmp", "journal.jsonl.tmp", ".hidden", "dataset"):
        assert temporary_of(name) is None, name
    with atomic_path(tmp_path / "annotate_summary.json") as tmp:  # the names atomic writes really use
        assert temporary_of(tmp.name) == "annotate_summary"
        tmp.write_text("{}")


def test_canonical_journal(tmp_path, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    ref = (out / "journal.jsonl").read_text()
    lines = ref.splitlines(keepends=True)
    # Shards finishing out of order, and a started line left by a killed attempt.
    scrambled = lines[4:6] + lines[0:1] + lines[0:2] + lines[2:4]
    (out / "journal.jsonl").write_text("".join(scrambled))
    with journal.journal_lock(out):
        assert journal.canonicalise(out, [0, 1, 2])
    assert (out / "journal.jsonl").read_text() == ref
    (out / "journal.jsonl").write_text("".join(lines[:4]))  # episode 2 not done: left alone
    with journal.journal_lock(out):
        assert not journal.canonicalise(out, [0, 1, 2])
    assert (out / "journal.jsonl").read_text() == "".join(lines[:4])


def test_overwrite_keeps_the_step_cache(tmp_path, small_dataset, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    cache_before = sorted(p.relative_to(out) for p in (out / "step_cache").rglob("*.json"))
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--overwrite")
    assert code == 0, output
    s = json.loads((out / "annotate_summary.json").read_text())
    # Same settings: everything cached but the teacher; the rebuilt store is the same store.
    assert s["run"]["cache_hits"] == {"subtasks": 3, "grounding": 3, "teacher": 0}
    assert s["calls"] == json.loads((reference_store / "annotate_summary.json").read_text())["calls"]
    assert sorted(p.relative_to(out) for p in (out / "step_cache").rglob("*.json")) == cache_before
    assert diff_stores(out, reference_store) == []


def test_bag_is_converted_once_and_annotated(tmp_path):
    from fixtures.bags import camera_topic, write_ros1_bag
    from sam3d.demo.sample import make_episode

    cam = "observation.images.front"
    eps = [make_episode(seed=i, n_frames=5, cameras={cam: (32, 40)}) for i in range(2)]
    bag = tmp_path / "run.bag"
    write_ros1_bag(bag, eps, encodings={cam: "rgb8"})
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        f'[[cameras]]\ntopic = "{camera_topic(cam, "rgb8")}"\nkey = "{cam}"\n[state]\ntopic = "/joint_states"\n'
        '[action]\ntopic = "/action"\n[instruction]\ntopic = "/instruction"\n'
        '[episodes]\nsplit = "marker"\nmarker_topic = "/instruction"\n'
    )
    out = tmp_path / "store"
    # A first attempt killed while it converted: its partial dataset is all it left.
    (out / ".dataset.partial-4242.tmp" / "videos").mkdir(parents=True)
    (out / ".dataset.partial-4242.tmp" / "videos" / "file-000.mp4").write_bytes(b"\0" * 1024)
    code, output = annotate(str(bag), "--out", str(out), "--preset", "tiny", "--mapping", str(mapping))
    assert code == 0, output
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    m = json.loads((out / "manifest.json").read_text())
    assert m["source"]["kind"] == "rosbag1" and m["source"]["dataset_root"] == "dataset"
    assert m["episodes"] == [0, 1] and verify_code(out) == 0
    info = (out / "dataset/meta/info.json").stat().st_mtime_ns
    # A rerun reuses the conversion (the store is complete: nothing to do).
    code, output = annotate(str(bag), "--out", str(out), "--preset", "tiny", "--mapping", str(mapping))
    assert code == 0, output
    assert "converting" not in output and (out / "dataset/meta/info.json").stat().st_mtime_ns == info
