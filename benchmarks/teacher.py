"""Teacher throughput (random weights of the real architectures; speed does not depend on the values).

    BENCH teacher_tiny_cpu_images_per_s=<x> target=>=2 PASS|FAIL
        The tiny teacher (518 px, 37x37, width 64, 2 blocks), whole target path (preprocess, network,
        resampling, normalise, mask), CPU, batch 8. Target: the demo's few hundred frames in minutes.
    BENCH teacher_vitl_cpu_images_per_s=<x> target=>=0.05 PASS|FAIL      (--real)
        ViT-L/14-reg4 at 518 px, network only, CPU fp32, batch 1 (DESIGN.md measured ~12 s per image here).
    BENCH teacher_vitl_gpu_images_per_s=<x> target=>=150 PASS|FAIL       (--real, CUDA only)
        The same at bf16 autocast, batch 64 (DESIGN.md's estimate 150-400 images/s on an H100).

    BENCH teacher_crop_parity_<dtype>=<x> target=<=<tol> PASS|FAIL      (float32 1e-6, float16 and int8 1e-3)
        The default targets (SAM 3D's 1.2x mask-box crop, RGB branch, projection, resampled onto the student
        cells), stored through the real StoreWriter and read back, against a reference path written here:
        torchvision crop / pad / Resize(518) / Normalize as SAM 3D does, the network, `grid_sample` at the
        student cells' frame positions, normalise. Relative error of the alignment loss on random student
        features, tiny random teacher, LIBERO-sized frames. (`benchmarks/store.py`'s target_parity lines
        check the full-frame `dinov2-full` path.)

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
    masks = [ep.masks["observation.images.image"][ep.target_of_frame(t)][t] for t in range(ep.length)]
    masks = [m if m.any() else np.pad(np.ones((8, 8), bool), ((100, 148), (100, 148))) for m in masks]
    teacher.targets(frames[:8], tms[:8], grid, TargetConfig(batch_size=8), masks[:8])  # warm-up
    t0 = time.perf_counter()
    teacher.targets(frames, tms, grid, TargetConfig(batch_size=8), masks)
    ips = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for f, m, pm in zip(frames[:4], tms[:4], masks[:4], strict=True):
        teacher.targets([f], m[None], grid, TargetConfig(batch_size=1), [pm])
    ips1 = 4 / (time.perf_counter() - t0)
    return bench(
        "teacher_tiny_cpu_images_per_s",
        ips,
        ">=",
        2.0,
        f"default targets (crop, projection), batch 8, {torch.get_num_threads()} threads; batch 1: {ips1:.2f} images/s; "
        f"load average {os.getloadavg()[0]:.1f}",
    )


def _reference_crop_targets(teacher, frame: np.ndarray, mask: np.ndarray, group: int) -> torch.Tensor:
    """`256 D` default targets of one frame, written without the project's geometry or preprocessing."""
    import torch.nn.functional as F
    import torchvision.transforms as T
    import torchvision.transforms.functional as TF

    idx = torch.nonzero(torch.from_numpy(mask))
    x0, y0 = idx[:, 1].min().item(), idx[:, 0].min().item()
    x1, y1 = idx[:, 1].max().item(), idx[:, 0].max().item()
    cx, cy, size = (x0 + x1) / 2, (y0 + y1) / 2, int(max(x1 - x0, y1 - y0, 2) * 1.2)
    bx, by = int(cx - size // 2), int(cy - size // 2)
    side = int(cx + size // 2) - bx
    assert int(cy + size // 2) - by == side, "the benchmark keeps to square boxes"
    img = TF.crop(torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0, by, bx, side, side)
    img = T.Normalize((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))(T.Resize(518)(img))
    g = teacher.arch.grid
    with torch.inference_mode():
        tok = teacher.model(img[None], group)[0].reshape(g, g, -1).permute(2, 0, 1)
    h, w = frame.shape[:2]
    ratio = max(w / 224, h / 224)
    rh, rw = int(h / ratio), int(w / ratio)
    centre = (np.arange(16) + 0.5) * 14
    sy, sx = (centre - (224 - rh) // 2) * h / rh, (centre - (224 - rw) // 2) * w / rw
    cell = side / g
    ty, tx = by + (np.arange(g) + 0.5) * cell, bx + (np.arange(g) + 0.5) * cell
    r, c = np.flatnonzero((ty >= 0) & (ty < h)), np.flatnonzero((tx >= 0) & (tx < w))
    kept = tok[:, r[0] : r[-1] + 1, c[0] : c[-1] + 1]
    gy = ((sy - ty[r[0]]) / cell + 0.5) / len(r) * 2 - 1
    gx = ((sx - tx[c[0]]) / cell + 0.5) / len(c) * 2 - 1
    grid = torch.from_numpy(np.stack(np.broadcast_arrays(gx[None, :], gy[:, None]), -1)).float()[None]
    out = F.grid_sample(kept[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    return F.normalize(out.flatten(1).T, dim=-1)


def crop_parity(tmp: Path) -> bool:
    """Stored default targets against the independent reference, float32 / float16 / int8."""
    from store import write_store

    from sam3d.annotate.teacher import TargetConfig, load_teacher, write_random_teacher
    from sam3d.schemas.grid import token_mask
    from sam3d.schemas.manifest import StudentGrid, TokenMaskRule
    from sam3d.schemas.store import StoreReader
    from sam3d.train.losses import masked_normalized_mse

    teacher = load_teacher(write_random_teacher(tmp / "parity-teacher", "tiny"))
    grid, cfg = StudentGrid(), TargetConfig(batch_size=4)
    rng = np.random.default_rng(0)
    cams = ["observation.images.image", "observation.images.wrist_image"]
    frames, masks = [], []
    for i in range(8):  # 4 frames x 2 cameras, objects of 40 px down to 3 px (the fallback's case)
        frame = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
        s = [40, 24, 9, 3][i // 2]
        y, x = rng.integers(20, 200, 2)
        mask = np.zeros((256, 256), bool)
        mask[y : y + s + 1, x : x + s + 1] = True  # odd widths: square 1.2x boxes
        frames.append(frame)
        masks.append(mask)
    tms = np.stack([token_mask(m, grid, TokenMaskRule()) for m in masks])
    out = teacher.targets(frames, tms, grid, cfg, masks)
    ref = torch.stack(
        [
            _reference_crop_targets(teacher, f, m, teacher.group(cfg))
            for f, m in zip(frames, masks, strict=True)
        ]
    )
    b, n = 4, 2 * 256
    ref_t = ref.reshape(b, n, -1)
    ok = True
    for dtype, tol in (("float32", 1e-6), ("float16", 1e-3), ("int8", 1e-3)):
        store_masks = {
            (0, t, c): (tms[t * 2 + v], masks[t * 2 + v]) for t in range(b) for v, c in enumerate(cams)
        }
        root = write_store(
            tmp / f"crop_parity_{dtype}",
            store_masks,
            teacher.dim,
            dtype,
            tokens_of=lambda e, t, c, cells: out.tokens[t * 2 + cams.index(c)],
        )
        mask, tokens = StoreReader(root).lookup(np.arange(b))
        m = torch.from_numpy(mask.reshape(b, n))
        worst, gen = 0.0, torch.Generator().manual_seed(0)
        for _ in range(5):
            pred = torch.randn(b, n, teacher.dim, generator=gen)
            for red in ("sum", "mean"):
                a = masked_normalized_mse(pred, torch.from_numpy(tokens), m, red).item()
                r = masked_normalized_mse(pred, ref_t, m, red).item()
                worst = max(worst, abs(a - r) / r)
        ok &= bench(
            f"teacher_crop_parity_{dtype}",
            worst,
            "<=",
            tol,
            f"default targets (crop, image, projection), {int(m.sum())} object tokens, D_T {teacher.dim}",
        )
    return ok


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
        ok &= crop_parity(Path(d))
    if args.real:
        ok &= real()
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
