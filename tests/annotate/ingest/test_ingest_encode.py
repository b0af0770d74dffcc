"""Frames from the decoder straight into PyAV (`annotate/ingest/encode.py`): every frame of every episode
comes back through lerobot's own reader, at >= 40 dB, with lerobot's image stats; nothing is dropped."""

import math
from pathlib import Path

import av
import numpy as np
import pytest

from fixtures.bags import BAG_MAPPING, jpeg_roundtrip, psnr
from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.convert import ConvertConfig, run, video_encoder
from sam3d.annotate.ingest.encode import FrameEncoder, image_stats


@pytest.fixture(scope="module")
def converted(tmp_path_factory, ros2_mcap_bag):
    tmp = tmp_path_factory.mktemp("encode")
    (tmp / "m.toml").write_text(BAG_MAPPING)
    out = tmp / "dataset"
    report = run(ConvertConfig(src=str(ros2_mcap_bag.path), out=out, mapping=tmp / "m.toml"))
    return out, report


def test_lerobot_reads_every_frame_of_every_episode_at_40_db(converted, bag_episodes):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, report = converted
    ds = LeRobotDataset("local/dataset", root=out, video_backend="pyav")
    lengths = [e.length for e in bag_episodes]
    assert [int(r["length"]) for r in ds.meta.episodes] == lengths and report.frames == sum(lengths)
    info = ds.meta.features["observation.images.front"]["info"]
    assert (info["video.codec"], info["video.pix_fmt"], info["video.fps"]) == ("h264", "yuv444p", 10)
    worst = math.inf
    seen = [[] for _ in lengths]
    for i in range(len(ds)):  # lerobot's own __getitem__: its timestamp checks pass for every frame
        item = ds[i]
        ep, t = int(item["episode_index"]), int(item["frame_index"])
        seen[ep].append(t)
        for key in ds.meta.video_keys:
            img = (item[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            src = bag_episodes[ep].frames[key][t]
            worst = min(worst, psnr(img, jpeg_roundtrip(src) if key.endswith("side") else src))
    assert seen == [list(range(n)) for n in lengths]
    assert worst >= 40.0, f"worst frame PSNR {worst:.1f} dB at CRF 18, 4:4:4"

    # No frame dropped: each chunk file holds exactly the episodes' frames, in their from/to windows.
    for key in ds.meta.video_keys:
        with av.open(str(out / ds.meta.get_video_file_path(0, key))) as f:
            times = [float(fr.time) for fr in f.decode(video=0)]
        assert len(times) == sum(lengths)
        for row, n in zip(ds.meta.episodes, lengths, strict=True):
            lo, hi = row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]
            assert sum(lo - 1e-6 <= t < hi - 1e-6 for t in times) == n
            assert hi - lo == pytest.approx(n / ds.meta.fps)


def test_episode_stats_are_lerobots(converted, bag_episodes):
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

    out, _ = converted
    rows = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    key = "observation.images.front"
    for row, syn in zip(rows, bag_episodes, strict=True):
        frames = syn.frames[key]
        samples = np.stack(
            [auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in sample_indices(len(frames))]
        )
        ref = get_feature_stats(samples, axis=(0, 2, 3), keepdims=True)  # what lerobot's PNG path computes
        exact = samples.transpose(1, 0, 2, 3).reshape(3, -1).astype(np.float64)
        got = {k: np.asarray(row[f"stats/{key}/{k}"]) for k in ref}
        for k in ("min", "max", "q01", "q10", "q50", "q90", "q99"):
            np.testing.assert_allclose(got[k].ravel(), ref[k].ravel() / 255.0, rtol=1e-6, err_msg=k)
        assert got["count"].tolist() == [len(frames)]
        np.testing.assert_allclose(got["mean"].ravel() * 255, exact.mean(1), rtol=1e-6)
        np.testing.assert_allclose(got["std"].ravel() * 255, exact.std(1), rtol=1e-5)
        np.testing.assert_allclose(got["mean"].ravel(), ref["mean"].ravel() / 255.0, rtol=2e-2)


def test_image_stats_equal_get_feature_stats():
    from lerobot.datasets.compute_stats import get_feature_stats

    rng = np.random.default_rng(0)
    for shape in ((40, 3, 30, 20), (1, 3, 1, 2), (1, 3, 1, 1)):
        a = rng.integers(0, 256, shape, dtype=np.uint8)
        a[:, 2] = a[:, 2] // 64 * 64 + 7  # a few distinct values: quantiles fall on bin edges
        counts = np.stack([np.bincount(a[:, c].ravel(), minlength=256) for c in range(3)])
        ref, got = get_feature_stats(a, axis=(0, 2, 3), keepdims=True), image_stats(counts, shape[0])
        assert set(got) == set(ref)
        for k in ref:
            assert got[k].shape == ref[k].shape, k
            if k in ("mean", "std"):  # lerobot's float32 sum of squares is no longer exact at 24k pixels
                np.testing.assert_allclose(got[k], ref[k], rtol=1e-3, err_msg=k)
            else:  # min, max, count and the histogram quantiles: to the last bit
                np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def _decoded_count(path: Path) -> int:
    with av.open(str(path)) as f:
        return sum(1 for _ in f.decode(video=0))


def test_full_queue_blocks_instead_of_dropping(tmp_path):
    enc = FrameEncoder(10, video_encoder(ConvertConfig(src="x", out=tmp_path)), queue_size=1)
    frames = [np.full((16, 24, 3), i * 4, np.uint8) for i in range(60)]
    enc.expect(len(frames))
    enc.start_episode(["cam"], tmp_path)
    for f in frames:
        enc.feed_frame("cam", f)
    enc.close_episode()
    (path, stats) = enc.finish_episode()["cam"]
    assert _decoded_count(path) == 60 and stats["count"].tolist() == [60]
    assert stats["max"].ravel().tolist() == [236.0] * 3


def test_encoder_failure_names_the_camera_and_leaves_nothing(tmp_path):
    cfg = ConvertConfig(src="x", out=tmp_path, pix_fmt="yuv420p")  # 4:2:0 needs even sizes
    enc = FrameEncoder(10, video_encoder(cfg))
    enc.expect(5)
    enc.start_episode(["observation.images.odd"], tmp_path)
    with pytest.raises(IngestError, match=r"observation\.images\.odd: the h264 encoder \(yuv420p\) failed"):
        for _ in range(5):
            enc.feed_frame("observation.images.odd", np.zeros((15, 21, 3), np.uint8))
        enc.close_episode()
    enc.cancel_episode()
    assert list(tmp_path.iterdir()) == []

    enc = FrameEncoder(10, video_encoder(ConvertConfig(src="x", out=tmp_path)))
    enc.expect(3)  # the episode promised 3 frames, 2 came: refused, never written short
    enc.start_episode(["cam"], tmp_path)
    for _ in range(2):
        enc.feed_frame("cam", np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(Exception, match="2 frames fed"):
        enc.close_episode()
    assert list(tmp_path.iterdir()) == []
