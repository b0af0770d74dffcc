"""A local LeRobot folder checked before lerobot opens it, so that lerobot never goes to the network for a
local path and a broken copy gets a message naming the missing or unreadable file.

* `offline()`: `HF_HUB_OFFLINE` for the duration of a block (lerobot fetches missing files from the hub
  otherwise, even for a `root=` folder).
* `check_folder(root)`: meta/info.json is LeRobot's (else "not a LeRobot dataset"), its version is v3.0 (a
  v2.x folder is pointed at `sam3d ingest convert`), and the v3 metadata files are there.
* `absent_episodes(meta)`: the episodes of a partial copy (an interrupted download, or
  `LeRobotDataset(..., episodes=[...])`) whose data or video files are not on disk, each with its file.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from sam3d.annotate.ingest.base import IngestError

V3_META = ("meta/tasks.parquet", "meta/episodes")


@contextlib.contextmanager
def offline() -> Iterator[None]:
    """The hub offline while the block runs: the environment variable for libraries imported later, the
    flag huggingface_hub has read already for those imported before."""
    old = os.environ.get("HF_HUB_OFFLINE")
    os.environ["HF_HUB_OFFLINE"] = "1"
    hub = sys.modules.get("huggingface_hub.constants")
    old_flag = getattr(hub, "HF_HUB_OFFLINE", None)
    if hub is not None:
        hub.HF_HUB_OFFLINE = True
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("HF_HUB_OFFLINE", None)
        else:
            os.environ["HF_HUB_OFFLINE"] = old
        if hub is not None:
            hub.HF_HUB_OFFLINE = old_flag


def read_info(root: Path) -> dict:
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise IngestError("not a LeRobot dataset (no meta/info.json)", file=root)
    try:
        data = json.loads(info.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise IngestError(f"cannot read the dataset's info file ({err})", file=info) from None
    if not isinstance(data, dict) or "codebase_version" not in data or "features" not in data:
        raise IngestError(
            "not a LeRobot dataset: meta/info.json has no codebase_version and features", file=info
        )
    return data


def v2_message(root: str, version: str) -> str:
    return (
        f"this is a LeRobot {version} dataset; only v3.0 is read. Make a v3.0 copy of it (complete or "
        f"partial) with lerobot's converter: sam3d ingest convert {root} --out DIR, then annotate DIR"
    )


def check_folder(root: Path) -> dict:
    """info.json's content, once the folder is known to be a LeRobot v3.0 dataset with its metadata."""
    info = read_info(root)
    version = str(info.get("codebase_version"))
    if version.startswith(("v1", "v2")):
        raise IngestError(v2_message(str(root), version), file=root)
    if not version.startswith("v3"):
        raise IngestError(f"unknown LeRobot codebase_version {version!r}; only v3.0 is read", file=root)
    for rel in V3_META:
        path = root / rel
        if not path.exists() or (path.is_dir() and not any(path.rglob("*.parquet"))):
            raise IngestError(
                f"incomplete LeRobot v3.0 metadata: {rel} is missing (info.json says {version}; a v2.x "
                "folder relabelled, or a download cut short?)",
                file=path,
            )
    return info


def absent_episodes(meta, root: Path) -> dict[int, str]:
    """episode -> why it cannot be read here (its data file or a camera's video file is missing)."""
    absent: dict[int, str] = {}
    for ep in range(meta.total_episodes):
        data = root / meta.get_data_file_path(ep)
        if not data.is_file():
            absent[ep] = f"data file missing: {data}"
            continue
        for key in meta.video_keys:
            path = root / meta.get_video_file_path(ep, key)
            if not path.is_file():
                absent[ep] = f"video file missing: {path} (camera {key})"
                break
    return absent


def short_list(episodes, n: int = 8) -> str:
    eps = sorted(episodes)
    return ", ".join(map(str, eps[:n])) + (f" ... ({len(eps)} in all)" if len(eps) > n else "")


def absent_note(absent: dict[int, str]) -> str:
    """The one note a partial copy gets: the count, a short list and the first missing file."""
    first = min(absent)
    return (
        f"{len(absent)} episode(s) absent from this local copy (files missing), not read: episodes "
        f"{short_list(absent)}; e.g. episode {first}: {absent[first]}"
    )
