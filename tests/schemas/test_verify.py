"""`sam3d verify` on a good store, an unfinished one, and each kind of corruption."""

import json
import shutil
import subprocess
import sys

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sam3d.schemas import layout
from sam3d.schemas.fileio import atomic_write, sha256_file
from sam3d.schemas.store import StoreReader, read_journal
from sam3d.schemas.verify import COMPLETE, CORRUPT, INCOMPLETE, verify_store


@pytest.fixture(scope="module")
def good_store(tmp_path_factory, synthetic_episodes):
    from fixtures.store import write_sample_store

    root = tmp_path_factory.mktemp("store") / "features"
    write_sample_store(root, "/nonexistent/dataset", synthetic_episodes[:2], dim=32)
    return root


@pytest.fixture
def store(good_store, tmp_path):
    root = tmp_path / "features"
    shutil.copytree(good_store, root)
    return root


def _rejournal(root, rel):
    """Rewrite the journal's sha256 of `rel` so that only the check under test can catch the change."""
    lines = (root / layout.JOURNAL).read_text().splitlines()
    out = []
    for line in lines:
        entry = json.loads(line)
        if rel in entry.get("files", {}):
            entry["files"][rel] = sha256_file(root / rel)
        out.append(json.dumps(entry))
    (root / layout.JOURNAL).write_text("\n".join(out) + "\n")


def _rewrite_rows(root, episode, change):
    rel = layout.episode_path("frames", episode)
    table = pq.read_table(root / rel)
    cols = table.to_pydict()
    change(cols)
    pq.write_table(pa.Table.from_pydict(cols, schema=table.schema), root / rel)
    _rejournal(root, rel)


def test_good_store_is_complete(store):
    report = verify_store(store)
    assert report.problems == [] and report.exit_code == COMPLETE
    assert report.episodes_done == report.episodes_planned == 2
    reader = StoreReader(store)
    assert report.rows == 2 * len(reader) and report.tokens > 0


def test_started_but_unfinished_episode_is_incomplete(store):
    # A run killed between an episode's `started` line and its `done` line.
    manifest = json.loads((store / layout.MANIFEST).read_text())
    manifest["episodes"] = [0, 1, 2]
    atomic_write(store / layout.MANIFEST, json.dumps(manifest).encode())
    with open(store / layout.JOURNAL, "a") as f:
        f.write(json.dumps({"event": "started", "episode_index": 2}) + "\n")
    (store / "frames/chunk-000/episode_000002.parquet.tmp").write_bytes(b"half")
    report = verify_store(store)
    assert report.exit_code == INCOMPLETE, report.problems
    assert any("episode 2 was started but not finished" in p.message for p in report.problems)


def test_planned_episode_not_started_is_incomplete(store):
    manifest = json.loads((store / layout.MANIFEST).read_text())
    manifest["episodes"] = [0, 1, 5]
    atomic_write(store / layout.MANIFEST, json.dumps(manifest).encode())
    report = verify_store(store)
    assert report.exit_code == INCOMPLETE
    assert "not annotated yet: 5" in report.problems[0].message


def test_cut_off_journal_line_is_incomplete(store):
    with open(store / layout.JOURNAL, "a") as f:
        f.write('{"event": "done", "episode_ind')
    entries, truncated = read_journal(store)
    assert truncated and len(entries) == 4
    assert verify_store(store).exit_code == INCOMPLETE


def test_missing_file_is_corrupt(store):
    rel = layout.episode_path("tokens", 1)
    (store / rel).unlink()
    report = verify_store(store)
    assert report.exit_code == CORRUPT
    assert report.problems[0].path.endswith(rel) and "missing" in report.problems[0].message


def test_offset_out_of_range_is_corrupt(store):
    def push_last_offset(cols):
        cols["token_offset"][-1] += 10_000

    _rewrite_rows(store, 0, push_last_offset)
    report = verify_store(store)
    assert report.exit_code == CORRUPT
    assert any("out of range" in p.message for p in report.problems), report.problems


