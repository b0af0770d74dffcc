"""Decoded frames straight into the video encoder: one PyAV encoder thread per camera, fed from a bounded
queue that blocks (never drops), with lerobot's per-episode image stats computed on the way.

`FrameEncoder` has the interface of lerobot's `StreamingVideoEncoder` (`start_episode`, `feed_frame`,
`finish_episode`, `cancel_episode`, `close`), so lerobot's `DatasetWriter` drives it exactly as it drives
its own: the writer keeps the parquet files, the metadata, the stats aggregation and the placement of each
episode's MP4 into the chunked video files (with its from/to timestamps and info.json's `video.*` block).
Only the image path differs from lerobot's two:

- lerobot's non-streaming path writes every frame to a PNG on the calling thread, then reads the PNGs back
  to encode them and again to sample its stats: three image codecs per frame where one encode is needed.
- lerobot's streaming encoder drops a frame whenever its queue is full (it is built for live recording,
  where blocking the camera loop is worse), and computes its stats over every frame with a running
  histogram instead of the sampled frames of `compute_episode_stats`.

Here a full queue makes the reader wait, the frame count is checked against the episode's length when the
episode closes, and the stats are `compute_episode_stats`'s: the frames `sample_indices(length)` picks,
downsampled by `auto_downsample_height_width`, taken from the decoded frames in memory (what lerobot reads
back from its lossless PNGs is the same array), reduced to what `get_feature_stats` returns (`image_stats`).
"""

from __future__ import annotations

import queue
import shutil
import tempfile
import threading
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import IngestError
from sam3d.errors import FailedError

_STOP = object()  # sentinel: flush the encoder and close the file


def open_video_stream(path: Path, fps: int, encoder, width: int, height: int, encoder_threads=None):
    """An MP4 container with one video stream set up as lerobot sets up its own (codec options from the
    encoder config, pts counted in frames)."""
    import av

    container = av.open(str(path), "w")
    stream = container.add_stream(
        encoder.vcodec, fps, options=encoder.get_codec_options(encoder_threads, as_strings=True)
    )
    stream.pix_fmt = encoder.pix_fmt
    stream.width, stream.height = width, height
    stream.time_base = Fraction(1, fps)
    return container, stream


def encode_frame(container, stream, rgb: np.ndarray, pts: int, fps: int) -> int:
    """Encode one `H W 3` uint8 RGB frame; returns the number of packets muxed. PyAV converts to the
    stream's pixel format (swscale) and encodes with the GIL released."""
    import av

    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
    frame.pts, frame.time_base = pts, Fraction(1, fps)
    packets = stream.encode(frame)
    container.mux(packets)
    return len(packets)


def flush_stream(container, stream) -> int:
    packets = stream.encode(None)
    container.mux(packets)
    container.close()
    return len(packets)


def image_stats(counts: np.ndarray, n_frames: int, quantiles=None) -> dict[str, np.ndarray]:
    """`get_feature_stats(samples, axis=(0, 2, 3), keepdims=True)` of `n_frames` uint8 `C h w` samples,
    from their per-channel value counts `counts` (C, 256).

    lerobot's statistics, computed from the counts instead of the pixels: min, max, count and the
    histogram quantiles (its 5000 bins between min and max, its interpolation) come out identical; mean and
    std are exact where lerobot sums 20k-pixel frames row by row in float32 (its figures drift by up to
    ~1e-3 of the mean and ~1e-2 of the std). Reducing the pixels themselves costs about 5 ms per camera
    frame at 160x120, more than decoding and encoding the frame; counting them costs 0.1 ms."""
    from lerobot.datasets.compute_stats import DEFAULT_QUANTILES

    quantiles = DEFAULT_QUANTILES if quantiles is None else quantiles
    counts = np.asarray(counts, np.int64)
    values = np.arange(counts.shape[1], dtype=np.float64)
    total = counts.sum(axis=1)  # pixels per channel (rows of lerobot's (N*h*w, C) view)
    nz = [np.flatnonzero(c) for c in counts]
    mn = np.array([v[0] for v in nz], np.float32)
    mx = np.array([v[-1] for v in nz], np.float32)
    mean = (counts @ values) / total
    var = (counts @ values**2) / total - mean**2
    stats = {
        "min": mn,
        "max": mx,
        "mean": mean.astype(np.float32),
        "std": np.sqrt(np.maximum(0.0, var)).astype(np.float32),
        "count": np.array([n_frames]),
    }
    for q in quantiles:
        key = f"q{int(q * 100):02d}"
        if total[0] < 2:  # lerobot's _compute_basic_stats: quantiles are the mean
            stats[key] = stats["mean"].copy()
            continue
        stats[key] = np.array(
            [_quantile(c, lo, hi, q * n) for c, lo, hi, n in zip(counts, mn, mx, total, strict=True)]
        )
    return {k: v if k == "count" else v.reshape(1, -1, 1, 1) for k, v in stats.items()}


