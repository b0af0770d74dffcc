"""`sam3d verify`: check a feature store against the contract.

Exit codes: 0 complete and consistent; 3 incomplete but consistent (a run that can be resumed:
planned episodes not done, an episode started but not finished, a journal line cut off by a kill);
1 corrupt (anything else: missing or altered files, offsets out of range, counts that disagree,
an unreadable manifest or a format version this code does not read).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from safetensors import safe_open

from sam3d.schemas import codec, layout
from sam3d.schemas.fileio import sha256_file
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.records import FRAME_ROWS_SCHEMA, EpisodeSubtasks, JournalEntry
from sam3d.schemas.store import StoreError, done_episodes, read_journal, read_manifest, rejected_episodes
from sam3d.schemas.version import IncompatibleStoreError

COMPLETE, CORRUPT, INCOMPLETE = 0, 1, 3


@dataclass
class Problem:
    path: str
    message: str
    corrupt: bool  # False: the store is merely unfinished

    def __str__(self) -> str:
        return f"{'CORRUPT' if self.corrupt else 'INCOMPLETE'} {self.path}: {self.message}"


@dataclass
class Report:
    root: Path
    problems: list[Problem] = field(default_factory=list)
    episodes_done: int = 0
    episodes_planned: int = 0
    rows: int = 0
    tokens: int = 0
    bytes_hashed: int = 0  # bytes whose sha256 was recomputed (0 with checksums=False: the quick mode)
    absent_episodes: list[int] = field(default_factory=list)  # the source's, absent when it was annotated

    @property
    def exit_code(self) -> int:
        if any(p.corrupt for p in self.problems):
            return CORRUPT
        return INCOMPLETE if self.problems else COMPLETE

    def add(self, path: Path | str, message: str, corrupt: bool = True) -> None:
        self.problems.append(Problem(str(path), message, corrupt))


def verify_store(
    root: str | Path, checksums: bool = True, progress: Callable[[int, int], None] | None = None
) -> Report:
    """Check every finished episode's files and the journal against the manifest. `checksums=False` is the
    quick mode: files present, their parquet and safetensors headers readable and consistent, no hashing.
    `progress(n, total)` is called after each finished episode."""
    root = Path(root)
    report = Report(root)
    try:
        manifest = read_manifest(root)
    except (StoreError, IncompatibleStoreError, ValueError, json.JSONDecodeError) as e:
        report.add(root / layout.MANIFEST, str(e))
        return report
    try:
        entries, truncated = read_journal(root)
    except StoreError as e:
        report.add(root / layout.JOURNAL, str(e))
        return report
    if truncated:
        report.add(
            root / layout.JOURNAL, "last line cut off (a run was killed while journalling)", corrupt=False
        )
    done = done_episodes(entries)
    planned = set(manifest.episodes)
    report.absent_episodes = list(manifest.source.absent_episodes)
    report.episodes_planned, report.episodes_done = len(planned), len(done)
    for e in sorted(set(done) - planned):
        report.add(root / layout.JOURNAL, f"episode {e} is journalled done but not planned in the manifest")
    started = {e.episode_index for e in entries if e.event == "started"}
    for e in sorted(started - set(done)):
        report.add(
            root / layout.episode_path("frames", e),
            f"episode {e} was started but not finished",
            corrupt=False,
        )
    missing = sorted(planned - set(done) - started)
    if missing:
        head = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        report.add(root, f"{len(missing)} planned episode(s) not annotated yet: {head}", corrupt=False)
    if (
        manifest.source.dataset_root == layout.DATASET_DIR
        and not (root / layout.DATASET_DIR / "meta" / "info.json").is_file()
    ):
        report.add(
            root / layout.DATASET_DIR,
            "the converted LeRobot dataset is missing (meta/info.json)",
            corrupt=not missing and not (started - set(done)),
        )
    _verify_edits(root, manifest, entries, report)
    for n, e in enumerate(sorted(set(done) & planned)):
        _verify_episode(root, manifest, done[e], report, checksums)
        if progress:
            progress(n + 1, len(done))
    return report


def _verify_edits(root: Path, m: Manifest, entries: list[JournalEntry], report: Report) -> None:
    """The journal's rejection marks against the manifest's edits record, and that record's sha256 against
    the edits file (when it is where it was applied from: it lives outside the store)."""
    marks, record = rejected_episodes(entries), m.edits
    if record is None:
        if marks:
            report.add(
                root / layout.JOURNAL, f"episodes {marks} marked rejected, the manifest records no edits"
            )
        return
    if marks != record.rejected:
        report.add(
            root / layout.JOURNAL,
            f"episodes marked rejected {marks} differ from the manifest's edits record {record.rejected}",
        )
    path = Path(record.path)
    if path.is_file() and sha256_file(path) != record.sha256:
        report.add(
            path,
            "the edits file changed since it was applied (sha256 differs from the manifest's); apply it with "
            f"`sam3d annotate ... --out {root} --edits {path}`",
            corrupt=False,
        )


def _verify_episode(root: Path, m: Manifest, entry: JournalEntry, report: Report, checksums: bool) -> None:
    ep = entry.episode_index
    expected = layout.episode_files(ep)
    for kind, rel in expected.items():
        if rel not in entry.files:
            report.add(root / rel, f"episode {ep}: {kind} file not listed in the journal")
    paths = {kind: root / rel for kind, rel in expected.items()}
    absent = [k for k, p in paths.items() if not p.is_file()]
    for k in absent:
        report.add(paths[k], f"episode {ep}: {k} file is missing")
    if absent:
        return
    if checksums:
        for kind, rel in expected.items():
            report.bytes_hashed += paths[kind].stat().st_size
            if rel in entry.files and sha256_file(paths[kind]) != entry.files[rel]:
                report.add(
                    paths[kind], f"episode {ep}: sha256 differs from the journal (file changed after writing)"
                )
                return
    try:
        sub = EpisodeSubtasks.model_validate_json(paths["subtasks"].read_text())
    except ValueError as e:
        report.add(paths["subtasks"], f"episode {ep}: invalid subtasks: {e}")
        return
    if sub.episode_index != ep or sub.length != entry.frames:
        report.add(
            paths["subtasks"],
            f"episode {ep}: subtasks say episode {sub.episode_index}, length {sub.length}; "
            f"journal says {entry.frames} frames",
        )
    try:
        table = pq.read_table(paths["frames"])
    except Exception as e:  # noqa: BLE001 - any parquet failure is corruption of this file
        report.add(paths["frames"], f"episode {ep}: unreadable parquet: {e}")
        return
    if not table.schema.equals(FRAME_ROWS_SCHEMA):
        report.add(paths["frames"], f"episode {ep}: columns differ from the contract: {table.schema}")
        return
    try:
        with safe_open(paths["tokens"], framework="numpy") as f:
            names = set(f.keys())
            tok_shape = f.get_slice("tokens").get_shape() if "tokens" in names else None
            tok_dtype = f.get_slice("tokens").get_dtype() if "tokens" in names else None
            scale_shape = f.get_slice("scales").get_shape() if "scales" in names else None
    except Exception as e:  # noqa: BLE001
        report.add(paths["tokens"], f"episode {ep}: unreadable token pack: {e}")
        return
    spec = m.token_pack
    want_dtype = {"float16": "F16", "float32": "F32", "int8": "I8"}[spec.dtype]
    if tok_shape is None or len(tok_shape) != 2 or tok_shape[1] != m.teacher.dim or tok_dtype != want_dtype:
        report.add(
            paths["tokens"],
            f"episode {ep}: tokens {tok_dtype} {tok_shape}, manifest wants {want_dtype} K x {m.teacher.dim}",
        )
        return
    n_pack = tok_shape[0]
    if spec.per_token_scale and scale_shape != [n_pack]:
        report.add(
            paths["tokens"], f"episode {ep}: int8 pack needs scales of shape [{n_pack}], has {scale_shape}"
        )
    n_cam, n_tok = len(m.cameras), m.student_grid.tokens_per_camera
    cols = table.to_pydict()
    rows = table.num_rows
    report.rows += rows
    report.tokens += n_pack
    if rows != entry.rows or rows != sub.length * n_cam:
        report.add(
            paths["frames"],
            f"episode {ep}: {rows} rows; journal says {entry.rows}, "
            f"{sub.length} frames x {n_cam} cameras make {sub.length * n_cam}",
        )
        return
    if n_pack != entry.tokens:
        report.add(paths["tokens"], f"episode {ep}: pack holds {n_pack} tokens, journal says {entry.tokens}")
    offsets = np.asarray(cols["token_offset"], np.int64)
    counts = np.asarray(cols["token_count"], np.int64)
    first_index = cols["index"][0]
    for i in range(rows):
        frame, cam = divmod(i, n_cam)
        where = f"episode {ep} frame {cols['frame_index'][i]} camera {cols['camera'][i]} (row {i})"
        if (
            cols["episode_index"][i] != ep
            or cols["frame_index"][i] != frame
            or cols["camera"][i] != m.cameras[cam]
        ):
            report.add(paths["frames"], f"{where}: out of (frame, camera) order")
            return
        if cols["index"][i] != first_index + frame:
            report.add(paths["frames"], f"{where}: global index {cols['index'][i]} not consecutive")
            return
        bits = cols["token_mask"][i]
        if len(bits) != (n_tok + 7) // 8:
            report.add(
                paths["frames"], f"{where}: token mask of {len(bits)} bytes, grid needs {(n_tok + 7) // 8}"
            )
            return
        if codec.bitmap_popcount(bits) != counts[i]:
            report.add(
                paths["frames"],
                f"{where}: token_count {counts[i]} but the bitmap has "
                f"{codec.bitmap_popcount(bits)} object tokens",
            )
            return
        if offsets[i] < 0 or offsets[i] + counts[i] > n_pack:
            report.add(
                paths["frames"],
                f"{where}: tokens [{offsets[i]}, {offsets[i] + counts[i]}) out of range of "
                f"the pack's {n_pack}",
            )
            return
        if i and offsets[i] != offsets[i - 1] + counts[i - 1]:
            report.add(
                paths["frames"], f"{where}: token_offset {offsets[i]} does not follow the previous row"
            )
            return
        if not cols["has_target"][i] and counts[i]:
            report.add(paths["frames"], f"{where}: has no target but {counts[i]} object tokens")
            return
        if cols["has_target"][i] and not counts[i] and m.token_mask.fallback != "none":
            # The small-object fallback (schemas.grid.token_cells) gives every non-empty mask a token;
            # format-1.0 stores (fallback "none") may hold such rows.
            report.add(paths["frames"], f"{where}: has a target but an empty token mask")
            return
        s = cols["subtask_index"][i]
        if not 0 <= s < len(sub.subtasks) or sub.subtask_of_frame(frame) != s:
            report.add(
                paths["frames"], f"{where}: subtask_index {s} disagrees with the episode's subtask spans"
            )
            return
        h, w, rle = cols["mask_height"][i], cols["mask_width"][i], cols["mask_rle"][i]
        if rle and sum(rle) != h * w:
            report.add(paths["frames"], f"{where}: mask RLE covers {sum(rle)} pixels, mask is {h}x{w}")
            return
    if rows and offsets[-1] + counts[-1] != n_pack:
        report.add(
            paths["tokens"],
            f"episode {ep}: rows cover {offsets[-1] + counts[-1]} tokens, pack holds {n_pack}",
        )


def short_episodes(episodes: list[int], n: int = 10) -> str:
    return ", ".join(map(str, episodes[:n])) + (f" ... ({len(episodes)} in all)" if len(episodes) > n else "")
