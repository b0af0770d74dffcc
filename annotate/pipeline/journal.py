"""The store's journal with several writers and after kills.

`sam3d.schemas.store.StoreWriter` appends one line per event with a single `write` on an `O_APPEND` descriptor.
Around it this module adds what a resumable, sharded run needs:

- an exclusive `flock` on `DIR/journal.lock` held for every journal change, so `--shard` processes (and
  the rewrites below) never interleave (needs a filesystem with working `flock`: local disks, Lustre/GPFS
  mounted with flock, NFSv4);
- `repair`: a run killed mid-append can leave a last line without its newline; appending after it would
  glue two entries into one unreadable line, so the cut-off line is dropped first (it is a `started` or
  a `done` whose files a rerun rewrites identically);
- `canonicalise`: once every planned episode is done, the journal is rewritten as one `started` + `done`
  pair per episode in episode order. That is exactly what an uninterrupted local run writes, so a store
  finished after kills, by shards in any order or by Ray workers is byte-identical to it; then one
  `rejected` line per episode an edits file rejects.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sam3d.schemas import layout
from sam3d.schemas.fileio import atomic_write, file_lock
from sam3d.schemas.records import JournalEntry
from sam3d.schemas.store import done_episodes, read_journal, rejected_episodes, repair_journal

LOCK_FILE = "journal.lock"


@contextmanager
def journal_lock(root: str | Path) -> Iterator[None]:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with file_lock(root / LOCK_FILE):
        yield


def _write(root: Path, entries: list[JournalEntry]) -> None:
    atomic_write(root / layout.JOURNAL, b"".join((e.model_dump_json() + "\n").encode() for e in entries))


def repair(root: str | Path) -> bool:
    """Drop a cut-off last line (call under `journal_lock`). Returns whether anything was dropped."""
    return repair_journal(root)


def canonicalise(root: str | Path, planned: list[int], rejected: list[int] | None = None) -> bool:
    """If every planned episode is done, rewrite the journal canonically (call under `journal_lock`), the
    `rejected` marks last (None: the ones it has). Returns whether the store is complete."""
    root = Path(root)
    entries, _ = read_journal(root)
    done = done_episodes(entries)
    if not set(planned) <= set(done):
        return False
    canonical = []
    for e in sorted(done):
        canonical += [JournalEntry(event="started", episode_index=e), done[e]]
    marks = rejected_episodes(entries) if rejected is None else sorted(rejected)
    canonical += [JournalEntry(event="rejected", episode_index=e) for e in marks]
    if canonical != entries:
        _write(root, canonical)
    return True
