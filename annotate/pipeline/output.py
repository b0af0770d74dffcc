"""The output folder of `sam3d annotate` (`--out`): what it may hold besides the store, the checks before a
run writes into it, `--overwrite`'s clearing, undoing what a run that stopped on bad input added, and
opening the store writer (create, resume or extend).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from sam3d.annotate.pipeline import journal
from sam3d.annotate.pipeline.cache import DEFAULT_DIR as DEFAULT_CACHE_DIR
from sam3d.annotate.pipeline.dataset import CONVERSION_KEY
from sam3d.annotate.pipeline.summary import SUMMARY
from sam3d.errors import UserError
from sam3d.schemas import layout
from sam3d.schemas.fileio import atomic_write, temporary_of
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.store import StoreError, StoreWriter, read_manifest

# What an annotate run may find in its output folder besides the store's own files.
WORKING = {
    DEFAULT_CACHE_DIR,
    "annotate",
    "inspect",
    layout.DATASET_DIR,
    journal.LOCK_FILE,
    CONVERSION_KEY,
    SUMMARY,
}
STORE_FILES = {layout.MANIFEST, layout.JOURNAL, "subtasks", "frames", "tokens"}
# A run killed while it wrote one of those leaves a temporary of it (`temporary_of`): a resume accepts it.
OWN_STEMS = {Path(name).stem for name in WORKING | STORE_FILES}


class OutputError(UserError, ValueError):
    """The output folder cannot take this run (not a store, another run's settings); says what to do."""


def check_out(out: Path, overwrite: bool) -> None:
    """Refuse an `--out` this run cannot write into: a file, a folder holding foreign files, or store files
    without a manifest (unless `overwrite`)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a folder")
    if not out.exists():
        return
    names = {p.name for p in out.iterdir()}
    foreign = sorted(n for n in names - WORKING - STORE_FILES if temporary_of(n) not in OWN_STEMS)
    if foreign:
        raise OutputError(
            f"--out {out}: the folder holds files that are not a feature store's ({', '.join(foreign[:5])}"
            f"{' ...' if len(foreign) > 5 else ''}); give a new or empty folder, or an existing store"
        )
    if layout.MANIFEST not in names and names & (STORE_FILES - {layout.MANIFEST}) and not overwrite:
        raise OutputError(
            f"--out {out}: episode files or a journal without a manifest.json (a store whose manifest was "
            "deleted?); pass --overwrite to start it afresh"
        )


def clear_store(out: Path) -> None:
    """--overwrite: remove the store (journal first, so a kill part-way never leaves finished-looking
    episodes); the step cache and a converted dataset are kept and reused where their keys still match."""
    for name in (layout.JOURNAL, layout.MANIFEST, SUMMARY):
        (out / name).unlink(missing_ok=True)
    for name in ("subtasks", "frames", "tokens", "annotate"):
        shutil.rmtree(out / name, ignore_errors=True)


def open_writer(out: Path, manifest: Manifest) -> StoreWriter:
    """Create the store, or reopen it to resume. A store made for a different set of episodes but the same
    settings is extended (its planned episodes become the union); any other difference is an error."""
    path = out / layout.MANIFEST
    if path.exists():
        old = read_manifest(out)
        a, b = old.model_dump(mode="json"), manifest.model_dump(mode="json")
        same = ("created", "episodes", "edits")  # what a resume or an extension may change
        if {k: v for k, v in a.items() if k not in same} == {
            k: v for k, v in b.items() if k not in same
        } and old.episodes != manifest.episodes:
            merged = old.model_copy(update={"episodes": sorted(set(old.episodes) | set(manifest.episodes))})
            atomic_write(path, merged.to_json().encode())
        try:
            return StoreWriter.create(
                out, manifest.model_copy(update={"episodes": read_manifest(out).episodes})
            )
        except StoreError as e:
            raise OutputError(
                f"{e}. The store in --out was made with other settings: pass --overwrite to rebuild it "
                "(unchanged steps are reused from the step cache), or choose another --out"
            ) from None
    return StoreWriter.create(out, manifest)


def leave_as_found(out: Path, found: set[str] | None) -> None:
    """Undo what a run that stopped on bad input wrote, unless it got as far as a store (which then
    verifies incomplete, and resumes)."""
    if not out.is_dir() or (layout.MANIFEST not in (found or set()) and (out / layout.MANIFEST).exists()):
        return
    if found is None:
        shutil.rmtree(out, ignore_errors=True)
        return
    for p in out.iterdir():
        if p.name not in found and p.name in {journal.LOCK_FILE, CONVERSION_KEY, layout.DATASET_DIR}:
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        elif p.name not in found and temporary_of(p.name) == layout.DATASET_DIR and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)  # a conversion's temporary folder
