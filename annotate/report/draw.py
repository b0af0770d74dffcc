"""Drawing the supervision onto frames: mask, token grid, box and subtask label; PNGs and one MP4 per
camera for a rendered episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sam3d.annotate.report.stats import EpisodeStats, InspectConfig, InspectError
from sam3d.schemas.fileio import atomic_path

# Distinct overlay colours per subtask (RGB).
PALETTE = [(255, 64, 160), (0, 200, 255), (255, 200, 0), (120, 255, 80), (190, 120, 255), (255, 120, 40)]


def grid_rects(h: int, w: int, grid) -> list[tuple[float, float, float, float]]:
    """The source-pixel rectangle (x0, y0, x1, y1) of each student token cell, raster order; cells over
    the letterbox padding come out empty or clipped to the frame."""
    from sam3d.schemas.grid import Letterbox

    lb = Letterbox.of(h, w, grid.input_size, grid.input_size)
    sx, sy = w / lb.resized_w, h / lb.resized_h
    rects = []
    for i in range(grid.grid_h):
        for j in range(grid.grid_w):
            x0 = (j * grid.patch_size - lb.pad_left) * sx
            x1 = ((j + 1) * grid.patch_size - lb.pad_left) * sx
            y0 = (i * grid.patch_size - lb.pad_top) * sy
            y1 = ((i + 1) * grid.patch_size - lb.pad_top) * sy
            rects.append((max(0.0, x0), max(0.0, y0), min(float(w), x1), min(float(h), y1)))
    return rects


def draw_frame(rgb: np.ndarray, row: dict, label: str, colour, grid, min_size: int) -> np.ndarray:
    """One camera-frame with the annotation drawn: mask (tinted), token grid (object cells filled), box,
    and a label bar on top. `H W 3` uint8 in, `H' W' 3` uint8 out (upscaled, plus the label bar)."""
    from PIL import Image, ImageDraw, ImageFont

    from sam3d.schemas import codec

    h, w = rgb.shape[:2]
    s = max(1, int(np.ceil(min_size / min(h, w))))
    img = rgb.astype(np.float32)
    if row["has_target"] and row["mask_rle"]:
        mask = codec.rle_decode(row["mask_rle"], (row["mask_height"], row["mask_width"]))
        img[mask] = 0.45 * img[mask] + 0.55 * np.asarray(colour, np.float32)
    base = Image.fromarray(img.clip(0, 255).astype(np.uint8)).resize((w * s, h * s), Image.NEAREST)
    over = Image.new("RGBA", base.size, (0, 0, 0, 0))
    d = ImageDraw.Draw(over)
    bits = codec.bitmap_unpack(row["token_mask"], grid.grid_h * grid.grid_w)
    for on, (x0, y0, x1, y1) in zip(bits, grid_rects(h, w, grid), strict=True):
        if x1 <= x0 or y1 <= y0:
            continue  # a cell over the letterbox padding: no image under it
        r = (x0 * s, y0 * s, x1 * s - 1, y1 * s - 1)
        if on:
            d.rectangle(r, fill=(*colour, 70), outline=(255, 255, 255, 200))
        else:
            d.rectangle(r, outline=(255, 255, 255, 40))
    if row["box"] is not None:
        x0, y0, x1, y1 = (float(v) * s for v in row["box"])
        d.rectangle((x0, y0, x1 - 1, y1 - 1), outline=(*colour, 255), width=max(2, s // 2))
        if row["score"] is not None:
            d.text((x0 + 3, max(0, y0 - 14)), f"{row['score']:.2f}", fill=(*colour, 255))
    base = Image.alpha_composite(base.convert("RGBA"), over).convert("RGB")
    bar_h = 34
    canvas = Image.new("RGB", (base.width, base.height + bar_h), (20, 20, 20))
    canvas.paste(base, (0, bar_h))
    d = ImageDraw.Draw(canvas)
    font = ImageFont.load_default(size=13)
    d.text((4, 2), label, fill=colour, font=font)
    status = (
        f"frame {row['frame_index']}  tokens {bin(int.from_bytes(row['token_mask'], 'little')).count('1')}"
        if row["has_target"]
        else f"frame {row['frame_index']}  NO TARGET"
    )
    d.text((4, 18), status, fill=(255, 255, 255) if row["has_target"] else (255, 60, 60), font=font)
    return np.asarray(canvas)


def hstack(images: list[np.ndarray], gap: int = 6) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    out = []
    for k, im in enumerate(images):
        pad = np.zeros((h - im.shape[0], im.shape[1], 3), np.uint8)
        out.append(np.concatenate([im, pad]))
        if k + 1 < len(images):
            out.append(np.zeros((h, gap, 3), np.uint8))
    return np.concatenate(out, axis=1)


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """H.264 (libx264, yuv420p) MP4, what browsers play; frames padded to even sizes."""
    import av

    h, w = frames[0].shape[:2]
    H, W = h + h % 2, w + w % 2
    # The temporary name does not end in .mp4: the container is named.
    with atomic_path(path) as tmp, av.open(str(tmp), "w", format="mp4") as c:
        st = c.add_stream("libx264", rate=max(1, round(fps)))
        st.width, st.height, st.pix_fmt = W, H, "yuv420p"
        st.options = {"crf": "20"}
        for f in frames:
            if f.shape[:2] != (H, W):
                f = np.pad(f, ((0, H - f.shape[0]), (0, W - f.shape[1]), (0, 0)))
            for packet in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                c.mux(packet)
        for packet in st.encode():
            c.mux(packet)


def dataset_root(store: Path, manifest) -> Path:
    """The LeRobot dataset the store annotates (its frames are what is drawn)."""
    root = Path(manifest.source.dataset_root)
    return root if root.is_absolute() else store / root


def _pick_frames(stats: EpisodeStats, n: int) -> list[int]:
    picks = {int(round(x)) for x in np.linspace(0, stats.frames - 1, max(1, n))}
    for s in stats.subtasks[1:]:
        picks.add(int(s["start_frame"]))
    for frames in stats.no_target_frames.values():
        if frames:
            picks.add(frames[0])  # show at least one failure
    return sorted(picks)


def render_episode(cfg: InspectConfig, reader, stats: EpisodeStats, out: Path) -> dict[str, list[str]]:
    """PNGs (all cameras side by side) for a few frames, one MP4 per camera. Returns the written paths."""
    from PIL import Image

    from sam3d.annotate.ingest.lerobot import LeRobotSource

    m = reader.manifest
    table = reader.rows(stats.episode_index).to_pylist()
    n_cam = len(m.cameras)
    src = LeRobotSource(dataset_root(cfg.store, m), episodes=[stats.episode_index])
    ep = next(iter(src.episodes()))
    if ep.length != stats.frames:
        raise InspectError(
            f"episode {stats.episode_index}: the store has {stats.frames} frames, the dataset "
            f"{ep.length}; is {src.origin} the dataset this store was made from?"
        )
    sub_of = [0] * stats.frames
    for k, s in enumerate(stats.subtasks):
        for f in range(s["start_frame"], s["end_frame"] + 1):
            sub_of[f] = k
    picks = set(_pick_frames(stats, cfg.frames))
    ep_dir = out / f"episode_{stats.episode_index:06d}"
    ep_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, list[str]] = {"png": [], "mp4": []}
    drawn: dict[int, list[np.ndarray]] = {}
    for c, cam in enumerate(m.cameras):
        video = []
        for f, rgb in enumerate(ep.frames(cam)):
            k = sub_of[f]
            s = stats.subtasks[k]
            label = (
                f"[{k}] {s['text']}  -> target: {s['target']}  ({cam.removeprefix('observation.images.')})"
            )
            img = draw_frame(
                rgb, table[f * n_cam + c], label, PALETTE[k % len(PALETTE)], m.student_grid, cfg.min_size
            )
            if cfg.video:
                video.append(img)
            if f in picks:
                drawn.setdefault(f, []).append(img)
        if cfg.video and video:
            path = ep_dir / f"{cam}.mp4"
            write_mp4(path, video, m.fps)
            written["mp4"].append(str(path.relative_to(out)))
    for f in sorted(drawn):
        path = ep_dir / f"frame_{f:06d}.png"
        Image.fromarray(hstack(drawn[f])).save(path)
        written["png"].append(str(path.relative_to(out)))
    return written
