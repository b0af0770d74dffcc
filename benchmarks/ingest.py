"""Ingest benchmark: memory bounded by one episode, conversion throughput, and how close it is to the codecs.

    BENCH ingest_rss_ratio=<x> target=<=1.2 PASS|FAIL
        Peak RSS of `sam3d ingest convert` (bag -> LeRobot v3, lerobot's writer) on a bag 10x longer (10x the
        episodes) over the same on the short bag. Each conversion runs in a fresh process; the RSS of a
        process that only imports the same modules is printed beside it.
    BENCH ingest_convert_fps=<x> target=>=10 PASS|FAIL
        Frames (synced, all cameras) written per second by the conversion of the long bag (the modules
        imported first; their import time is printed beside), video encoding, stats and parquet included,
        next to a bare rosbags AnyReader read + deserialise + decode (numpy / OpenCV) of every camera message
        of the same file, in frames per second. The target is real time for the recording (10 fps):
        converting never falls behind recording.
    BENCH ingest_vs_codec_bound=<x> target=>=0.5 PASS|FAIL
        That conversion's frames/s over the frames/s of decode + encode of the same frames, in the same
        run: the synced frames decoded by the ingest reader (`Episode.frame_sets`, as convert reads them),
        each camera's frames encoded by PyAV alone on one thread, one stream per camera, with the
        conversion's codec options (H.264 4:4:4 CRF 18, lerobot's GOP). The codec-bound process runs just
        before and just after the conversion; the faster of the two is the bound (on a shared machine the
        load drifts). Above 0.5, lerobot's writer (parquet, metadata, stats, chunked videos) and the
        per-episode encoders cost less than the decode and the encode themselves. The note also gives the
        same bound with the bare rosbags decode (no sync, no episode split) and the ratio against it.

The bags are ROS 2 bags in MCAP storage written by rosbags from the synthetic scenes: two cameras (rgb8
raw 120x160 and JPEG 120x160), JointState, Float32MultiArray action, String instruction, 10 fps.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # tests/fixtures: the fixture writers

CAMERAS = {"observation.images.front": (120, 160), "observation.images.wrist": (120, 160)}
ENCODINGS = {"observation.images.front": "rgb8", "observation.images.wrist": "jpeg"}
FRAMES_PER_EPISODE = 40
SHORT_EPISODES = 3
MAPPING = """
[[cameras]]
topic = "/camera/front/image_raw"
key = "observation.images.front"

[[cameras]]
topic = "/camera/wrist/image_raw/compressed"
key = "observation.images.wrist"

[state]
topic = "/joint_states"

[action]
topic = "/action"

[instruction]
topic = "/instruction"

