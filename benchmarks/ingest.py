"""Ingest benchmark: memory bounded by one episode, and conversion throughput.

    BENCH ingest_rss_ratio=<x> target=<=1.2 PASS|FAIL
        Peak RSS of `sam3d ingest convert` (bag -> LeRobot v3, lerobot's writer) on a bag 10x longer (10x the
        episodes) over the same on the short bag. Each conversion runs in a fresh process; the RSS of a
        process that only imports the same modules is printed beside it.
    BENCH ingest_convert_fps=<x> target=>=10 PASS|FAIL
        Frames (synced, all cameras) written per second by the conversion of the long bag, lerobot's video
        encoding and stats included, next to a bare rosbags AnyReader read + deserialise + decode (numpy /
        OpenCV) of every camera message of the same file, in frames per second. The target is real time
        for the recording (10 fps): converting never falls behind recording. Most of the time is lerobot's
        writer (per-episode image stats, encoding, parquet); the reading side is the bare figure's order.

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
    from sam3d.annotate.ingest.convert import ConvertConfig, run

    t0 = time.perf_counter()
    report = run(ConvertConfig(src=bag, out=Path(out), mapping=Path(mapping)))
    return {"seconds": time.perf_counter() - t0, "frames": report.frames, "rss_mb": peak_rss_mb()}


def child_imports() -> dict:
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    import sam3d.annotate.ingest.convert  # noqa: F401
    import sam3d.annotate.ingest.ros  # noqa: F401

    return {"rss_mb": peak_rss_mb()}


def child_bare(bag: str) -> dict:
    """What rosbags alone costs: open, deserialise every camera message, decode its pixels."""
    import cv2
    import numpy as np
    from rosbags.highlevel import AnyReader

    t0 = time.perf_counter()
    n = 0
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic.startswith("/camera/")]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("CompressedImage"):
                img = cv2.imdecode(msg.data, cv2.IMREAD_COLOR)[..., ::-1]
            else:
                img = msg.data.reshape(msg.height, msg.width, 3)
            n += int(np.asarray(img).shape[0] > 0)
    return {"seconds": time.perf_counter() - t0, "messages": n}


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
        long = run_child("convert", str(tmp / "long"), str(tmp / "m.toml"), str(tmp / "out_long"))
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
        f"{long['frames']} frames x {len(CAMERAS)} cameras in {long['seconds']:.1f} s; bare rosbags read+decode "
        f"of the same file: {bare_fps:.0f} frames/s ({bare['messages']} images in {bare['seconds']:.2f} s)",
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
        result = {"convert": child_convert, "imports": child_imports, "bare": child_bare}[kind](*rest)
        print(json.dumps(result))
        sys.exit(0)
    sys.exit(main())
