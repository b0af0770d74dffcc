"""LeRobot v3 datasets as a `Source`, read through lerobot's own `LeRobotDataset` (offline from a local
root, or a hub repo id that lerobot resolves), decoding videos with lerobot's decoder (`pyav` unless
asked otherwise: torchcodec needs a system FFmpeg).

Cameras, state and action come from `meta/info.json`'s features by what they are (`lerobot_features`), a
local folder is checked and read offline (`lerobot_local`), instructions from `meta/tasks.parquet`
(the task of each episode's first frame), spans from task changes within an episode and from lerobot
0.6's `language_persistent` subtask rows when the dataset has them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, Span, check_finite
from sam3d.annotate.ingest.lerobot_features import choose_features, feature_names
from sam3d.annotate.ingest.lerobot_local import (
    absent_episodes,
    absent_note,
    check_folder,
    offline,
    short_list,
    v2_message,
)

DECODE_CHUNK = 32  # frames per call of lerobot's decoder: bounds memory, and each call seeks once


class LeRobotSource:
    """A LeRobot v3 dataset. `root` is a local dataset folder (read offline: never a hub call); `repo_id`
    alone resolves through lerobot (its local cache, then the hub).

    Cameras, state and action are found by what they are (`lerobot_features.choose_features`; the keys
    override). A partial local copy reads its present episodes: `absent` lists the others with their
    missing file, and asking for one of them (`episodes`) is an IngestError naming the file."""

    def __init__(
        self,
        root: str | Path | None = None,
        repo_id: str | None = None,
        *,
        video_backend: str = "pyav",
        tolerance_s: float = 1e-4,
        episodes: Sequence[int] | None = None,
        skip_bad_episodes: bool = False,
        camera_keys: Sequence[str] | None = None,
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
        self.absent: dict[int, str] = {}  # episode -> its missing file (a partial local copy)
        with offline() if self.root is not None else contextlib.nullcontext():
            if self.root is not None:
                self._check_local()
            self.dataset = self._open()
        self.choice = choose_features(
            self.dataset.meta.features,
            camera_keys=camera_keys,
            state_key=state_key,
            action_key=action_key,
            file=self.origin,
        )
        self.camera_keys = self.choice.cameras
        self.state_key, self.action_key = self.choice.state, self.choice.action
        self.fps = float(self.dataset.meta.fps)

    # -- opening

    def _check_local(self) -> None:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        root = self.root
        check_folder(root)
        try:
            meta = LeRobotDatasetMetadata(self.repo_id, root=root)
        except Exception as err:  # a metadata file present but unreadable
            raise IngestError(
                f"lerobot cannot read the dataset's metadata ({type(err).__name__}: {_first_line(err)})",
                file=root / "meta",
            ) from None
        self.absent = absent_episodes(meta, root)
        for ep in self._requested or ():
            if ep < 0 or ep >= meta.total_episodes:
                raise IngestError(
                    f"episode {ep} out of range (the dataset has {meta.total_episodes})", file=root
                )
            if ep in self.absent:
                raise IngestError(
                    f"episode {ep} is absent from this local copy: {self.absent[ep]} ({len(self.absent)} "
                    f"episode(s) absent: {short_list(self.absent)}; `sam3d ingest inspect {root}` lists them)",
                    file=root,
                    episode=ep,
                )
        if len(self.absent) == meta.total_episodes:
            raise IngestError(
                f"no episode of the local copy is complete: {absent_note(self.absent)}", file=root
            )

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        episodes = self._requested
        if self.absent and episodes is None:
            episodes = [e for e in range(self._total_episodes()) if e not in self.absent]
        try:
            return LeRobotDataset(
                self.repo_id, root=self.root, episodes=episodes, video_backend=self.video_backend
            )
        except IngestError:
            raise
        except Exception as err:
            name = type(err).__name__
            if name == "BackwardCompatibilityError":
                raise IngestError(v2_message(self.repo_id, "v2.x"), file=self.origin) from None
            if self.root is None:
                raise IngestError(
                    f"cannot load {self.repo_id!r} from the Hugging Face hub or lerobot's cache ({name}: "
                    f"{_first_line(err)}). Offline or unreachable? "
                    f"Download it where there is network (hf download {self.repo_id} --repo-type dataset "
                    f"--local-dir DIR) and pass the local folder DIR instead of the repo id.",
                    file=self.repo_id,
                ) from None
            raise IngestError(
                f"lerobot cannot open the dataset ({name}: {_first_line(err)})", file=self.root
            ) from None

    def _total_episodes(self) -> int:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        return LeRobotDatasetMetadata(self.repo_id, root=self.root).total_episodes

    # -- episodes

    def episodes(self) -> Iterator[Episode]:
        # A partial local copy's absent episodes are not read: recorded (convert's report lists them).
        self.skipped = [
            SkippedEpisode(
                ep, f"[file {self.origin}, episode {ep}] absent from the local copy: {why}", self.origin
            )
            for ep, why in sorted(self.absent.items())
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
            state_names=feature_names(names),
            action_names=feature_names(anames),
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


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else ""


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
