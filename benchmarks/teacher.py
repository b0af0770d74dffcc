"""Teacher throughput (random weights of the real architectures; speed does not depend on the values).

    BENCH teacher_tiny_cpu_images_per_s=<x> target=>=2 PASS|FAIL
        The tiny teacher (518 px, 37x37, width 64, 2 blocks), whole target path (preprocess, network,
        resampling, normalise, mask), CPU, batch 8. Target: the demo's few hundred frames in minutes.
    BENCH teacher_vitl_cpu_images_per_s=<x> target=>=0.05 PASS|FAIL      (--real)
        ViT-L/14-reg4 at 518 px, network only, CPU fp32, batch 1 (DESIGN.md measured ~12 s per image here).
    BENCH teacher_vitl_gpu_images_per_s=<x> target=>=150 PASS|FAIL       (--real, CUDA only)
        The same at bf16 autocast, batch 64 (DESIGN.md's estimate 150-400 images/s on an H100).

`--real` builds the 304M-parameter model (about 1.2 GB), so it is opt-in; `make bench` runs the tiny one.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def bench(name: str, value: float, op: str, target: float, note: str = "") -> bool:
    ok = value <= target if op == "<=" else value >= target
    print(
        f"BENCH {name}={value:.4g} target={op}{target:g} {'PASS' if ok else 'FAIL'}"
        + (f"  # {note}" if note else ""),
        flush=True,
    )
    return ok


def tiny(tmp: Path) -> bool:
    from sam3d.annotate.teacher import TargetConfig, load_teacher, write_random_teacher
    from sam3d.demo.sample import make_episode
    from sam3d.schemas.grid import token_mask
    from sam3d.schemas.manifest import StudentGrid, TokenMaskRule

    teacher = load_teacher(write_random_teacher(tmp / "tiny", "tiny"))
    ep = make_episode(seed=0, n_frames=16, cameras={"observation.images.image": (256, 256)})
    frames = list(ep.frames["observation.images.image"])
    grid = StudentGrid()
    tms = np.stack(
        [
            token_mask(ep.masks["observation.images.image"][ep.target_of_frame(t)][t], grid, TokenMaskRule())
            for t in range(ep.length)
        ]
    )
    tms[:, 100:110] = True  # every frame goes through the network
    teacher.targets(frames[:8], tms[:8], grid, TargetConfig(batch_size=8))  # warm-up
    t0 = time.perf_counter()
    teacher.targets(frames, tms, grid, TargetConfig(batch_size=8))
    ips = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for f, m in zip(frames[:4], tms[:4], strict=True):
        teacher.targets([f], m[None], grid, TargetConfig(batch_size=1))
    ips1 = 4 / (time.perf_counter() - t0)
    return bench(
        "teacher_tiny_cpu_images_per_s",
        ips,
        ">=",
        2.0,
        f"batch 8, {torch.get_num_threads()} threads; batch 1: {ips1:.2f} images/s; "
        f"load average {os.getloadavg()[0]:.1f}",
    )


def real() -> bool:
    from sam3d.annotate.teacher import PRESETS
    from sam3d.annotate.teacher.arch import ProjectionArch, TeacherModel

    t0 = time.perf_counter()
    model = TeacherModel(PRESETS["vit-l"], ProjectionArch()).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"# built ViT-L/14-reg4 + SAM 3D projection ({n_params / 1e6:.1f}M parameters) in "
        f"{time.perf_counter() - t0:.1f}s",
        flush=True,
    )
    ok = True
    x = torch.randn(1, 3, 518, 518)
    with torch.inference_mode():
        model(x)  # warm-up
        times, cpu = [], []
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            out = model(x)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    assert out.shape == (1, 37 * 37, 1024)
    sec = float(np.median(times))
    ok &= bench(
        "teacher_vitl_cpu_images_per_s",
        1.0 / sec,
        ">=",
        0.05,
        f"fp32, batch 1, {torch.get_num_threads()} threads, {sec:.1f} s per image (median of 3), "
        f"{float(np.median(cpu)):.1f} CPU-s per image, load average {os.getloadavg()[0]:.1f}",
    )
    if torch.cuda.is_available():
        model = model.cuda()
        x = torch.randn(64, 3, 518, 518, device="cuda")
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16):
            for _ in range(2):
                model(x)
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            n = 5
            for _ in range(n):
                model(x)
            torch.cuda.synchronize()
        ips = n * 64 / (time.perf_counter() - t0)
        ok &= bench(
            "teacher_vitl_gpu_images_per_s",
            ips,
            ">=",
            150,
            f"bf16 autocast, batch 64, {torch.cuda.get_device_name()}",
        )
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--real", action="store_true", help="also time the real-size ViT-L (CPU, and GPU when present)"
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sam3d-bench-teacher-") as d:
        ok = tiny(Path(d))
    if args.real:
        ok &= real()
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
