"""Annotate benchmark (tiny preset, CPU).

- `annotate_overhead`: the annotation phase's wall time (first episode to verified store and summary)
  over the time it spends decoding frames plus inside model forwards (every outermost `nn.Module` call
  of the detector, SAM2 and the teacher, timed by global forward hooks). Everything else (Python glue,
  RLE and token masks, serialisation, fsynced writes, waiting) is overhead; decoding runs on its own
  thread, overlapped with the models, which can take the ratio below 1. Start-up (imports, loading the
  models once, opening the dataset) is a fixed cost per worker, printed beside the figure, not in it.
- `annotate_rss_ratio`: peak RSS of a run over 100 short episodes over that of a run over 10 (separate
  processes, `ru_maxrss` from `wait4`): memory must not grow with the dataset.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("USE_HUB_KERNELS", "0")


class ForwardTimer:
    """Wall seconds inside outermost module forwards, per thread (nested calls are not counted twice)."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = 0
        self._local = threading.local()

    def __enter__(self) -> ForwardTimer:
        from torch.nn.modules.module import register_module_forward_hook, register_module_forward_pre_hook

        self._handles = [
            register_module_forward_pre_hook(self._pre),
            register_module_forward_hook(self._post, always_call=True),
        ]
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()

    def _pre(self, module, args):
        depth = getattr(self._local, "depth", 0)
        if depth == 0:
            self._local.t0 = time.perf_counter()
        self._local.depth = depth + 1

    def _post(self, module, args, output):
        self._local.depth -= 1
        if self._local.depth == 0:
            self.seconds += time.perf_counter() - self._local.t0
            self.calls += 1


def _dataset(root: Path, episodes: int, frames: int, size: tuple[int, int]) -> Path:
    from sam3d.demo.sample import make_episode, write_lerobot_dataset

    if not (root / "meta" / "info.json").is_file():
        cams = {"observation.images.front": size}
        write_lerobot_dataset(
            root, [make_episode(seed=i, n_frames=frames, cameras=cams) for i in range(episodes)]
        )
    return root


def overhead(tmp: Path, episodes: int, frames: int) -> float:
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    ds = _dataset(tmp / "overhead_ds", episodes, frames, (96, 128))
    cfg = AnnotateConfig(dataset=str(ds), out=tmp / "overhead_store", preset="tiny", progress=False)
    t0 = time.perf_counter()
    with ForwardTimer() as fwd:
        summary = run(cfg, echo=lambda *a: None)
    total = time.perf_counter() - t0
    sec = summary["seconds"]
    wall, decode = sec["wall"], sec["decode"]
    ratio = wall / (decode + fwd.seconds)
    print(
        f"overhead run: {summary['episodes']} episodes, {summary['camera_frames']} camera-frames; wall {wall:.2f} s, "
        f"decode {decode:.2f} s, model forwards {fwd.seconds:.2f} s ({fwd.calls} calls); stage seconds "
        f"{ {k: sec[k] for k in ('detector', 'segmenter', 'teacher', 'write')} }; start-up (not in the ratio) "
        f"{total - wall:.2f} s"
    )
    return ratio


def _child(dataset: str, out: str, stop: int | None) -> None:
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.plan import EpisodeRange
    from sam3d.annotate.pipeline.run import run

    cfg = AnnotateConfig(
        dataset=dataset, out=Path(out), preset="tiny", progress=False, episodes=EpisodeRange(0, stop)
    )
    s = run(cfg, echo=lambda *a: None)
    assert s["verify"] == 0, s


def peak_rss_mb(dataset: Path, out: Path, stop: int | None) -> float:
    cmd = [sys.executable, __file__, "--child", str(dataset), str(out), str(stop or 0)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise RuntimeError(f"child run failed: {proc.stderr.read().decode()[-2000:]}")
    return usage.ru_maxrss / 1024  # KiB on Linux


def rss_ratio(tmp: Path, small: int, large: int, frames: int) -> float:
    ds = _dataset(tmp / "rss_ds", large, frames, (48, 64))
    rss_small = peak_rss_mb(ds, tmp / "rss_small", small)
    rss_large = peak_rss_mb(ds, tmp / "rss_large", None)
    print(
        f"peak RSS: {small} episodes {rss_small:.0f} MiB, {large} episodes {rss_large:.0f} MiB "
        f"({frames} frames each)"
    )
    return rss_large / rss_small


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6, help="overhead run: episodes")
    p.add_argument("--frames", type=int, default=16, help="overhead run: frames per episode")
    p.add_argument("--rss-small", type=int, default=10)
    p.add_argument("--rss-large", type=int, default=100)
    p.add_argument("--rss-frames", type=int, default=3)
    p.add_argument(
        "--work", type=Path, default=None, help="keep datasets and stores here (default: a temp dir)"
    )
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        _child(args.child[0], args.child[1], int(args.child[2]) or None)
        return
    tmp = args.work or Path(tempfile.mkdtemp(prefix="sam3d_bench_annotate_"))
    os.environ.setdefault("SAM3D_CACHE", str(tmp / "cache"))
    from sam3d.annotate.grounding.tiny import build_tiny
    from sam3d.annotate.pipeline.build import ensure_tiny_teacher
    from sam3d.annotate.pipeline.config import default_models_dir

    build_tiny(default_models_dir())
    ensure_tiny_teacher(default_models_dir())
    for d in ("overhead_store", "rss_small", "rss_large"):
        shutil.rmtree(tmp / d, ignore_errors=True)
    try:
        x = overhead(tmp, args.episodes, args.frames)
        print(f"BENCH annotate_overhead={x:.3f} target=<=1.25 {'PASS' if x <= 1.25 else 'FAIL'}")
        r = rss_ratio(tmp, args.rss_small, args.rss_large, args.rss_frames)
        print(f"BENCH annotate_rss_ratio={r:.3f} target=<=1.1 {'PASS' if r <= 1.1 else 'FAIL'}")
    finally:
        if args.work is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
