"""`sam3d ingest convert`: any source -> a LeRobot v3 dataset, written by lerobot's own writer (parquet,
metadata, per-episode and dataset stats, chunked video files) with the frames going from the source's
decoder straight into one PyAV encoder thread per camera (`encode.FrameEncoder`: no PNG round trip, no
dropped frame). `annotate` calls `run()` the same way for bag and MCAP inputs, so stage two only ever reads
LeRobot v3.

The dataset is built under a temporary name beside `out` and renamed into place only when complete, so a
failed or interrupted conversion leaves nothing half-written. Beside lerobot's files, `meta/sam3d_ingest.json`
records the resolved config, per-episode provenance and sync counts, and every skipped episode with its
reason.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest import open_source
from sam3d.annotate.ingest.base import Episode, IngestError
from sam3d.annotate.ingest.encode import FrameEncoder
from sam3d.library_output import quiet_encoders
from sam3d.schemas.fileio import TMP_SUFFIX, atomic_write_json, replace_dir

REPORT_NAME = "sam3d_ingest.json"
STATE_KEY, ACTION_KEY = "observation.state", "action"


@dataclass(frozen=True)
class ConvertConfig:
    src: str  # dataset root, hub id, CALVIN folder, bag, MCAP or folder of bags
    out: Path
    mapping: Path | None = None  # needed for bags / MCAP
    repo_id: str | None = None  # stored in the dataset; default local/<out name>
    # H.264 in 4:4:4 at CRF 18 keeps full colour resolution: object edges stay sharp for masks (lerobot's
    # own default, libsvtav1 4:2:0 CRF 30, loses ~10 dB PSNR on small sharp-edged objects).
    vcodec: str = "h264"
    crf: int | None = 18  # None: lerobot's default for the codec
    pix_fmt: str | None = "yuv444p"  # None: lerobot's default (yuv420p)
    skip_bad_episodes: bool = False
    overwrite: bool = False
    video_backend: str = "pyav"
    max_episodes: int | None = None


@dataclass
class ConvertReport:
    out: Path
    episodes: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0

    @property
    def fps_throughput(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0


def features_for(ep: Episode) -> tuple[dict, dict[str, tuple[int, int, int]]]:
    """LeRobot features from an episode (one frame decoded per camera for its size)."""
    shapes = {cam: tuple(int(x) for x in ep.frame(cam, 0).shape) for cam in ep.camera_keys}
    feats = {
        cam: {"dtype": "video", "shape": shape, "names": ["height", "width", "channels"]}
        for cam, shape in shapes.items()
    }
    for key, arr, names, prefix in (
        (STATE_KEY, ep.state, ep.state_names, "state"),
        (ACTION_KEY, ep.action, ep.action_names, "action"),
    ):
        dim = int(arr.shape[1])
        feats[key] = {
            "dtype": "float32",
            "shape": (dim,),
            "names": list(names) if names and len(names) == dim else [f"{prefix}_{i}" for i in range(dim)],
        }
    return feats, shapes


def run(
    config: ConvertConfig,
    on_frame: Callable[[int], None] | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> ConvertReport:
    """Convert `config.src` into a LeRobot v3 dataset at `config.out`."""
    with quiet_encoders(), skip_empty_embed():
        return _run(config, on_frame, on_episode)


@contextlib.contextmanager
def skip_empty_embed():
    """While converting, lerobot's writer skips `embed_images` for episodes with no image column.

    The writer passes every episode's rows through `embed_images`, a per-row `datasets.map` that inlines
    the bytes of `datasets.Image` columns before the parquet write. A dataset whose cameras are all videos
    has no such column, so the map returns the rows it was given, at about 1.5 ms a row: more than
    decoding and encoding a 160x120 frame. The wrapper calls lerobot's function whenever a column needs
    embedding, and is removed afterwards (unless something else replaced it meanwhile)."""
    from datasets.features.features import require_storage_embed
    from lerobot.datasets import dataset_writer

    original = dataset_writer.embed_images

    def embed_images(dataset):
        if any(require_storage_embed(f) for f in dataset.features.values()):
            return original(dataset)
        return dataset

    dataset_writer.embed_images = embed_images
    try:
        yield
    finally:
        if dataset_writer.embed_images is embed_images:
            dataset_writer.embed_images = original


def _run(config: ConvertConfig, on_frame, on_episode) -> ConvertReport:
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner per episode otherwise
    out = Path(config.out)
    if out.exists() and not config.overwrite:
        raise IngestError("output exists (pass --overwrite to replace it)", file=out)
    source = open_source(
        config.src,
        config.mapping,
        skip_bad_episodes=config.skip_bad_episodes,
        video_backend=config.video_backend,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}{TMP_SUFFIX}"
    if tmp.exists():
        shutil.rmtree(tmp)
    report = ConvertReport(out)
    start = time.perf_counter()
    ds = None
    try:
        shapes: dict = {}
        fps = None
        for ep in source.episodes():
            if config.max_episodes is not None and len(report.episodes) >= config.max_episodes:
                break
            if ds is None:
                feats, shapes = features_for(ep)
                fps = ep.fps
                if abs(fps - round(fps)) > 1e-6:
                    raise IngestError(
                        f"LeRobot needs an integer fps, the source runs at {fps}", file=source.origin
                    )
                ds = _dataset_class().create(
                    repo_id=config.repo_id or f"local/{out.name}",
                    fps=int(round(fps)),
                    features=feats,
                    root=tmp,
                    robot_type=getattr(getattr(source, "mapping", None), "robot_type", None) or "unknown",
                    use_videos=True,
                    rgb_encoder=video_encoder(config),
                    # The writer's streaming seam, with our encoder in it (see _dataset_class).
                    streaming_encoding=True,
                    encoder_queue_maxsize=ENCODER_QUEUE,
                    encoder_threads=encoder_threads(len(shapes)),
                    video_backend=config.video_backend,
                )
                frame_encoder = ds.writer._streaming_encoder
                if not isinstance(frame_encoder, FrameEncoder):  # lerobot changed its seam: fail loudly
                    raise TypeError(f"lerobot's writer did not take the ingest encoder: {frame_encoder!r}")
            try:
                _check_compatible(ep, fps, shapes, ds.features)
                frame_encoder.expect(ep.length)
                _write_episode(ds, frame_encoder, ep, on_frame)
            except IngestError as err:
                err = err.located(episode=ep.episode_index, file=ep.origin)
                ds.clear_episode_buffer()
                if not config.skip_bad_episodes:
                    raise err from None
                report.skipped.append({"episode_index": ep.episode_index, "reason": str(err)})
                continue
            report.episodes.append(
                {
                    "episode_index": len(report.episodes),
                    "source_episode": ep.episode_index,
                    "length": ep.length,
                    "instruction": ep.instruction,
                    "origin": ep.origin,
                    **{
                        k: v
                        for k, v in ep.info.items()
                        if k
                        in (
                            "dropped_ticks",
                            "ticks",
                            "stamps",
                            "window_ns",
                            "source_files",
                            "frame_ids",
                            "task",
                        )
                    },
                }
            )
            report.frames += ep.length
            if on_episode is not None:
                on_episode(ep)
        report.skipped = [asdict(s) for s in source.skipped] + report.skipped
        if ds is None:
            raise IngestError(
                "no episode to write" + (f" ({len(report.skipped)} skipped)" if report.skipped else ""),
                file=source.origin,
            )
        ds.finalize()
        report.seconds = time.perf_counter() - start
        _write_report(tmp / "meta" / REPORT_NAME, config, source, report)
        replace_dir(tmp, out)
    except BaseException:
        if ds is not None:
            # The writer may be half-way through an episode; its folder is removed anyway.
            with contextlib.suppress(Exception):
                ds.finalize()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def video_encoder(config: ConvertConfig):
    """lerobot's `RGBEncoderConfig` for the codec options (None: lerobot's default for that option)."""
    from lerobot.configs.video import RGBEncoderConfig

    extra = {"crf": config.crf} if config.crf is not None else {}
    if config.pix_fmt is not None:
        extra["pix_fmt"] = config.pix_fmt
    return RGBEncoderConfig(vcodec=config.vcodec, **extra)


def encoder_threads(n_cameras: int) -> int:
    """Codec threads per camera: the cores shared among the cameras' encoder threads. x264's own default
    (1.5 frame threads per core, per encoder) re-creates a thread pool for every episode's short file and
    oversubscribes the cores with several cameras."""
    return max(1, len(os.sched_getaffinity(0)) // max(1, n_cameras))


ENCODER_QUEUE = 16  # frames buffered per camera between the reader and its encoder thread


def _dataset_class():
    """`LeRobotDataset` with `FrameEncoder` as its streaming encoder.

    lerobot's writer stays for what it does well: the parquet layout, the metadata and episode index, the
    stats (per episode and aggregated), the chunked MP4 files with each episode's from/to timestamps and
    info.json's `video.*` block. Only the image path is replaced, because both of lerobot's are wrong for
    conversion: the default one writes every frame to a PNG on the calling thread and decodes them all
    again to encode and to sample stats (that was 1/60 of the read speed), and its streaming encoder drops
    frames when its queue is full. `_build_streaming_encoder` is the factory `create` calls for that
    encoder; overriding it keeps every other line of the writer lerobot's own."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    class IngestDataset(LeRobotDataset):
        @staticmethod
        def _build_streaming_encoder(fps, rgb_encoder, depth_encoder, encoder_queue_maxsize, encoder_threads):
            return FrameEncoder(fps, rgb_encoder, encoder_threads, queue_size=encoder_queue_maxsize)

    return IngestDataset


