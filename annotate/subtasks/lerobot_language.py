"""Subtasks in LeRobot 0.6's language columns, written and read with lerobot's own annotation tools.

A subtask becomes one `language_persistent` row `{role: "assistant", content: text, style: "subtask",
timestamp: <its first frame's timestamp>}`, broadcast on every frame of the episode, exactly as
`lerobot-annotate` writes them; `lerobot.datasets.language_render.active_at(t, style="subtask")` then
names the subtask of any frame. Rows of other styles (plan, memory, events) already in the dataset are
kept. The rewrite goes through lerobot's `LanguageColumnsWriter` (atomic per shard) after its
`StagingValidator` passed, and `meta/info.json` advertises the two language features.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.errors import UserError
from sam3d.schemas.fileio import atomic_write
from sam3d.schemas.records import EpisodeSubtasks


class LanguageWriteError(UserError, ValueError):
    """The subtasks do not fit the dataset (unknown episode, wrong length) or lerobot's validator refused them."""


@dataclass(frozen=True)
class LanguageSpan:
    """A subtask span read from a dataset's `language_persistent` subtask rows (frames inclusive)."""

    start: int
    end: int
    text: str
    kind: str = "subtask"


def subtask_rows(record: EpisodeSubtasks, frame_timestamps: list[float]) -> list[dict[str, Any]]:
    """The persistent `subtask` rows of one episode, stamped at each subtask's first frame."""
    return [
        {
            "role": "assistant",
            "content": s.text,
            "style": "subtask",
            "timestamp": float(frame_timestamps[s.start_frame]),
            "camera": None,
            "tool_calls": None,
        }
        for s in record.subtasks
    ]


def _existing_language(path: Path) -> tuple[list[Any] | None, list[Any] | None]:
    import pyarrow.parquet as pq
    from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT

    names = pq.read_schema(path).names
    cols = [c for c in (LANGUAGE_PERSISTENT, LANGUAGE_EVENTS) if c in names]
    if not cols:
        return None, None
    table = pq.read_table(path, columns=cols)
    get = lambda c: table.column(c).to_pylist() if c in cols else None  # noqa: E731
    return get(LANGUAGE_PERSISTENT), get(LANGUAGE_EVENTS)


def write_lerobot_language(root: str | Path, episodes: Iterable[EpisodeSubtasks]) -> list[Path]:
    """Write `episodes`' subtasks into the LeRobot v3 dataset at `root` (in place); returns the rewritten
    data shards. Existing subtask rows of those episodes are replaced; every other row is kept."""
    from lerobot.annotations.steerable_pipeline.reader import iter_episodes
    from lerobot.annotations.steerable_pipeline.staging import EpisodeStaging
    from lerobot.annotations.steerable_pipeline.validator import StagingValidator
    from lerobot.annotations.steerable_pipeline.writer import LanguageColumnsWriter
    from lerobot.datasets.io_utils import load_info
    from lerobot.datasets.language import language_feature_info

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise LanguageWriteError(f"{root} is not a LeRobot v3 dataset (no meta/info.json)")
    by_ep = {}
    for e in episodes:
        if e.episode_index in by_ep:
            raise LanguageWriteError(f"episode {e.episode_index} given twice")
        by_ep[e.episode_index] = e
    records = list(iter_episodes(root))
    known = {r.episode_index: r for r in records}
    missing = sorted(set(by_ep) - set(known))
    if missing:
        raise LanguageWriteError(f"{root}: no episode(s) {missing} in the dataset (it has {len(known)})")
    for ep, rec in by_ep.items():
        if rec.length != known[ep].row_count:
            raise LanguageWriteError(
                f"{root}: episode {ep} has {known[ep].row_count} frames but its subtasks cover {rec.length}"
            )
    touched = {known[ep].data_path for ep in by_ep}
    # Every episode of a rewritten shard is staged (the writer rebuilds whole shards): untouched ones
    # with exactly the rows they had.
    records = [r for r in records if r.data_path in touched]
    existing = {p: _existing_language(p) for p in touched}
    with tempfile.TemporaryDirectory(prefix="sam3d-language-") as staging_dir:
        staging = Path(staging_dir)
        for r in records:
            persistent_col, events_col = existing[r.data_path]
            lo, hi = r.row_offset, r.row_offset + r.row_count
            kept = [dict(row) for row in (persistent_col[lo] if persistent_col else None) or []]
            if r.episode_index in by_ep:
                kept = [row for row in kept if row.get("style") != "subtask"]
                kept += subtask_rows(by_ep[r.episode_index], list(r.frame_timestamps))
            events = []
            for i, ts in zip(range(lo, hi), r.frame_timestamps, strict=True):
                for row in (events_col[i] if events_col else None) or []:
                    events.append({**row, "timestamp": float(ts)})
            st = EpisodeStaging(staging, r.episode_index)
            st.write("plan", kept)
            if events:
                st.write("interjections", events)
        report = StagingValidator().validate(records, staging)
        if not report.ok:
            raise LanguageWriteError(
                f"{root}: lerobot's validator refused the rows: " + "; ".join(report.errors[:5])
            )
        written = LanguageColumnsWriter(drop_existing_subtask_index=False).write_all(records, staging, root)
    info_path = root / "meta" / "info.json"
    info = load_info(root)
    features = {**info.features, **language_feature_info()}
    if features != info.features:
        info.features = features
        atomic_write(info_path, json.dumps(info.to_dict(), indent=4, ensure_ascii=False))
    return written


