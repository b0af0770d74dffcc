"""`sam3d annotate --edits FILE`: what an edits file changes in a run.

`plan_edits` reads and checks the file against the run's episodes before anything is written, and says
which finished episodes re-run and why: those whose supervision edits (subtasks, boundaries, targets)
differ from the ones the store was made with (`Manifest.edits.supervision`). A rejection or a note
recomputes nothing: only the journal's and the manifest's marks change. `revise` is what the pipeline
does to an edited episode's subtasks, after the subtasks step (whose cached output is reused) and
before grounding: a moved boundary or a changed target then misses the grounding cache for that episode
alone, and new subtasks re-run the frame assignment; every other episode comes from the step cache.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.review.edits import Edits, EpisodeEdit, check_episodes, load
from sam3d.schemas.fileio import sha256_bytes
from sam3d.schemas.manifest import EditsRecord
from sam3d.schemas.records import EpisodeSubtasks, Subtask

REVIEW = "review"  # the backend of reviewer-given subtasks, and the evidence of a reviewer's boundary


def revise(step, episode: Any, auto: EpisodeSubtasks, edit: EpisodeEdit) -> EpisodeSubtasks:
    """`auto` (the subtasks step's output) with the edit applied: its subtasks assigned to the frames as
    the step assigns its own, then its boundaries, then its targets."""
    sub = auto if edit.subtasks is None else step.with_subtasks(episode, edit.subtasks, REVIEW)
    items = [s.model_dump() for s in sub.subtasks]
    evidence = list(sub.boundaries) if sub.boundaries is not None else None
    notes = [sub.note] if sub.note else []
    if edit.boundaries is not None:
        starts = [0, *edit.boundaries]
        ends = [b - 1 for b in edit.boundaries] + [sub.length - 1]
        for item, a, b in zip(items, starts, ends, strict=True):
            item["start_frame"], item["end_frame"] = a, b
        evidence = [REVIEW] * len(edit.boundaries)
        notes.append(f"boundaries set in review: {list(edit.boundaries)}")
    for k, text in edit.targets.items():
        items[k]["target"] = text
    if edit.targets:
        notes.append(f"targets set in review: subtask(s) {', '.join(map(str, edit.targets))}")
    return EpisodeSubtasks.model_validate(
        sub.model_dump()
        | {
            "subtasks": [Subtask(**i).model_dump() for i in items],
            "boundaries": evidence,
            "note": "; ".join(notes) or None,
        }
    )


def reasons(edit: EpisodeEdit | None, before: EpisodeSubtasks | None) -> list[str]:
    """Why an episode re-runs, in words, against its subtasks in the store (`before`, when it has them)."""
    if edit is None or edit.supervision is None:
        return ["its edits were removed: back to the automatic subtasks"]
    out = []
    if edit.subtasks is not None:
        out.append(f"subtasks replaced ({len(edit.subtasks)} given): from the subtasks step on")
    if edit.boundaries is not None:
        was = [s.start_frame for s in before.subtasks[1:]] if before is not None else None
        moved = f"{was} -> {list(edit.boundaries)}" if was is not None else str(list(edit.boundaries))
        out.append(f"boundaries {moved}: from grounding on")
    for k, text in edit.targets.items():
        was = before.subtasks[k].target if before is not None and k < len(before.subtasks) else None
        out.append(f"target of subtask {k} {was!r} -> {text!r}: from grounding on")
    return out


@dataclass(frozen=True)
class EditPlan:
    path: Path
    edits: Edits
    sha256: str
    rerun: dict[int, list[str]] = field(default_factory=dict)  # finished episodes that re-run -> why
    marked: dict[int, str] = field(default_factory=dict)  # episode -> its new mark ("rejected", "accepted")
    ran: dict[int, dict[str, int]] = field(default_factory=dict)  # re-run episode -> model calls it took

    def reviser(self, step):
        """The annotator's hook (`EpisodeAnnotator.revise`) applying these edits to an episode's subtasks."""

        def apply(episode, auto):
            edit = self.edits.episodes.get(int(episode.episode_index))
            return None if edit is None or edit.supervision is None else revise(step, episode, auto, edit)

        return apply

    def previous(self, store: Path):
        """The annotator's hook (`EpisodeAnnotator.previous`): an episode this plan re-runs, as the store
        has it before (its subtasks, rows and targets), so the steps keep what its edit left unchanged.
        int8 targets are not reused (requantising them is not exact)."""
        import numpy as np

        from sam3d.annotate.pipeline.step import Previous
        from sam3d.schemas.store import StoreReader

        opened: list[StoreReader] = []

        def get(e: int) -> Previous | None:
            if e not in self.rerun:
                return None
            if not opened:
                opened.append(StoreReader(store))
            reader = opened[0]
            if e not in reader.done:
                return None
            rows = reader.rows(e).to_pylist()
            tokens = None
            if reader.manifest.token_pack.dtype != "int8":
                n_cam = len(reader.cameras)
                _, flat = reader.lookup([r["index"] for r in rows[::n_cam]])  # rows' order: frame, camera
                ends = np.cumsum([r["token_count"] for r in rows])
                tokens = [flat[end - r["token_count"] : end] for r, end in zip(rows, ends, strict=True)]
            return Previous(reader.subtasks(e), rows, tokens)

        return get

    def record(self) -> EditsRecord:
        return EditsRecord(
            path=str(self.path),
            sha256=self.sha256,
            rejected=self.edits.rejected,
            supervision=self.edits.supervision(),
        )

    def lines(self, frames: dict[int, int]) -> list[str]:
        """The run summary's lines on the edits (`frames`: episode -> frames)."""
        out = [
            f"edits {self.path}: {len(self.rerun)} episode(s) recomputed "
            f"({sum(frames.get(e, 0) for e in self.rerun)} frames), {len(self.edits.rejected)} rejected"
        ]
        for e, why in sorted(self.rerun.items()):
            out.append(f"  episode {e}: {'; '.join(why)}")
            if e in self.ran:
                r = self.ran[e]
                out.append(
                    f"    ran: detector {r.get('detector', 0)} frames, segmenter {r.get('segmenter', 0)}, teacher "
                    f"{r.get('teacher', 0)} of {r['camera_frames']} camera-frames (the rest kept as they were)"
                )
        out += [f"  episode {e}: {m} (recomputes nothing)" for e, m in sorted(self.marked.items())]
        return out


def changed(edits: Edits, old: EditsRecord | None) -> list[int]:
    """Episodes whose supervision edits differ from the ones the store was made with (`old`)."""
    before, now = (old.supervision if old is not None else {}), edits.supervision()
    return sorted(e for e in set(before) | set(now) if before.get(e) != now.get(e))


def plan_for_run(cfg, out: Path, view, selection: list[int], step) -> EditPlan:
    """`sam3d annotate --edits`'s plan: the run's episodes and the store's planned ones, what the store in
    `out` has done and the edits it was made with (none with --overwrite)."""
    from sam3d.annotate.pipeline.config import ConfigError
    from sam3d.schemas import layout
    from sam3d.schemas.store import StoreError, done_episodes, read_journal, read_manifest

    if cfg.executor != "local":
        raise ConfigError("--edits: applied by the local executor only (drop --executor ray)")
    old = None
    if (out / layout.MANIFEST).exists() and not cfg.overwrite:
        with contextlib.suppress(StoreError, ValueError):
            old = read_manifest(out)
    done = set(done_episodes(read_journal(out)[0])) if old is not None else set()
    episodes = sorted(set(selection) | set(old.episodes if old is not None else ()))
    return plan_edits(Path(cfg.edits), view, episodes, out, step, done, old.edits if old else None)


def plan_edits(path: Path, view, episodes: list[int], store: Path, step, done: set[int], old) -> EditPlan:
    """Read and check `path` against `episodes` (the run's, and the store's planned ones), before anything
    is written; `old`: the store's `Manifest.edits` (None: none applied yet). `step`: the subtasks step,
    which gives the subtask count an edit's boundaries and targets must fit."""
    edits, data = load(path)
    where = f"--edits {path}"
    lengths = {e: view.episodes[e].length for e in episodes if e in view.episodes}
    need = [e for e, ed in edits.episodes.items() if e in lengths and ed.subtasks is None]
    need = [e for e in need if edits.episodes[e].boundaries is not None or edits.episodes[e].targets]
    counts = {ep.episode_index: len(step.subtasks(ep).subtasks) for ep in view.episodes_of(need)}
    check_episodes(edits, lengths, counts, where)
    rerun = {
        e: reasons(edits.episodes.get(e), _stored_subtasks(store, e))
        for e in changed(edits, old)
        if e in done
    }
    was_rejected = set(old.rejected if old is not None else [])
    marked = {e: "rejected" for e in edits.rejected if e not in was_rejected}
    marked |= {e: "no longer rejected" for e in was_rejected - set(edits.rejected)}
    return EditPlan(path.resolve(), edits, sha256_bytes(data), rerun, marked)


def _stored_subtasks(store: Path, episode: int) -> EpisodeSubtasks | None:
    from sam3d.schemas import layout

    p = store / layout.episode_path("subtasks", episode)
    try:
        return EpisodeSubtasks.model_validate_json(p.read_text())
    except (OSError, ValueError):
        return None
