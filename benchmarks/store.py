"""Cached-target store: size, read speed against frame decoding, and parity of stored targets.

    BENCH target_bytes_ratio=<x> target=<=0.0625 PASS|FAIL
        Stored bytes per camera-frame (every file of the store: manifest, journal, subtasks, frame rows with
        masks and token bitmaps, token packs) over dense fp16 16x16x1024 (512 KiB), at 10 % object-token
        coverage with D_T = 1024, int8 packs (the fp16 default and the sample fixture's own coverage and
        ratio are printed beside it).
    BENCH target_read_vs_decode=<x> target=<=0.05 PASS|FAIL
        StoreReader.lookup of 32 random frames x 2 cameras over decoding the same frames with lerobot's
        LeRobotDataset (pyav), median of repeated draws, reader and dataset already open.
    BENCH target_parity_<dtype>=<x> target=<=<tol> PASS|FAIL
        Relative error of the alignment loss from stored sparse targets against the reference path (dense
        37x37 tokens -> F.interpolate -> normalise -> mask) on random student features, with the tiny
        random-weight teacher on LIBERO-sized (256x256) frames.

Token values of the size and read benchmarks are random unit vectors: bytes and read times do not depend
on them (the int8 acceptance check, which does, runs on the teacher's own targets in the parity part).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from sam3d.schemas import codec  # noqa: E402
from sam3d.schemas.grid import token_mask  # noqa: E402
from sam3d.schemas.manifest import Manifest, SourceRef, StudentGrid, TeacherSpec, TokenMaskRule, TokenPackSpec  # noqa: E402
from sam3d.schemas.records import EpisodeSubtasks, Subtask  # noqa: E402
from sam3d.schemas.store import StoreReader, StoreWriter  # noqa: E402

CAMERAS = {"observation.images.image": (256, 256), "observation.images.wrist_image": (256, 256)}
N_EPISODES, N_FRAMES, DIM = 4, 40, 1024
DENSE_FP16 = 256 * DIM * 2
GRID = StudentGrid()


def bench(name: str, value: float, op: str, target: float, note: str = "") -> bool:
    ok = value <= target if op == "<=" else value >= target
    print(
        f"BENCH {name}={value:.4g} target={op}{target:g} {'PASS' if ok else 'FAIL'}"
        + (f"  # {note}" if note else "")
    )
    return ok


def blob_mask(rng: np.random.Generator, k: int, shape=(256, 256)) -> tuple[np.ndarray, np.ndarray]:
    """A compact object of exactly k student cells (the k cells nearest a random centre) and its pixel mask."""
    cy, cx = rng.uniform(3, 13, 2)
    yy, xx = np.mgrid[0:16, 0:16]
    order = np.argsort(((yy + 0.5 - cy) ** 2 + (xx + 0.5 - cx) ** 2).ravel(), kind="stable")
    cells = np.zeros(256, bool)
    cells[order[:k]] = True
    h, w = shape
    pix = np.kron(cells.reshape(16, 16), np.ones((h // 16, w // 16), bool))
    return cells, pix


def write_store(root: Path, masks, dim: int, dtype: str, tokens_of=None) -> Path:
    """A store with the given per-(episode, frame, camera) masks (cells L bool, pixel H W bool); tokens are
    random unit vectors unless `tokens_of(e, t, c, cells)` gives them."""
    cams = list(CAMERAS)
    n_episodes = 1 + max(e for e, _, _ in masks)
    n_frames = 1 + max(t for _, t, _ in masks)
    m = Manifest(
        package_version="0.1.0",
        fps=10,
        episodes=list(range(n_episodes)),
        cameras=cams,
        source=SourceRef(kind="lerobot", path="bench", fingerprint="0" * 64, dataset_root="bench"),
        teacher=TeacherSpec(name="bench", weights_sha256="0" * 64, block=24, dim=dim),
        token_mask=TokenMaskRule(),
        token_pack=TokenPackSpec(dtype=dtype, per_token_scale=dtype == "int8"),
    )
    w = StoreWriter.create(root, m)
    rng = np.random.default_rng(1)
    for e in range(n_episodes):
        w.begin_episode(e)
        rows, toks = [], []
        for t in range(n_frames):
            for c in cams:
                cells, pix = masks[(e, t, c)]
                ys, xs = np.nonzero(pix)
                found = bool(cells.any())
                rows.append(
                    {
                        "episode_index": e,
                        "frame_index": t,
                        "index": e * n_frames + t,
                        "camera": c,
                        "subtask_index": 0,
                        "has_target": found,
                        "box": [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
                        if found
                        else None,
                        "score": 0.9 if found else None,
                        "mask_height": pix.shape[0],
                        "mask_width": pix.shape[1],
                        "mask_rle": codec.rle_encode(pix) if found else [],
                        "token_mask": codec.bitmap_pack(cells),
                    }
                )
                if tokens_of is not None:
                    toks.append(tokens_of(e, t, c, cells))
                else:
                    x = rng.normal(size=(int(cells.sum()), dim))
                    toks.append((x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32))
        sub = EpisodeSubtasks(
            episode_index=e,
            instruction="put the bowl on the plate",
            length=n_frames,
            backend="rules",
            assignment="single",
            subtasks=[
                Subtask(
                    text="put the bowl on the plate",
                    target="bowl",
                    destination="plate",
                    start_frame=0,
                    end_frame=n_frames - 1,
                )
            ],
        )
        w.write_episode(sub, rows, toks)
    return root


def _pack_meta(path: Path) -> dict:
    from sam3d.schemas.store import pack_metadata

    return pack_metadata(path)


def bytes_ratio(root: Path) -> float:
    """Every byte of the store per camera-frame, over dense fp16 16x16x1024."""
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    rows = sum(1 for _ in root.glob("frames/*/*.parquet"))
    n = StoreReader(root)
    assert rows == len(n.done)
    return total / (len(n) * len(CAMERAS)) / DENSE_FP16


def size_and_read(tmp: Path) -> bool:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.demo.sample import make_episode, write_lerobot_dataset

    rng = np.random.default_rng(0)
    # 10 % coverage: 25.6 of 256 cells on average (26, 26, 26, 25, 25, ...).
    ten = {}
    i = 0
    for e in range(N_EPISODES):
        for t in range(N_FRAMES):
            for c in CAMERAS:
                ten[(e, t, c)] = blob_mask(rng, 26 if i % 5 < 3 else 25)
                i += 1
    cov = np.mean([m[0].mean() for m in ten.values()])
    ok = True
    r_int8 = bytes_ratio(write_store(tmp / "ten_int8", ten, DIM, "int8"))
    int8_err = max(
        float(_pack_meta(p)["int8_loss_error"]) for p in (tmp / "ten_int8").glob("tokens/*/*.safetensors")
    )
    r_fp16 = bytes_ratio(write_store(tmp / "ten_fp16", ten, DIM, "float16"))

    # The sample fixture: synthetic LIBERO-sized episodes written by lerobot, ground-truth target masks.
    eps = [make_episode(seed=s, n_frames=N_FRAMES, cameras=CAMERAS) for s in range(N_EPISODES)]
    t0 = time.perf_counter()
    write_lerobot_dataset(tmp / "dataset", eps)
    print(
        f"# wrote the LeRobot fixture ({N_EPISODES} x {N_FRAMES} frames x 2 cameras 256x256) in "
        f"{time.perf_counter() - t0:.0f}s"
    )
    fix = {}
    for e, ep in enumerate(eps):
        for t in range(N_FRAMES):
            for c in CAMERAS:
                pix = ep.masks[c][ep.target_of_frame(t)][t]
                cells = token_mask(pix, GRID, TokenMaskRule())
                fix[(e, t, c)] = (cells, pix if cells.any() else np.zeros_like(pix))
    f_cov = np.mean([m[0].mean() for m in fix.values()])
    f_int8 = bytes_ratio(write_store(tmp / "fix_int8", fix, DIM, "int8"))
    f_fp16 = bytes_ratio(write_store(tmp / "fix_fp16", fix, DIM, "float16"))
    ok &= bench(
        "target_bytes_ratio",
        r_int8,
        "<=",
        0.0625,
        f"int8 at coverage {cov:.3f} (writer's loss-error check {int8_err:.1e}); float16 (default) "
        f"{r_fp16:.4f}; fixture coverage {f_cov:.3f}: "
        f"int8 {f_int8:.4f}, float16 {f_fp16:.4f}",
    )

    # Read vs decode, same 32 random frames x 2 cameras.
    reader = StoreReader(tmp / "ten_fp16")
    ds = LeRobotDataset("sam3d/synthetic", root=tmp / "dataset", video_backend="pyav")
    n = N_EPISODES * N_FRAMES
    draws = [np.random.default_rng(100 + k).choice(n, 32, replace=False) for k in range(9)]
    t0 = time.perf_counter()
    cold_reader = StoreReader(tmp / "ten_fp16")
    cold_reader.lookup(draws[0])
    cold = time.perf_counter() - t0
    reads, decodes = [], []
    for idx in draws:
        t0 = time.perf_counter()
        mask, tokens = reader.lookup(idx)
        reads.append(time.perf_counter() - t0)
        assert mask.shape == (32, 2, 256) and tokens.shape[1] == DIM
    for idx in draws[:3]:
        t0 = time.perf_counter()
        items = [ds[int(i)] for i in idx]
        decodes.append(time.perf_counter() - t0)
        assert items[0]["observation.images.image"].shape == (3, 256, 256)
    read, decode = statistics.median(reads), statistics.median(decodes)
    ok &= bench(
        "target_read_vs_decode",
        read / decode,
        "<=",
        0.05,
        f"read {read * 1e3:.2f} ms (cold, opening the store: {cold * 1e3:.1f} ms), decode {decode * 1e3:.0f} "
        f"ms for 32 frames x 2 cameras, float16 packs",
    )
    return ok


def parity(tmp: Path) -> bool:
    import torch
    import torch.nn.functional as F

    from sam3d.annotate.teacher import TargetConfig, load_teacher, write_random_teacher
    from sam3d.annotate.teacher.geometry import full_window
    from sam3d.demo.sample import make_episode
    from sam3d.train.losses import masked_normalized_mse

    teacher = load_teacher(write_random_teacher(tmp / "teacher", "tiny", seed=0))
    ep = make_episode(seed=5, n_frames=6, cameras=CAMERAS)
    cams = list(CAMERAS)
    frames = [ep.frames[c][t] for t in range(ep.length) for c in cams]
    masks = [ep.masks[c][ep.target_of_frame(t)][t] for t in range(ep.length) for c in cams]
    tms = np.stack([token_mask(m, GRID, TokenMaskRule()) for m in masks])
    t0 = time.perf_counter()
    out = teacher.targets(frames, tms, GRID, TargetConfig(preset="dinov2-full", batch_size=6))
    print(f"# tiny teacher: {len(frames)} frames in {time.perf_counter() - t0:.1f}s")
    # The reference path: dense 37x37 tokens -> interpolate -> normalise, one frame at a time.
    ref = np.zeros((len(frames), 256, teacher.dim), np.float32)
    for i, f in enumerate(frames):
        x = teacher.encode(teacher.preprocess(f, full_window(*f.shape[:2]))[None]).permute(0, 3, 1, 2)
        y = F.interpolate(x, size=(16, 16), mode="bilinear", align_corners=False)
        ref[i] = F.normalize(y.flatten(2).transpose(1, 2), dim=-1)[0].numpy()
    b, n = ep.length, len(cams) * 256
    ref_t = torch.from_numpy(ref.reshape(b, n, -1))
    ok = True
    for dtype, tol in (("float32", 1e-6), ("float16", 1e-3), ("int8", 1e-3)):
        store_masks = {
            (0, t, c): (tms[t * len(cams) + v], masks[t * len(cams) + v])
            for t in range(ep.length)
            for v, c in enumerate(cams)
        }
        root = write_store(
            tmp / f"parity_{dtype}",
            store_masks,
            teacher.dim,
            dtype,
            tokens_of=lambda e, t, c, cells: out.tokens[t * len(cams) + cams.index(c)],
        )
        mask, tokens = StoreReader(root).lookup(np.arange(ep.length))
        m = torch.from_numpy(mask.reshape(b, n))
        worst = 0.0
        gen = torch.Generator().manual_seed(0)
        for _ in range(5):
            pred = torch.randn(b, n, teacher.dim, generator=gen)
            for red in ("sum", "mean"):
                a = masked_normalized_mse(pred, torch.from_numpy(tokens), m, red).item()
                r = masked_normalized_mse(pred, ref_t, m, red).item()
                worst = max(worst, abs(a - r) / r)
        ok &= bench(
            f"target_parity_{dtype}", worst, "<=", tol, f"{int(m.sum())} object tokens, D_T {teacher.dim}"
        )
    return ok


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="sam3d-bench-store-") as d:
        tmp = Path(d)
        ok = size_and_read(tmp)
        ok &= parity(tmp)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