def _quantile(counts: np.ndarray, lo: np.float32, hi: np.float32, target: float, bins: int = 5000):
    """RunningQuantileStats' quantile: a `bins`-bin histogram over [min, max] (its float32 edges),
    interpolated linearly inside the bin that holds the target count (numpy scalars, as lerobot returns)."""
    edges = np.linspace(lo - 1e-10, hi + 1e-10, bins + 1)
    hist, _ = np.histogram(np.arange(counts.size, dtype=np.float32), bins=edges, weights=counts)
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return edges[0]
    if idx >= len(cumsum):
        return edges[-1]
    before, inside = cumsum[idx - 1], cumsum[idx] - cumsum[idx - 1]
    if inside == 0:
        return edges[idx]
    return edges[idx] + (target - before) / inside * (edges[idx + 1] - edges[idx])


@dataclass
class _Camera:
    key: str
    path: Path
    frames: queue.Queue
    sample_at: frozenset[int]  # frame indices the stats sample (lerobot's sample_indices)
    thread: threading.Thread | None = None
    fed: int = 0
    encoded: int = 0
    packets: int = 0
    sampled: list[int] = field(default_factory=list)  # frame indices counted into `counts`
    counts: np.ndarray | None = None  # (C, 256) int64 value counts of the sampled, downsampled frames
    error: BaseException | None = None


