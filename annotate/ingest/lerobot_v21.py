"""`sam3d ingest convert` on a LeRobot v2.1 folder: a v3.0 copy made by lerobot's own converter
(`lerobot.scripts.convert_dataset_v21_to_v30.convert_dataset`), of the episodes that are present.

lerobot's converter reads a whole v2.1 folder and stops on a partial one (`Number of episodes is not the
same ({100, 93})`): it pairs episodes.jsonl, episodes_stats.jsonl, the data files and each camera's
videos by position. So the converter is run on a *view* of the folder holding only the present episodes,
renumbered 0..K-1 as a complete v2.1 dataset of K episodes would be: its metadata filtered, each data file
rewritten with the new episode and global indices, each video linked under its new name. The converter
then writes v3.0 exactly as it would for a complete download; `meta/sam3d_ingest.json` records which
source episode each one was and which were absent.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.lerobot_local import read_info, short_list
from sam3d.schemas.fileio import TMP_SUFFIX, atomic_write_json, replace_dir

REPORT_NAME = "sam3d_ingest.json"
V21 = "v2.1"


def is_v2(path: str | Path) -> bool:
    p = Path(path)
    try:
        return p.is_dir() and str(read_info(p).get("codebase_version", "")).startswith("v2")
    except IngestError:
        return False


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise IngestError(f"v2.1 metadata file missing: {path.name}", file=path)
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as err:
        raise IngestError(f"cannot read {path.name} ({err})", file=path) from None


def present_episodes(root: Path, info: dict) -> tuple[list[dict], dict[int, str]]:
    """-> (episodes.jsonl rows of the present episodes, absent episode -> why)."""
    chunks = int(info.get("chunks_size") or 1000)
    videos = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    stats = {int(r["episode_index"]) for r in _jsonl(root / "meta" / "episodes_stats.jsonl")}
    present, absent = [], {}
    for row in sorted(_jsonl(root / "meta" / "episodes.jsonl"), key=lambda r: int(r["episode_index"])):
        ep = int(row["episode_index"])
        where = {"episode_chunk": ep // chunks, "episode_index": ep}
        data = root / info["data_path"].format(**where)
        missing = None if data.is_file() else f"data file missing: {data}"
        for key in videos if missing is None else ():
            path = root / info["video_path"].format(video_key=key, **where)
            if not path.is_file():
                missing = f"video file missing: {path} (camera {key})"
                break
        if missing is None and ep not in stats:
            missing = "no line in meta/episodes_stats.jsonl"
        if missing is None:
            present.append(row)
        else:
            absent[ep] = missing
    return present, absent


def convert_v21(src: Path, out: Path, overwrite: bool = False) -> dict:
    """A v3.0 copy of the v2.1 dataset `src` (its present episodes) at `out`; returns the report written
    to `out/meta/sam3d_ingest.json`. Atomic: built beside `out`, renamed into place when complete."""
    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset

    src, out = Path(src).resolve(), Path(out)
    info = read_info(src)
    version = str(info.get("codebase_version"))
    if version != V21:
        raise IngestError(
            f"this is a LeRobot {version} dataset: lerobot's converter reads v2.1 only (it refuses "
            f"{version}); convert it to v2.1 with the lerobot release that reads it first",
            file=src,
        )
    if out.exists() and not overwrite:
        raise IngestError("output exists (pass --overwrite to replace it)", file=out)
    present, absent = present_episodes(src, info)
    if not present:
        first = min(absent) if absent else None
        why = f": episode {first}: {absent[first]}" if absent else ""
        raise IngestError(f"no episode of the v2.1 copy is complete{why}", file=src)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f".{out.name}.v21-{os.getpid()}{TMP_SUFFIX}"
    shutil.rmtree(work, ignore_errors=True)
    view = work / out.name
    try:
        _write_view(src, view, info, present)
        # lerobot's converter, as its CLI runs it on a local folder: it swaps the folder for its v3.0 copy.
        convert_dataset(repo_id=f"local/{out.name}", root=view, push_to_hub=False)
        report = {
            "source": {"origin": str(src), "type": "LeRobot v2.1", "converter": convert_dataset.__module__},
            "episodes": [
                {"episode_index": i, "source_episode": int(r["episode_index"]), "length": int(r["length"])}
                for i, r in enumerate(present)
            ],
            "absent": [{"episode_index": e, "reason": why} for e, why in sorted(absent.items())],
        }
        atomic_write_json(view / "meta" / REPORT_NAME, report)
        replace_dir(view, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return report


def _write_view(src: Path, view: Path, info: dict, present: list[dict]) -> None:
    """`src` as a complete v2.1 dataset of its present episodes, renumbered 0..K-1."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    chunks = int(info.get("chunks_size") or 1000)
    videos = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    (view / "meta").mkdir(parents=True)
    stats = {int(r["episode_index"]): r for r in _jsonl(src / "meta" / "episodes_stats.jsonl")}
    start = 0
    rows, stat_rows = [], []
    for new, row in enumerate(present):
        old = int(row["episode_index"])
        was = {"episode_chunk": old // chunks, "episode_index": old}
        now = {"episode_chunk": new // chunks, "episode_index": new}
        table = pq.read_table(src / info["data_path"].format(**was))
        n = table.num_rows
        for name, values in (("episode_index", [new] * n), ("index", list(range(start, start + n)))):
            if name in table.column_names:
                i = table.column_names.index(name)
                table = table.set_column(i, name, pa.array(values, table.schema.field(name).type))
        data = view / info["data_path"].format(**now)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data)
        for key in videos:
            link = view / info["video_path"].format(video_key=key, **now)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(src / info["video_path"].format(video_key=key, **was))
        rows.append({**row, "episode_index": new})
        stat_rows.append({**stats[old], "episode_index": new})
        start += n
    for name, items in (("episodes.jsonl", rows), ("episodes_stats.jsonl", stat_rows)):
        (view / "meta" / name).write_text("".join(json.dumps(r) + "\n" for r in items))
    shutil.copy2(src / "meta" / "tasks.jsonl", view / "meta" / "tasks.jsonl")
    k = len(present)
    view_info = dict(info)
    view_info.update(
        total_episodes=k,
        total_frames=start,
        total_videos=k * len(videos),
        total_chunks=(k - 1) // chunks + 1,
        splits={"train": f"0:{k}"},
    )
    (view / "meta" / "info.json").write_text(json.dumps(view_info, indent=4))


def summary_line(report: dict, out: Path) -> str:
    absent = [a["episode_index"] for a in report["absent"]]
    return (
        f"wrote a LeRobot v3.0 copy of {len(report['episodes'])} episode(s) to {out} with lerobot's converter"
        + (f"; {len(absent)} episode(s) absent from the v2.1 copy: {short_list(absent)}" if absent else "")
        + f"; source episodes in {out / 'meta' / REPORT_NAME}"
    )