def test_bitmap_count_mismatch_is_corrupt(store):
    def miscount(cols):
        i = next(i for i, c in enumerate(cols["token_count"]) if c > 0)
        cols["token_count"][i] -= 1

    _rewrite_rows(store, 1, miscount)
    report = verify_store(store)
    assert report.exit_code == CORRUPT
    assert any("but the bitmap has" in p.message for p in report.problems), report.problems


def test_wrong_format_version_is_corrupt(store):
    manifest = json.loads((store / layout.MANIFEST).read_text())
    manifest["format_version"] = "2.0"
    atomic_write(store / layout.MANIFEST, json.dumps(manifest).encode())
    report = verify_store(store)
    assert report.exit_code == CORRUPT
    assert "format version 2.0" in report.problems[0].message


def test_newer_minor_version_is_refused_older_accepted(store):
    from sam3d.schemas.version import FORMAT_VERSION, is_compatible

    major, minor = map(int, FORMAT_VERSION.split("."))
    assert is_compatible(f"{major}.{minor}") and not is_compatible(f"{major}.{minor + 1}")
    assert not is_compatible(f"{major + 1}.0")


def test_bad_checksum_is_corrupt(store):
    rel = layout.episode_path("tokens", 0)
    data = bytearray((store / rel).read_bytes())
    data[-1] ^= 0xFF  # flip bits in the last token value: the file still parses
    (store / rel).write_bytes(bytes(data))
    report = verify_store(store)
    assert report.exit_code == CORRUPT
    assert "sha256" in report.problems[0].message and report.problems[0].path.endswith(rel)


def test_cli_exit_codes_and_messages(store):
    ok = subprocess.run(
        [sys.executable, "-m", "sam3d.cli", "verify", str(store)], capture_output=True, text=True
    )
    assert ok.returncode == 0 and "complete" in ok.stdout
    (store / layout.episode_path("subtasks", 0)).unlink()
    bad = subprocess.run(
        [sys.executable, "-m", "sam3d.cli", "verify", str(store)], capture_output=True, text=True
    )
    assert bad.returncode == 1
    assert "episode_000000.json" in bad.stderr and "missing" in bad.stderr


def test_rejection_marks_and_the_edits_file_sha256_are_checked(store, tmp_path):
    """A store made with an edits file: marks matching the manifest's record verify 0; the edits file
    changed since it was applied is 3 (apply it again); marks that disagree with the record are corrupt."""
    from sam3d.schemas.fileio import sha256_bytes
    from sam3d.schemas.manifest import EditsRecord
    from sam3d.schemas.records import JournalEntry
    from sam3d.schemas.store import read_manifest

    edits = tmp_path / "store.edits.toml"
    edits.write_text('version = 1\n[episodes.1]\nstatus = "rejected"\nreason = "fails"\n')
    record = EditsRecord(path=str(edits), sha256=sha256_bytes(edits.read_bytes()), rejected=[1])
    m = read_manifest(store)
    (store / "manifest.json").write_text(m.model_copy(update={"edits": record}).to_json())
    journal = store / "journal.jsonl"
    with journal.open("a") as f:
        f.write(JournalEntry(event="rejected", episode_index=1).model_dump_json() + "\n")
    assert verify_store(store).exit_code == 0
    edits.write_text(edits.read_text() + 'note = "later"\n')
    report = verify_store(store)
    assert report.exit_code == 3 and "changed since it was applied" in str(report.problems[0])
    edits.unlink()  # the file is outside the store: gone (another machine), nothing to compare
    assert verify_store(store).exit_code == 0
    journal.write_text(
        "".join(line + "\n" for line in journal.read_text().splitlines() if "rejected" not in line)
    )
    report = verify_store(store)
    assert report.exit_code == 1 and "differ from the manifest's edits record" in str(report.problems[0])