def _check_compatible(ep: Episode, fps: float, shapes: dict, feats: dict) -> None:
    if abs(ep.fps - fps) > 1e-6:
        raise IngestError(f"episode runs at {ep.fps} fps, the dataset at {fps}")
    if tuple(ep.camera_keys) != tuple(shapes):
        raise IngestError(f"cameras {ep.camera_keys} differ from the dataset's {tuple(shapes)}")
    for key, arr in ((STATE_KEY, ep.state), (ACTION_KEY, ep.action)):
        if tuple(arr.shape[1:]) != tuple(feats[key]["shape"]):
            raise IngestError(f"{key} has {arr.shape[1]} values, the dataset {feats[key]['shape'][0]}")


def _write_episode(ds, frame_encoder: FrameEncoder, ep: Episode, on_frame) -> None:
    for t, images in enumerate(ep.frame_sets()):
        frame = dict(images)
        frame[STATE_KEY] = ep.state[t]
        frame[ACTION_KEY] = ep.action[t]
        frame["task"] = ep.instruction
        try:
            ds.add_frame(frame)
        except ValueError as err:  # lerobot's frame validation (a size that changed, a bad dtype)
            raise IngestError(f"frame {t} rejected by the LeRobot writer: {err}", index=t) from None
        if on_frame is not None:
            on_frame(1)
    # Flush the encoders and check every camera's frame count first: a failure here is the episode's,
    # before the writer has written any of its rows. Then the writer writes the parquet rows, metadata and
    # stats and appends the videos to the chunk files.
    frame_encoder.close_episode()
    ds.save_episode()


def _write_report(path: Path, config: ConvertConfig, source, report: ConvertReport) -> None:
    doc = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "source": {"origin": source.origin, "type": type(source).__name__},
        "frames": report.frames,
        "seconds": round(report.seconds, 3),
        "episodes": report.episodes,
        "skipped": report.skipped,
    }
    if getattr(source, "mapping", None) is not None:
        doc["mapping"] = source.mapping.model_dump()
    atomic_write_json(path, doc, default=_json_default)


def _json_default(v):
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, (np.ndarray, tuple)):
        return list(v)
    return str(v)
