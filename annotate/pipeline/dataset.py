"""The dataset a run reads: always a LeRobot v3 dataset.

A LeRobot v3 root (or a hub repo id lerobot resolves) is read in place. A bag, MCAP file, folder of them
(with a mapping) or a CALVIN folder is first converted by ingest (`sam3d.annotate.ingest.convert.run`) into
`DIR/dataset`, once: the conversion is atomic (built under a temporary name, renamed when complete), and
a rerun reuses it when it was made from the same source and mapping. Annotating the converted dataset
means the teacher sees exactly the pixels `train/` will decode.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.schemas import layout
from sam3d.schemas.manifest import SourceRef

CONVERSION_KEY = "sam3d_annotate_source.json"  # beside DIR/dataset: what it was converted from


@dataclass(frozen=True)
class EpisodeInfo:
    episode_index: int
    length: int
    from_index: int  # LeRobot's global index of the episode's first frame
    task: str


@dataclass(frozen=True)
class DatasetView:
    """What planning needs, read from the LeRobot metadata only (no frame is decoded)."""

    root: Path  # the LeRobot v3 root frames are read from
    repo_id: str | None
    source: SourceRef
    fps: float
    cameras: tuple[str, ...]
    episodes: dict[int, EpisodeInfo]
    shapes: dict[str, tuple[int, int, int]]  # camera -> (H, W, 3)
    reader: Any = field(default=None, repr=False, compare=False)  # the open LeRobotSource (reused to read)
    absent: dict[int, str] = field(default_factory=dict)  # a partial local copy: episode -> missing file
    features: Any = None  # the LeRobotSource's FeatureChoice (cameras, state, action and why)

    def episodes_of(self, todo: list[int]):
        """The `todo` episodes, in order, from the already open source (frames not decoded)."""
        want = set(todo)
        for ep in self.reader.episodes():
            if ep.episode_index in want:
                yield ep


def fingerprint_lerobot(root: Path) -> str:
    """sha256 over meta/info.json, meta/tasks.parquet, the episodes metadata and every data/video file's
    path and size: changes when the data does, costs no full read of the videos."""
    h = hashlib.sha256()
    for rel in ("meta/info.json", "meta/tasks.parquet"):
        p = root / rel
        h.update(rel.encode() + b"\0" + (p.read_bytes() if p.is_file() else b"-") + b"\0")
    for sub in ("meta/episodes", "data", "videos"):
        for p in sorted((root / sub).rglob("*")) if (root / sub).is_dir() else []:
            if p.is_file():
                rel = p.relative_to(root).as_posix()
                body = p.read_bytes() if sub == "meta/episodes" else str(p.stat().st_size).encode()
                h.update(rel.encode() + b"\0" + body + b"\0")
    return h.hexdigest()


def _ros_kind(path: Path) -> str:
    if path.suffix == ".bag" or (path.is_dir() and any(c.suffix == ".bag" for c in path.iterdir())):
        return "rosbag1"
    if path.suffix == ".mcap" and not (path.parent / "metadata.yaml").exists():
        return "mcap"
    return "rosbag2"


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")) if path.is_dir() else [path]:
        if p.is_file():
            st = p.stat()
            h.update(
                f"{p.relative_to(path) if path.is_dir() else p.name}:{st.st_size}:{st.st_mtime_ns}".encode()
            )
    return h.hexdigest()


def ensure_lerobot(
    dataset: str, out: Path, mapping: Path | None, *, convert: bool = True, echo=print
) -> tuple[Path | None, str | None, str, str]:
    """-> (LeRobot root or None for a hub id, repo id, SourceRef kind, dataset_root as the manifest records
    it). Converts bag / MCAP / CALVIN inputs into `out/dataset` (unless `convert` is False: dry runs)."""
    from sam3d.annotate.ingest import detect_format

    kind = detect_format(dataset)
    if kind == "lerobot":
        root = Path(dataset).resolve()
        return root, None, "lerobot", str(root)
    if kind == "lerobot-hub":
        return None, dataset, "lerobot", dataset
    src = Path(dataset).resolve()
    ref_kind = "calvin" if kind == "calvin" else _ros_kind(src)
    if mapping is not None and not Path(mapping).is_file():
        from sam3d.annotate.pipeline.config import ConfigError

        raise ConfigError(
            f"--mapping {mapping}: no such file (write one with `sam3d ingest inspect {dataset} "
            "--mapping-out mapping.toml`)"
        )
    if kind == "ros" and mapping is None:
        from sam3d.annotate.ingest import open_source

        open_source(src, None)  # raises ingest's message: how to propose a mapping
    target = out / layout.DATASET_DIR
    key = {
        "source": str(src),
        "source_digest": _file_digest(src),
        "mapping": None if mapping is None else Path(mapping).read_text(),
    }
    marker = out / CONVERSION_KEY

    def converted() -> bool:
        try:
            return (target / "meta" / "info.json").is_file() and json.loads(marker.read_text()) == key
        except (OSError, ValueError):
            return False

    if converted():
        return target, None, ref_kind, layout.DATASET_DIR
    if not convert:
        return None, None, ref_kind, layout.DATASET_DIR
    from sam3d.annotate.ingest.convert import ConvertConfig
    from sam3d.annotate.ingest.convert import run as convert_run
    from sam3d.annotate.pipeline.journal import journal_lock
    from sam3d.schemas.fileio import atomic_write, temporary_of

    # Under the store's lock: shards of a job array starting together convert once; the others wait,
    # then find the conversion done.
    with journal_lock(out):
        if not converted():
            # A conversion killed part-way left its partial folder; conversions hold this lock, so none is
            # in flight: reclaim the space before writing another.
            for p in out.iterdir():
                if temporary_of(p.name) == target.name and p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
            echo(f"converting {src} into a LeRobot v3 dataset at {target} (once; reruns reuse it)")
            convert_run(ConvertConfig(src=str(src), out=target, mapping=mapping, overwrite=target.exists()))
            atomic_write(marker, (json.dumps(key, indent=1) + "\n").encode())
    return target, None, ref_kind, layout.DATASET_DIR


def open_view(
    root: Path | None,
    repo_id: str | None,
    ref_kind: str,
    dataset_root: str,
    path: str,
    *,
    state_key: str | None = None,
    action_key: str | None = None,
) -> DatasetView:
    """Read the LeRobot metadata of the dataset to annotate (its cameras, state and action found by what
    they are unless the keys are given; a partial local copy's absent episodes listed)."""
    from sam3d.annotate.ingest.base import IngestError
    from sam3d.annotate.ingest.lerobot import LeRobotSource

    # LeRobotSource validates the folder (version, missing files, hub access) with ingest's messages.
    src = LeRobotSource(root, repo_id=repo_id, episodes=None, state_key=state_key, action_key=action_key)
    meta = src.dataset.meta
    root = Path(src.dataset.root)
    tasks = {int(row.task_index): str(name) for name, row in meta.tasks.iterrows()}
    episodes = {}
    for row in meta.episodes:
        e = int(row["episode_index"])
        ep_tasks = list(row.get("tasks") or [])
        episodes[e] = EpisodeInfo(
            e,
            int(row["length"]),
            int(row["dataset_from_index"]),
            ep_tasks[0] if ep_tasks else tasks.get(0, ""),
        )
    if not episodes:
        raise IngestError("the dataset has no episodes", file=root)
    shapes = {cam: tuple(int(x) for x in meta.features[cam]["shape"]) for cam in src.camera_keys}
    fp = fingerprint_lerobot(root)
    ref = SourceRef(
        kind=ref_kind,
        path=None if repo_id else path,
        repo_id=repo_id,
        revision=getattr(meta, "revision", None),
        fingerprint=fp,
        dataset_root=str(root) if repo_id else dataset_root,
        state_key=src.state_key,
        action_key=src.action_key,
        absent_episodes=sorted(src.absent),
    )
    return DatasetView(
        root, repo_id, ref, float(meta.fps), src.camera_keys, episodes, shapes, src, src.absent, src.choice
    )


def select_present(episodes, view: DatasetView, origin: str, echo) -> list[int]:
    """The `--episodes` selection among the episodes a partial local copy has. An open range (the default,
    `START:`) takes the present ones and says which are absent in one note; a bounded range or index that
    names an absent episode is bad input naming its missing file (never silently skipped)."""
    from sam3d.annotate.ingest.base import IngestError
    from sam3d.annotate.ingest.lerobot_local import absent_note

    chosen = episodes.select(sorted(view.episodes), origin)
    hit = [e for e in chosen if e in view.absent]
    if hit and episodes.stop is not None:
        raise IngestError(
            f"episode {hit[0]} is absent from this local copy: {view.absent[hit[0]]}"
            + (f" ({len(hit)} selected episode(s) absent)" if len(hit) > 1 else ""),
            file=view.root,
            episode=hit[0],
        )
    present = [e for e in chosen if e not in view.absent]
    if view.absent:
        echo(f"note: {absent_note(view.absent)}")
    if not present:
        raise IngestError(
            f"--episodes {episodes}: every selected episode is absent from this copy", file=view.root
        )
    return present
