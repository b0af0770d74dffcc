"""LeRobot v3 datasets as a `Source`, read through lerobot's own `LeRobotDataset` (offline from a local
root, or a hub repo id that lerobot resolves), decoding videos with lerobot's decoder (`pyav` unless
asked otherwise: torchcodec needs a system FFmpeg).

Cameras come from `meta/info.json` (video and image features), instructions from `meta/tasks.parquet`
(the task of each episode's first frame), spans from task changes within an episode and from lerobot
0.6's `language_persistent` subtask rows when the dataset has them.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, Span, check_finite

CONVERTER = "lerobot.scripts.convert_dataset_v21_to_v30"
DECODE_CHUNK = 32  # frames per call of lerobot's decoder: bounds memory, and each call seeks once
STATE_KEYS = ("observation.state", "state")
ACTION_KEYS = ("action", "actions")


def dataset_version(root: Path) -> str:
    info = root / "meta" / "info.json"
    try:
        return str(json.loads(info.read_text()).get("codebase_version", ""))
    except (OSError, json.JSONDecodeError) as err:
        raise IngestError(f"cannot read meta/info.json ({err})", file=info) from None


def v2_message(root_or_repo: str, version: str, local: bool) -> str:
    root_arg = f" --root={root_or_repo} --push-to-hub=false" if local else ""
    repo = "local/dataset" if local else root_or_repo
    return (
        f"this is a LeRobot {version} dataset; only v3.0 is read. Convert it with lerobot's converter: "
        f"python -m {CONVERTER} --repo-id={repo}{root_arg}"
    )


class LeRobotSource:
    """A LeRobot v3 dataset. `root` is a local dataset folder; `repo_id` alone resolves through lerobot
    (its local cache, then the hub)."""

    def __init__(
        self,
        root: str | Path | None = None,
        repo_id: str | None = None,
        *,
        video_backend: str = "pyav",
        tolerance_s: float = 1e-4,
        episodes: Sequence[int] | None = None,
        skip_bad_episodes: bool = False,
        state_key: str | None = None,
        action_key: str | None = None,
    ):
        if root is None and repo_id is None:
            raise ValueError("give a dataset root or a repo id")
        self.root = Path(root) if root is not None else None
        self.repo_id = repo_id or f"local/{self.root.name}"
        self.origin = str(self.root) if self.root is not None else self.repo_id
        self.video_backend = video_backend
        self.tolerance_s = tolerance_s
        self.skip_bad_episodes = skip_bad_episodes
        self.skipped: list[SkippedEpisode] = []
        self._requested = None if episodes is None else [int(e) for e in episodes]
        self._missing: dict[int, str] = {}
        if self.root is not None:
            self._check_local()
        self.dataset = self._open()
        feats = self.dataset.meta.features
        self.state_key = state_key or next((k for k in STATE_KEYS if k in feats), None)
        self.action_key = action_key or next((k for k in ACTION_KEYS if k in feats), None)
        for role, key in (("state", self.state_key), ("action", self.action_key)):
            if key is None or key not in feats:
                raise IngestError(
                    f"no {role} feature (looked for {key or ' / '.join(STATE_KEYS if role == 'state' else ACTION_KEYS)}); "
                    f"features: {sorted(feats)}",
                    file=self.origin,
                )
        self.camera_keys = tuple(self.dataset.meta.camera_keys)
        self.fps = float(self.dataset.meta.fps)

    # -- opening

    def _check_local(self) -> None:
        root = self.root
        if not (root / "meta" / "info.json").exists():
            raise IngestError("not a LeRobot dataset (no meta/info.json)", file=root)
        version = dataset_version(root)
        if version.startswith("v2") or version.startswith("v1"):
            raise IngestError(v2_message(str(root), version, local=True), file=root)
        if not version.startswith("v3"):
            raise IngestError(f"unknown LeRobot codebase_version {version!r}; only v3.0 is read", file=root)
        # Files lerobot would fetch from the hub when missing locally: find them first, so that an
        # incomplete copy gets a clear error (or, with skip_bad_episodes, loses only those episodes).
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        meta = LeRobotDatasetMetadata(self.repo_id, root=root)
        wanted = self._requested if self._requested is not None else range(meta.total_episodes)
        for ep in wanted:
            if ep < 0 or ep >= meta.total_episodes:
                raise IngestError(
                    f"episode {ep} out of range (the dataset has {meta.total_episodes})", file=root
                )
            for key in meta.video_keys:
                path = root / meta.get_video_file_path(ep, key)
                if not path.exists():
                    self._missing[ep] = f"video file missing: {path} (camera {key})"
                    break
        if self._missing and not self.skip_bad_episodes:
            ep, why = next(iter(self._missing.items()))
            raise IngestError(
                f"incomplete local copy: {why}; {len(self._missing)} episode(s) affected",
                file=root,
                episode=ep,
            )

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        episodes = self._requested
        if self._missing:
            base = episodes if episodes is not None else range(self._total_episodes())
            episodes = [e for e in base if e not in self._missing]
            if not episodes:
                raise IngestError("no episode of the dataset is complete", file=self.origin)
        try:
            return LeRobotDataset(
                self.repo_id, root=self.root, episodes=episodes, video_backend=self.video_backend
            )
        except IngestError:
            raise
        except Exception as err:
            name = type(err).__name__
            if name == "BackwardCompatibilityError":
                raise IngestError(v2_message(self.repo_id, "v2.x", local=False), file=self.origin) from None
            if self.root is None:
                raise IngestError(
                    f"cannot load {self.repo_id!r} from the Hugging Face hub or lerobot's cache ({name}: "
                    f"{str(err).strip().splitlines()[0] if str(err).strip() else ''}). Offline or unreachable? "
                    f"Download it where there is network (hf download {self.repo_id} --repo-type dataset "
                    f"--local-dir DIR) and pass the local folder DIR instead of the repo id.",
                    file=self.repo_id,
                ) from None
            raise IngestError(f"lerobot cannot open the dataset ({name}: {err})", file=self.root) from None

    def _total_episodes(self) -> int:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        return LeRobotDatasetMetadata(self.repo_id, root=self.root).total_episodes

    # -- episodes

    def episodes(self) -> Iterator[Episode]:
        self.skipped = [
            SkippedEpisode(ep, f"[file {self.origin}, episode {ep}] {why}", self.origin)
            for ep, why in self._missing.items()
        ]
        ds = self.dataset
        hf = ds.hf_dataset
        table = (
            hf.data
        )  # the arrow table underneath (memory-mapped): column reads without lerobot's transform
        ep_col = np.asarray(table.column("episode_index").to_numpy())
        cols = [self.state_key, self.action_key, "timestamp", "task_index"]
        has_language = "language_persistent" in table.column_names
        tasks = ds.meta.tasks
        task_names = {int(row.task_index): str(name) for name, row in tasks.iterrows()}
        for ep_idx in sorted(set(ep_col.tolist())):
            rows = np.flatnonzero(ep_col == ep_idx)
            a, b = int(rows[0]), int(rows[-1]) + 1
            if b - a != len(rows):
                raise IngestError(
                    "episode rows are not contiguous in the data files", file=self.origin, episode=ep_idx
                )
            part = table.slice(a, b - a).select(cols + (["language_persistent"] if has_language else []))
            try:
                yield self._episode(ep_idx, part, task_names, has_language)
            except IngestError as err:
                err = err.located(file=self.origin, episode=ep_idx)
                if not self.skip_bad_episodes:
                    raise err from None
                self.skipped.append(SkippedEpisode.from_error(ep_idx, err))

    def _episode(self, ep_idx: int, part, task_names: dict[int, str], has_language: bool) -> Episode:
        state = _matrix(part.column(self.state_key))
        action = _matrix(part.column(self.action_key))
        check_finite(state, "state", topic=self.state_key)
        check_finite(action, "action", topic=self.action_key)
        ts = part.column("timestamp").to_numpy().astype(np.float64)
        task_idx = part.column("task_index").to_numpy()
        if not len(ts):
            raise IngestError("zero-length episode")
        instruction = task_names.get(int(task_idx[0]), "")
        spans = _task_spans(task_idx, task_names)
        if has_language:
            spans += _language_spans(part.column("language_persistent")[0].as_py() or [], ts)
        meta = self.dataset.meta
        ep_meta = meta.episodes[ep_idx]
        names = meta.features[self.state_key].get("names")
        anames = meta.features[self.action_key].get("names")
        reader = partial(_read_lerobot_frames, self, ep_idx, ts)
        return Episode(
            episode_index=ep_idx,
            instruction=instruction,
            fps=self.fps,
            camera_keys=self.camera_keys,
            state=state,
            action=action,
            timestamps=ts - ts[0],
            read_frames=reader,
            spans=tuple(spans),
            state_names=_names(names),
            action_names=_names(anames),
            origin=self.origin,
            info={
                "dataset_from_index": int(ep_meta["dataset_from_index"]),
                "tasks": list(ep_meta.get("tasks") or []),
            },
        )


def _matrix(column) -> np.ndarray:
    """A list<float> / fixed_size_list<float> arrow column -> (T, D) float32."""
    n = len(column)
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, np.float32).reshape(n, -1) if n else np.zeros((0, 0), np.float32)


def _names(names: Any) -> tuple[str, ...] | None:
    if isinstance(names, dict):  # {"motors": [...]} in some datasets
        names = next(iter(names.values()), None)
    return tuple(str(n) for n in names) if isinstance(names, list) else None


def _task_spans(task_idx: np.ndarray, task_names: dict[int, str]) -> list[Span]:
    change = np.flatnonzero(np.diff(task_idx)) + 1
    if not change.size:
        return []
    bounds = [0, *change.tolist(), len(task_idx)]
    return [
        Span(a, b - 1, task_names.get(int(task_idx[a]), ""), "task")
        for a, b in zip(bounds, bounds[1:], strict=False)
    ]


def _language_spans(rows: list[dict], ts: np.ndarray) -> list[Span]:
    """lerobot 0.6 persistent subtask rows (each active from its timestamp until the next) -> spans."""
    subtasks = sorted(
        (float(r["timestamp"]), r.get("content") or "") for r in rows if r.get("style") == "subtask"
    )
    spans = []
    for i, (t, text) in enumerate(subtasks):
        start = int(np.searchsorted(ts, t - 1e-6))
        end = (
            int(np.searchsorted(ts, subtasks[i + 1][0] - 1e-6)) - 1 if i + 1 < len(subtasks) else len(ts) - 1
        )
        if end >= start:
            spans.append(Span(start, end, text, "subtask"))
    return spans


def _read_lerobot_frames(
    src: LeRobotSource, ep_idx: int, ts: np.ndarray, camera: str, indices: Sequence[int]
) -> Iterator[np.ndarray]:
    meta = src.dataset.meta
    if camera in meta.video_keys:
        from_ts = float(meta.episodes[ep_idx][f"videos/{camera}/from_timestamp"])
        path = src.dataset.root / meta.get_video_file_path(ep_idx, camera)
        idx = list(indices)
        query = [from_ts + float(ts[i]) for i in idx]
        if src.video_backend == "pyav":
            yield from _stream_pyav(path, query, idx, src.tolerance_s, camera, ep_idx)
            return
        from lerobot.datasets.video_utils import decode_video_frames

        for c in range(0, len(idx), DECODE_CHUNK):
            chunk = idx[c : c + DECODE_CHUNK]
            try:
                frames = decode_video_frames(
                    path, query[c : c + DECODE_CHUNK], src.tolerance_s, src.video_backend, return_uint8=True
                )
            except Exception as err:
                raise IngestError(
                    f"cannot decode video frames {chunk[0]}..{chunk[-1]} ({type(err).__name__}: "
                    f"{str(err).splitlines()[0]})",
                    file=path,
                    topic=camera,
                    episode=ep_idx,
                    index=chunk[0],
                ) from None
            for f in frames:
                yield np.ascontiguousarray(f.permute(1, 2, 0).numpy())
        return
    # Image features (datasets written with use_videos=False): PIL images in the data files.
    hf = src.dataset.hf_dataset.with_format(None)
    ep_col = np.asarray(hf.data.column("episode_index").to_numpy())
    start = int(np.flatnonzero(ep_col == ep_idx)[0])
    for i in indices:
        img = hf[start + int(i)][camera]
        yield np.asarray(img.convert("RGB"), dtype=np.uint8)


def _stream_pyav(
    path: Path, query: list[float], idx: list[int], tolerance_s: float, camera: str, ep_idx: int
) -> Iterator[np.ndarray]:
    """The frames nearest to the ascending `query` timestamps (s), within `tolerance_s` as lerobot's own
    decoder checks, in one forward pass from the keyframe before the first: lerobot's pyav decoder holds
    every frame between its first and last query and re-seeks per call, this holds two."""
    import av

    def fail(i: int, why: str) -> IngestError:
        return IngestError(why, file=path, topic=camera, episode=ep_idx, index=idx[i])

    if not query:
        return
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(
            max(0, round(query[0] / stream.time_base) - 1), backward=True, any_frame=False, stream=stream
        )
        prev = None  # (timestamp, frame) of the last decoded frame before the current query
        q = 0
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                while q < len(query) and t >= query[q]:
                    best = (
                        (t, frame) if prev is None or abs(t - query[q]) <= abs(query[q] - prev[0]) else prev
                    )
                    if abs(best[0] - query[q]) >= tolerance_s:
                        raise fail(
                            q,
                            f"no video frame within {tolerance_s} s of {query[q]:.4f} s (nearest at "
                            f"{best[0]:.4f} s)",
                        )
                    yield best[1].to_ndarray(format="rgb24")
                    q += 1
                if q == len(query):
                    return
                prev = (t, frame)
        except av.FFmpegError as err:
            raise fail(min(q, len(idx) - 1), f"cannot decode the video ({err})") from None
        while q < len(query):  # queries after the last frame: the last frame, if it is close enough
            if prev is None or abs(prev[0] - query[q]) >= tolerance_s:
                raise fail(q, f"the video ends before {query[q]:.4f} s")
            yield prev[1].to_ndarray(format="rgb24")
            q += 1
