"""`sam3d ingest convert`: any source -> a LeRobot v3 dataset, written by lerobot's own writer (videos
encoded while frames stream in, per-episode stats computed by lerobot). `annotate` calls `run()` the same
way for bag and MCAP inputs, so stage two only ever reads LeRobot v3.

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
from sam3d.schemas.fileio import atomic_write_json, replace_dir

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


@contextlib.contextmanager
def quiet_encoders():
    """Silence FFmpeg's per-encoder statistics and datasets' per-episode progress bars while converting
    (the command draws its own progress bar); both are restored afterwards."""
    import av.logging
    from datasets.utils import logging as ds_logging

    level, bars = av.logging.get_level(), ds_logging.is_progress_bar_enabled()
    av.logging.set_level(av.logging.ERROR)
    # lerobot restores FFmpeg's own stderr logger after each video; its threshold is set here too.
    av.logging.set_libav_level(av.logging.ERROR)
    ds_logging.disable_progress_bar()
    try:
        yield
    finally:
        av.logging.set_level(level)
        av.logging.set_libav_level(av.logging.INFO)  # FFmpeg's default
        if bars:
            ds_logging.enable_progress_bar()


def run(
    config: ConvertConfig,
    on_frame: Callable[[int], None] | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> ConvertReport:
    """Convert `config.src` into a LeRobot v3 dataset at `config.out`."""
    with quiet_encoders():
        return _run(config, on_frame, on_episode)


def _run(config: ConvertConfig, on_frame, on_episode) -> ConvertReport:
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner per episode otherwise
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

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
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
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
                extra = {"crf": config.crf} if config.crf is not None else {}
                if config.pix_fmt is not None:
                    extra["pix_fmt"] = config.pix_fmt
                encoder = RGBEncoderConfig(vcodec=config.vcodec, **extra)
                ds = LeRobotDataset.create(
                    repo_id=config.repo_id or f"local/{out.name}",
                    fps=int(round(fps)),
                    features=feats,
                    root=tmp,
                    robot_type=getattr(getattr(source, "mapping", None), "robot_type", None) or "unknown",
                    use_videos=True,
                    rgb_encoder=encoder,
                    # Not lerobot's streaming encoder: built for live recording, it drops frames when the
                    # encoder falls behind. Frames go to temporary PNGs and are encoded per episode.
                    streaming_encoding=False,
                    video_backend=config.video_backend,
                )
            try:
                _check_compatible(ep, fps, shapes, ds.features)
                _write_episode(ds, ep, on_frame)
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


def _check_compatible(ep: Episode, fps: float, shapes: dict, feats: dict) -> None:
    if abs(ep.fps - fps) > 1e-6:
        raise IngestError(f"episode runs at {ep.fps} fps, the dataset at {fps}")
    if tuple(ep.camera_keys) != tuple(shapes):
        raise IngestError(f"cameras {ep.camera_keys} differ from the dataset's {tuple(shapes)}")
    for key, arr in ((STATE_KEY, ep.state), (ACTION_KEY, ep.action)):
        if tuple(arr.shape[1:]) != tuple(feats[key]["shape"]):
            raise IngestError(f"{key} has {arr.shape[1]} values, the dataset {feats[key]['shape'][0]}")


def _write_episode(ds, ep: Episode, on_frame) -> None:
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
    # In-process encoding: FFmpeg's log level set here applies, and no process pool per episode.
    ds.save_episode(parallel_encoding=False)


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
