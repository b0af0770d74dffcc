"""Annotate benchmark: the annotation phase's overhead and memory (tiny preset, CPU), and stage one's
throughput per stage on a device.

- `annotate_overhead`: the annotation phase's wall time (first episode to verified store and summary)
  over the time it spends decoding frames plus inside model forwards (every outermost `nn.Module` call
  of the detector, SAM2 and the teacher, timed by global forward hooks). Everything else (Python glue,
  RLE and token masks, serialisation, fsynced writes, waiting) is overhead; decoding runs on its own
  thread, overlapped with the models, which can take the ratio below 1. Start-up (imports, loading the
  models once, opening the dataset) is a fixed cost per worker, printed beside the figure, not in it.
- `annotate_rss_ratio`: peak RSS of a run over 100 short episodes over that of a run over 10 (separate
  processes, `ru_maxrss` from `wait4`): memory must not grow with the dataset.
- Stage figures (`STAGE` lines, no target): camera-frames/s of the detector (`detect`, batched), SAM2's
  box prompt (`box_masks_on_device`), SAM2 video propagation (seed + `step_on_device`, image features in
  batches) and the whole grounding step on one camera (K = 25, masks -> RLE -> token masks), each through
  the wrappers the step runs, pre- and post-processing included, and the share of each stage's wall time
  spent outside the networks' forwards (pre/post-processing, host transfers, Python). By default the tiny
  preset at 96 x 128 on `--device` (cpu): it checks the path, its figures say nothing about a GPU.
  `--device cuda --real`: Grounding DINO base and SAM2.1 hiera-large with random weights (speed does not
  depend on the values) at their real input sizes, on real-size camera frames (`--frame-size`, 480x640),
  bf16, batch 16; the figures are also written as JSON (`--figures`, default
  `sam3d.annotate.pipeline.dryrun.figures_path()`), which `sam3d annotate --dry-run` then uses.
  `--real` skips the overhead and RSS runs.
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

import numpy as np  # noqa: E402


class ForwardTimer:
    """Wall seconds inside outermost module forwards, per thread (nested calls are not counted twice).
    `sync` (e.g. `torch.cuda.synchronize`) is called at each outermost forward's start and end, so that
    queued GPU work is charged to the side of the boundary that issued it."""

    def __init__(self, sync=None):
        self.seconds = 0.0
        self.calls = 0
        self._sync = sync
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
            if self._sync:
                self._sync()
            self._local.t0 = time.perf_counter()
        self._local.depth = depth + 1

    def _post(self, module, args, output):
        self._local.depth -= 1
        if self._local.depth == 0:
            if self._sync:
                self._sync()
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


STAGES = ("detector", "segmenter_box", "segmenter_video", "grounding_step")


def _stage_models(device: str, real: bool, batch: int, tiny_dir: Path | None = None):
    from sam3d.device import resolve_device, resolve_dtype

    dev = resolve_device(device)
    if real:
        from sam3d.annotate.grounding.tiny import real_size_models

        return (*real_size_models(dev, resolve_dtype("auto", dev), batch_size=batch), dev)
    from sam3d.annotate.grounding.detect import load_detector
    from sam3d.annotate.grounding.segment import load_segmenter
    from sam3d.annotate.grounding.tiny import build_tiny
    from sam3d.annotate.pipeline.config import default_models_dir

    paths = build_tiny(tiny_dir or default_models_dir())
    det = load_detector(paths.detector, device=dev, batch_size=batch)
    return det, load_segmenter(paths.segmenter, device=dev, batch_size=batch), dev


def stage_figures(
    device: str = "cpu",
    real: bool = False,
    batch: int = 16,
    frames: int = 64,
    size=(480, 640),
    repeats: int = 3,
    tiny_dir: Path | None = None,
) -> dict:
    """Per stage: camera-frames/s and the share of wall time outside model forwards (see the docstring)."""
    import torch

    from sam3d.annotate.grounding.step import GroundingConfig, GroundingEpisode, GroundingStep
    from sam3d.demo.sample import make_episode
    from sam3d.schemas.records import EpisodeSubtasks, Subtask

    det, seg, dev = _stage_models(device, real, batch, tiny_dir)
    cuda = dev.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else None
    h, w = size
    cam = "observation.images.front"
    video = make_episode(seed=0, n_frames=frames, task=0, cameras={cam: (h, w)}).frames[cam]  # T H W 3 uint8
    batch_frames = [video[i % frames] for i in range(batch)]
    box = (w * 0.3, h * 0.3, w * 0.6, h * 0.7)
    seed_mask = np.zeros((h, w), bool)
    seed_mask[int(h * 0.3) : int(h * 0.7), int(w * 0.3) : int(w * 0.6)] = True
    subtasks = EpisodeSubtasks(
        episode_index=0,
        instruction="pick up the red cube",
        length=frames,
        backend="rules",
        assignment="single",
        subtasks=[
            Subtask(text="pick up the red cube", target="red cube", start_frame=0, end_frame=frames - 1)
        ],
    )
    step = GroundingStep(det, seg, GroundingConfig(box_threshold=0.0, text_threshold=0.0, redetect_every=25))
    episode = GroundingEpisode(0, subtasks, {cam: video}, [cam])

    def propagate():
        tr = seg.open_track(video, 0, frames)
        tr.seed(0, seed_mask)
        for t in range(1, frames):
            tr.step_on_device(t)

    work = {
        "detector": (
            lambda: det.detect(batch_frames, "red cube", box_threshold=0.0, text_threshold=0.0),
            batch,
        ),
        "segmenter_box": (lambda: seg.box_masks_on_device(batch_frames, [box] * batch), batch),
        "segmenter_video": (propagate, frames),
        "grounding_step": (lambda: step.ground(episode), frames),
    }
    out: dict = {}
    for name, (fn, n) in work.items():
        fn()  # warm-up (allocator, kernels' autotuning)
        runs = []
        for _ in range(repeats):
            if sync:
                sync()
            t0 = time.perf_counter()
            with ForwardTimer(sync) as fwd:
                fn()
                if sync:
                    sync()
            runs.append((time.perf_counter() - t0, fwd.seconds))
        wall, inside = sorted(runs)[len(runs) // 2]
        out[name] = {
            "camera_frames_per_s": round(n / wall, 3),
            "outside_forward": round(max(0.0, 1.0 - inside / wall), 4),
            "frames": n,
            "seconds": round(wall, 4),
        }
    gpu = torch.cuda.get_device_name(torch.device(dev)) if cuda else None
    dtype = det.dtype if det.dtype is not None else torch.float32
    return {
        "version": 1,
        "models": "real" if real else "tiny",
        "device": dev,
        "gpu": gpu,
        "frame_size": [h, w],
        "batch": batch,
        "dtype": str(dtype).removeprefix("torch."),
        "torch": torch.__version__,
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "stages": out,
    }


def print_stage_figures(fig: dict) -> None:
    where = fig["gpu"] or fig["device"]
    print(
        f"stage figures: {fig['models']} models, {fig['frame_size'][0]}x{fig['frame_size'][1]} camera frames, "
        f"batch {fig['batch']}, {fig['dtype']}, {where}"
    )
    for name, s in fig["stages"].items():
        print(
            f"STAGE {name} camera_frames_per_s={s['camera_frames_per_s']:.2f} "
            f"outside_forward={100 * s['outside_forward']:.1f}% ({s['frames']} frames in {s['seconds']:.3f} s)"
        )


def write_stage_figures(fig: dict, path: Path) -> Path:
    from sam3d.schemas.fileio import atomic_write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, fig)
    return path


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
    p.add_argument("--device", default="cpu", help="device of the stage figures (cpu, cuda, cuda:1, auto)")
    p.add_argument(
        "--real",
        action="store_true",
        help="stage figures only, of the real-size models on real-size frames (a CUDA GPU; writes --figures)",
    )
    p.add_argument("--frame-size", default="480x640", help="--real: camera frame size HxW")
    p.add_argument("--stage-frames", type=int, default=None, help="frames of the propagation and step runs")
    p.add_argument("--batch", type=int, default=16, help="batch of the detector and box-prompt runs")
    p.add_argument(
        "--figures",
        type=Path,
        default=None,
        help="write the stage figures here (--real: default dryrun's file)",
    )
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        _child(args.child[0], args.child[1], int(args.child[2]) or None)
        return
    if args.real:
        import torch

        if args.device.startswith("cuda") and not torch.cuda.is_available():
            sys.exit("--real --device cuda needs a CUDA GPU")
        h, w = (int(v) for v in args.frame_size.lower().split("x"))
        fig = stage_figures(args.device, True, args.batch, args.stage_frames or 64, (h, w))
        print_stage_figures(fig)
        from sam3d.annotate.pipeline.dryrun import figures_path

        print(f"figures written to {write_stage_figures(fig, args.figures or figures_path())}")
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
        # The stage path on the tiny preset, small frames: checks it runs; the GPU figures need --real.
        fig = stage_figures(args.device, False, 4, args.stage_frames or 8, (96, 128), repeats=1)
        print_stage_figures(fig)
        if args.figures:
            write_stage_figures(fig, args.figures)
    finally:
        if args.work is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