[episodes]
split = "gap"
gap_s = 1.0
"""


def bench(name: str, value: float, op: str, target: float, note: str = "") -> bool:
    ok = value <= target if op == "<=" else value >= target
    print(
        f"BENCH {name}={value:.4g} target={op}{target:g} {'PASS' if ok else 'FAIL'}"
        + (f"  # {note}" if note else "")
    )
    return ok


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def write_bag(path: Path, n_episodes: int) -> int:
    from fixtures.bags import write_ros2_bag
    from sam3d.demo.sample import make_episode

    # Four distinct scenes, repeated: the bag's length, not its variety, is what is measured.
    scenes = [make_episode(seed=i, n_frames=FRAMES_PER_EPISODE, cameras=CAMERAS) for i in range(4)]
    write_ros2_bag(path, [scenes[i % 4] for i in range(n_episodes)], storage="mcap", encodings=ENCODINGS)
    return n_episodes * FRAMES_PER_EPISODE


# -- children: each measurement in a fresh process, so imports and allocator state are the same


def child_convert(bag: str, mapping: str, out: str) -> dict:
    t0 = time.perf_counter()
    child_imports()
    from sam3d.annotate.ingest.convert import ConvertConfig, run

    t1 = time.perf_counter()
    report = run(ConvertConfig(src=bag, out=Path(out), mapping=Path(mapping)))
    return {
        "seconds": time.perf_counter() - t1,
        "import_seconds": t1 - t0,
        "frames": report.frames,
        "rss_mb": peak_rss_mb(),
    }


def child_imports() -> dict:
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    import sam3d.annotate.ingest.convert  # noqa: F401
    import sam3d.annotate.ingest.ros  # noqa: F401

    return {"rss_mb": peak_rss_mb()}


def read_camera_images(bag: str):
    """(topic, H W 3 uint8 RGB) for every camera message: rosbags read + deserialise + decode."""
    import cv2
    import numpy as np
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic.startswith("/camera/")]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("CompressedImage"):
                img = cv2.imdecode(msg.data, cv2.IMREAD_COLOR)[..., ::-1]
            else:
                img = msg.data.reshape(msg.height, msg.width, 3)
            yield conn.topic, np.ascontiguousarray(img)


def child_bare(bag: str) -> dict:
    """What rosbags alone costs: open, deserialise every camera message, decode its pixels."""
    t0 = time.perf_counter()
    n = sum(int(img.shape[0] > 0) for _, img in read_camera_images(bag))
    return {"seconds": time.perf_counter() - t0, "messages": n}


def source_frames(bag: str, mapping: str):
    """(camera, H W 3 uint8 RGB) for every synced frame, decoded by the ingest reader as convert reads it."""
    from sam3d.annotate.ingest import open_source

    for ep in open_source(bag, Path(mapping)).episodes():
        for frames in ep.frame_sets():
            yield from frames.items()


def child_codec(bag: str, mapping: str, out: str, decode: str) -> dict:
    """The codec bound: every camera's frames decoded (`decode`: "source", the ingest reader's decode of
    the synced frames; "bare", the bare rosbags read + decode) and encoded by PyAV with the conversion's
    options, one stream per camera, on this thread: no lerobot, no writer, no worker thread."""
    child_imports()
    from sam3d.annotate.ingest.convert import ConvertConfig, encoder_threads, video_encoder
    from sam3d.annotate.ingest.encode import encode_frame, flush_stream, open_video_stream

    encoder = video_encoder(ConvertConfig(src=bag, out=Path(out)))
    fps = 10
    t0 = time.perf_counter()
    streams: dict = {}
    frames = source_frames(bag, mapping) if decode == "source" else read_camera_images(bag)
    for camera, img in frames:
        if camera not in streams:
            path = Path(out) / f"camera{len(streams)}.mp4"
            path.parent.mkdir(parents=True, exist_ok=True)
            threads = encoder_threads(len(CAMERAS))  # the conversion's codec options, threads included
            streams[camera] = [*open_video_stream(path, fps, encoder, img.shape[1], img.shape[0], threads), 0]
        entry = streams[camera]
        encode_frame(entry[0], entry[1], img, entry[2], fps)
        entry[2] += 1
    for container, stream, _ in streams.values():
        flush_stream(container, stream)
    return {
        "seconds": time.perf_counter() - t0,
        "images": sum(n for *_, n in streams.values()),
        "cameras": len(streams),
        "codec": f"{encoder.vcodec} {encoder.pix_fmt} crf {encoder.crf} g {encoder.g}",
    }


def run_child(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"child {args[0]} failed with exit code {out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="sam3d-bench-ingest-") as tmp:
        tmp = Path(tmp)
        (tmp / "m.toml").write_text(MAPPING)
        short_frames = write_bag(tmp / "short", SHORT_EPISODES)
        long_frames = write_bag(tmp / "long", 10 * SHORT_EPISODES)
        size = {k: sum(f.stat().st_size for f in (tmp / k).iterdir()) / 2**20 for k in ("short", "long")}
        base = run_child("imports")
        short = run_child("convert", str(tmp / "short"), str(tmp / "m.toml"), str(tmp / "out_short"))
        args = (str(tmp / "long"), str(tmp / "m.toml"))
        codec = [run_child("codec", *args, str(tmp / "codec0"), "source")]
        long = run_child("convert", *args, str(tmp / "out_long"))
        codec.append(run_child("codec", *args, str(tmp / "codec1"), "source"))
        codec_bare = run_child("codec", *args, str(tmp / "codec2"), "bare")
        bare = run_child("bare", str(tmp / "long"))
    assert short["frames"] == short_frames and long["frames"] == long_frames, (short, long)
    ok = bench(
        "ingest_rss_ratio",
        long["rss_mb"] / short["rss_mb"],
        "<=",
        1.2,
        f"peak RSS {long['rss_mb']:.0f} MiB on {long_frames} frames ({size['long']:.0f} MiB bag) vs "
        f"{short['rss_mb']:.0f} MiB on {short_frames} frames ({size['short']:.1f} MiB); imports alone "
        f"{base['rss_mb']:.0f} MiB",
    )
    fps = long["frames"] / long["seconds"]
    bare_fps = bare["messages"] / len(CAMERAS) / bare["seconds"]
    ok &= bench(
        "ingest_convert_fps",
        fps,
        ">=",
        10,
        f"{long['frames']} frames x {len(CAMERAS)} cameras in {long['seconds']:.1f} s (imports before: "
        f"{long['import_seconds']:.1f} s); bare rosbags read+decode of the same file: {bare_fps:.0f} "
        f"frames/s ({bare['messages']} images in {bare['seconds']:.2f} s)",
    )
    best = min(codec, key=lambda c: c["seconds"])
    assert best["images"] == codec_bare["images"] == long_frames * len(CAMERAS), (best, codec_bare)
    codec_fps = best["images"] / best["cameras"] / best["seconds"]
    bare_codec_fps = codec_bare["images"] / codec_bare["cameras"] / codec_bare["seconds"]
    ok &= bench(
        "ingest_vs_codec_bound",
        fps / codec_fps,
        ">=",
        0.5,
        f"conversion {fps:.0f} frames/s over decode+encode of the same frames {codec_fps:.0f} frames/s (the "
        f"reader's decode, PyAV's {best['codec']}; the faster of "
        f"{' and '.join(f'{c["seconds"]:.2f}' for c in codec)} s); with the bare rosbags decode instead: "
        f"{bare_codec_fps:.0f} frames/s, ratio {fps / bare_codec_fps:.2f}",
    )
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, *rest = args.child
        children = {
            "convert": child_convert,
            "imports": child_imports,
            "bare": child_bare,
            "codec": child_codec,
        }
        result = children[kind](*rest)
        print(json.dumps(result))
        sys.exit(0)
    sys.exit(main())