class FrameEncoder:
    """lerobot's `StreamingVideoEncoder` interface, for conversion: blocking queues, exact frame counts,
    `compute_episode_stats`'s image stats. Call `expect(length)` before each episode's first frame: the
    stats sample by the episode's length, and the count is checked against it. Memory per camera:
    `queue_size` frames and a (3, 256) count table."""

    def __init__(self, fps: int, rgb_encoder, encoder_threads: int | None = None, queue_size: int = 8):
        self.fps = int(fps)
        self.rgb_encoder = rgb_encoder
        self.encoder_threads = encoder_threads
        self.queue_size = queue_size
        self._cams: dict[str, _Camera] = {}
        self._length: int | None = None
        self._results: dict | None = None  # close_episode()'s, until the writer collects them

    def expect(self, length: int) -> None:
        """The number of frames the next episode will have (stats sampling and the final count check)."""
        self._length = int(length)

    # -- lerobot's StreamingVideoEncoder interface (called by DatasetWriter)

    def start_episode(
        self, video_keys: list[str], temp_dir: Path, depth_video_keys: list[str] | None = None
    ) -> None:
        from lerobot.datasets.compute_stats import sample_indices

        if depth_video_keys:
            raise FailedError(f"depth cameras are not converted: {depth_video_keys}")
        length = self._length
        self.cancel_episode()  # an episode the writer never finished (as lerobot's encoder does)
        self._length = length
        if self._length is None:
            raise FailedError("FrameEncoder.expect(length) must be called before each episode")
        sample_at = frozenset(sample_indices(self._length))
        for key in video_keys:
            # The writer moves the file, then removes its folder (as it does with its own encoder's).
            path = Path(tempfile.mkdtemp(dir=temp_dir)) / f"{key.replace('/', '_')}.mp4"
            cam = _Camera(key, path, queue.Queue(maxsize=self.queue_size), sample_at)
            cam.thread = threading.Thread(target=self._encode, args=(cam,), name=f"encode {key}", daemon=True)
            cam.thread.start()
            self._cams[key] = cam

    def feed_frame(self, video_key: str, image: np.ndarray) -> None:
        cam = self._cams[video_key]
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise IngestError(f"{video_key}: expected H W 3 uint8 RGB, got {image.dtype} {image.shape}")
        # The reader hands over a fresh array per frame; the queue holds it until its turn. A full queue
        # blocks the reader until the encoder catches up: no frame is ever dropped.
        while True:
            if cam.error is not None or not cam.thread.is_alive():
                raise self._failure(cam)
            try:
                cam.frames.put(image, timeout=0.5)
                break
            except queue.Full:
                continue
        cam.fed += 1

    def finish_episode(self) -> dict[str, tuple[Path, dict]]:
        """Each camera's MP4 and its stats; the writer calls it inside `save_episode`."""
        results = self._results if self._results is not None else self.close_episode()
        self._cams, self._length, self._results = {}, None, None
        return results

    def close_episode(self) -> dict[str, tuple[Path, dict]]:
        """Flush every camera's encoder and check its frame count. Called before the writer's
        `save_episode`, so an encoder failure surfaces before any of the episode's rows are written."""
        from lerobot.datasets.compute_stats import sample_indices

        for cam in self._cams.values():
            cam.frames.put(_STOP)
        results = {}
        try:
            for cam in self._cams.values():
                cam.thread.join()
                if cam.error is not None:
                    raise self._failure(cam)
                expected = self._length
                if not (cam.fed == cam.encoded == cam.packets == expected):
                    raise FailedError(
                        f"{cam.key}: {cam.fed} frames fed, {cam.encoded} encoded, {cam.packets} packets "
                        f"written, the episode has {expected}"
                    )
                if cam.sampled != sample_indices(expected):
                    raise FailedError(f"{cam.key}: stats sampled frames {cam.sampled}, not lerobot's")
                # The writer divides by 255 and drops the leading axis, as for its own encoder's stats.
                results[cam.key] = (cam.path, image_stats(cam.counts, len(cam.sampled)))
        except BaseException:
            self.cancel_episode()
            raise
        self._results = results
        return results

    def cancel_episode(self) -> None:
        for cam in self._cams.values():
            if cam.thread.is_alive():
                self._drain(cam)
                cam.frames.put(_STOP)
        for cam in self._cams.values():
            cam.thread.join()
            shutil.rmtree(cam.path.parent, ignore_errors=True)
        self._cams, self._length, self._results = {}, None, None

    def close(self) -> None:
        self.cancel_episode()

    # -- the worker thread, one per camera and episode

    def _encode(self, cam: _Camera) -> None:
        from lerobot.datasets.compute_stats import auto_downsample_height_width

        container = stream = None
        try:
            while (rgb := cam.frames.get()) is not _STOP:
                if container is None:
                    h, w = rgb.shape[:2]
                    container, stream = open_video_stream(
                        cam.path, self.fps, self.rgb_encoder, w, h, self.encoder_threads
                    )
                t = cam.encoded
                cam.packets += encode_frame(container, stream, rgb, t, self.fps)
                cam.encoded += 1
                if t in cam.sample_at:  # lerobot's sampled frame, downsampled as lerobot does
                    small = auto_downsample_height_width(rgb.transpose(2, 0, 1))
                    if cam.counts is None:
                        cam.counts = np.zeros((small.shape[0], 256), np.int64)
                    for c, plane in enumerate(small):
                        cam.counts[c] += np.bincount(plane.ravel(), minlength=256)
                    cam.sampled.append(t)
            if container is not None:
                cam.packets += flush_stream(container, stream)
                container = None
        except BaseException as err:  # reported to the feeding thread (feed_frame / finish_episode)
            cam.error = err
            self._drain(cam)
        finally:
            if container is not None:
                container.close()

    @staticmethod
    def _drain(cam: _Camera) -> None:
        while True:
            try:
                cam.frames.get_nowait()
            except queue.Empty:
                return

    def _failure(self, cam: _Camera) -> IngestError:
        # Mostly codec options the frames do not fit (an odd size in 4:2:0): named like any bad input.
        err = cam.error
        return IngestError(
            f"{cam.key}: the {self.rgb_encoder.vcodec} encoder ({self.rgb_encoder.pix_fmt}) failed at frame "
            f"{cam.encoded}: {err if err is not None else 'its thread stopped'}",
            index=cam.encoded,
        )