def read_lerobot_subtask_spans(root: str | Path) -> dict[int, list[LanguageSpan]]:
    """Per episode, the subtask spans of its `language_persistent` rows (episodes without any are absent).
    A span ends where the next begins; the last ends at the episode's last frame."""
    from lerobot.annotations.steerable_pipeline.reader import iter_episodes

    out: dict[int, list[LanguageSpan]] = {}
    cache: dict[Path, list[Any] | None] = {}
    for r in iter_episodes(Path(root)):
        if r.data_path not in cache:
            cache[r.data_path] = _existing_language(r.data_path)[0]
        col = cache[r.data_path]
        rows = [row for row in ((col[r.row_offset] if col else None) or []) if row.get("style") == "subtask"]
        if not rows:
            continue
        ts = np.asarray(r.frame_timestamps, dtype=np.float64)
        starts = sorted(
            (int(np.abs(ts - float(row["timestamp"])).argmin()), row.get("content") or "") for row in rows
        )
        spans = []
        for k, (start, text) in enumerate(starts):
            end = starts[k + 1][0] - 1 if k + 1 < len(starts) else r.row_count - 1
            spans.append(LanguageSpan(start, max(start, end), text))
        out[r.episode_index] = spans
    return out


def read_lerobot_episodes(root: str | Path, use_dataset_spans: bool = True) -> Iterator[Any]:
    """The step's inputs from a LeRobot v3 dataset's parquet alone (no video decoding): per episode its
    instruction, `observation.state`, `action`, their names and any subtask spans already in the data."""
    import pyarrow.parquet as pq
    from lerobot.annotations.steerable_pipeline.reader import iter_episodes
    from lerobot.datasets.io_utils import load_info

    from sam3d.annotate.subtasks.step import EpisodeInput

    root = Path(root)
    info = load_info(root)

    def names(key: str) -> tuple[str, ...] | None:
        n = (info.features.get(key) or {}).get("names")
        if isinstance(n, dict):  # {"motors": [...]} form
            n = next(iter(n.values()), None)
        return tuple(map(str, n)) if isinstance(n, list) else None

    spans = read_lerobot_subtask_spans(root) if use_dataset_spans else {}
    tables: dict[Path, Any] = {}
    for r in iter_episodes(root):
        if r.data_path not in tables:
            cols = [c for c in ("observation.state", "action") if c in pq.read_schema(r.data_path).names]
            tables = {r.data_path: pq.read_table(r.data_path, columns=cols)}  # one shard in memory at a time
        t = tables[r.data_path].slice(r.row_offset, r.row_count)

        def arr(c: str, t=t) -> np.ndarray | None:
            return np.asarray(t.column(c).to_pylist(), np.float32) if c in t.column_names else None

        yield EpisodeInput(
            episode_index=r.episode_index,
            instruction=r.episode_task,
            state=arr("observation.state"),
            action=arr("action"),
            length=r.row_count,
            spans=tuple(spans.get(r.episode_index, ())),
            state_names=names("observation.state"),
            action_names=names("action"),
        )
