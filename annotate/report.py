"""`sam3d inspect DIR [--episode N]`: look at the supervision before training on it.

Renders, for the worst episodes (or the one asked for), PNG frames and one MP4 per camera with the
target's box, its mask, the student's 16x16 token grid (object tokens filled) and the subtask label drawn,
and writes `report.html`: per episode a subtask timeline with the frames where the target was not found,
and a table of per-episode statistics, worst episodes first (most camera-frames without a target, then
the smallest masks), so bad supervision is found before a training run spends GPU time on it.
"""

from __future__ import annotations

import html
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import typer

from sam3d.schemas.fileio import atomic_write

# Distinct overlay colours per subtask (RGB).
PALETTE = [(255, 64, 160), (0, 200, 255), (255, 200, 0), (120, 255, 80), (190, 120, 255), (255, 120, 40)]


@dataclass(frozen=True)
class InspectConfig:
    store: Path
    out: Path | None = None  # default: DIR/inspect
    episodes: tuple[int, ...] | None = None  # None: the `worst` worst episodes
    worst: int = 3
    frames: int = 6  # PNG frames per episode (evenly spaced, subtask boundaries included)
    video: bool = True
    min_size: int = 384  # frames are upscaled (nearest) to at least this many pixels on the short side


@dataclass
class EpisodeStats:
    episode_index: int
    frames: int
    camera_frames: int
    without_target: int
    mean_mask_area: float  # fraction of the frame, over camera-frames with a target (nan if none)
    min_mask_area: float
    mean_tokens: float  # object tokens per camera-frame with a target
    subtasks: list[dict] = field(default_factory=list)
    backend: str = ""
    assignment: str = ""
    note: str | None = None
    no_target_frames: dict[str, list[int]] = field(default_factory=dict)  # camera -> frame indices

    @property
    def without_target_fraction(self) -> float:
        return self.without_target / max(1, self.camera_frames)

    def badness(self) -> tuple[float, float]:
        area = self.mean_mask_area if np.isfinite(self.mean_mask_area) else -1.0
        return (-self.without_target_fraction, area)


class InspectError(ValueError):
    """The folder is not a readable store, or an asked-for episode is not in it."""


def episode_stats(reader, episode: int) -> EpisodeStats:
    t = reader.rows(episode).to_pydict()
    sub = reader.subtasks(episode)
    n = len(t["frame_index"])
    has = np.asarray(t["has_target"], bool)
    areas = np.array(
        [
            sum(r[1::2]) / max(1, h * w)
            for r, h, w in zip(t["mask_rle"], t["mask_height"], t["mask_width"], strict=True)
        ]
    )
    counts = np.asarray(t["token_count"], np.int64)
    missing: dict[str, list[int]] = {}
    for f, c, ok in zip(t["frame_index"], t["camera"], has, strict=True):
        if not ok:
            missing.setdefault(c, []).append(int(f))
    return EpisodeStats(
        episode_index=episode,
        frames=sub.length,
        camera_frames=n,
        without_target=int((~has).sum()),
        mean_mask_area=float(areas[has].mean()) if has.any() else float("nan"),
        min_mask_area=float(areas[has].min()) if has.any() else float("nan"),
        mean_tokens=float(counts[has].mean()) if has.any() else 0.0,
        subtasks=[s.model_dump() for s in sub.subtasks],
        backend=sub.backend,
        assignment=sub.assignment,
        note=sub.note,
        no_target_frames=missing,
    )


# ---------------------------------------------------------------------------------------------------
# Drawing


def _grid_rects(h: int, w: int, grid) -> list[tuple[float, float, float, float]]:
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
    for on, (x0, y0, x1, y1) in zip(bits, _grid_rects(h, w, grid), strict=True):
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


def _hstack(images: list[np.ndarray], gap: int = 6) -> np.ndarray:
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
    tmp = path.with_name(path.name + ".tmp.mp4")
    with av.open(str(tmp), "w") as c:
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
    os.replace(tmp, path)


def _dataset_root(store: Path, manifest) -> Path:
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
    src = LeRobotSource(_dataset_root(cfg.store, m), episodes=[stats.episode_index])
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
        Image.fromarray(_hstack(drawn[f])).save(path)
        written["png"].append(str(path.relative_to(out)))
    return written


# ---------------------------------------------------------------------------------------------------
# The HTML report


def _timeline_svg(stats: EpisodeStats, cameras: list[str], width: int = 900) -> str:
    n = max(1, stats.frames)
    x = lambda f: f / n * width  # noqa: E731
    rows = [f'<svg width="{width}" height="{30 + 14 * len(cameras)}" class="tl">']
    for k, s in enumerate(stats.subtasks):
        r, g, b = PALETTE[k % len(PALETTE)]
        x0, x1 = x(s["start_frame"]), x(s["end_frame"] + 1)
        title = html.escape(
            f"[{k}] {s['text']} (target {s['target']}; frames {s['start_frame']}-{s['end_frame']})"
        )
        rows.append(
            f'<rect x="{x0:.1f}" y="0" width="{max(1.0, x1 - x0):.1f}" height="24" fill="rgb({r},{g},{b})">'
            f"<title>{title}</title></rect>"
            f'<text x="{x0 + 3:.1f}" y="16" font-size="11">{html.escape(s["target"])}</text>'
        )
    for c, cam in enumerate(cameras):
        y = 28 + 14 * c
        rows.append(f'<rect x="0" y="{y}" width="{width}" height="10" fill="#ddd"/>')
        for f in stats.no_target_frames.get(cam, []):
            rows.append(
                f'<rect x="{x(f):.1f}" y="{y}" width="{max(1.5, width / n):.1f}" height="10" fill="#d00">'
                f"<title>{html.escape(cam)} frame {f}: no target</title></rect>"
            )
    rows.append("</svg>")
    return "".join(rows)


def write_report(
    out: Path, store: Path, manifest, stats: list[EpisodeStats], rendered: dict[int, dict]
) -> Path:
    cams = list(manifest.cameras)
    total_cf = sum(s.camera_frames for s in stats)
    total_missing = sum(s.without_target for s in stats)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>sam3d inspect</title><style>",
        "body{font-family:sans-serif;margin:20px}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
        "padding:3px 6px;font-size:13px}th{background:#eee}.bad{color:#c00;font-weight:bold}"
        ".tl text{fill:#000}img{max-width:100%;margin:4px 0}video{max-width:48%;margin:2px}</style></head><body>",
        f"<h1>Feature store {html.escape(str(store))}</h1>",
        f"<p>{len(stats)} episodes, {total_cf} camera-frames, {total_missing} without target "
        f"({100 * total_missing / max(1, total_cf):.1f} %). Cameras: {html.escape(', '.join(cams))}. "
        f"Teacher {html.escape(manifest.teacher.name)} (D_T {manifest.teacher.dim}); token rule tau "
        f"{manifest.token_mask.tau}, dilation {manifest.token_mask.dilation}. Timeline: subtasks coloured; "
        "below, one strip per camera, red where the target was not found.</p>",
        "<h2>Episodes, worst first</h2><table><tr><th>episode</th><th>frames</th><th>no target</th>"
        "<th>mean mask area</th><th>min mask area</th><th>tokens / frame</th><th>subtasks</th>"
        "<th>backend / assignment</th><th>note</th></tr>",
    ]
    for s in stats:
        bad = " class='bad'" if s.without_target_fraction > 0.2 else ""
        link = (
            f"<a href='#ep{s.episode_index}'>{s.episode_index}</a>"
            if s.episode_index in rendered
            else str(s.episode_index)
        )
        parts.append(
            f"<tr id='row{s.episode_index}'><td>{link}</td><td>{s.frames}</td><td{bad}>{s.without_target} "
            f"({100 * s.without_target_fraction:.0f} %)</td><td>{_pct(s.mean_mask_area)}</td>"
            f"<td>{_pct(s.min_mask_area)}</td><td>{s.mean_tokens:.1f}</td><td>{len(s.subtasks)}</td>"
            f"<td>{html.escape(s.backend)} / {html.escape(s.assignment)}</td><td>{html.escape(s.note or '')}</td></tr>"
        )
    parts.append("</table><h2>Subtask timelines</h2>")
    for s in stats:
        parts.append(f"<h3 id='ep{s.episode_index}'>Episode {s.episode_index}</h3>{_timeline_svg(s, cams)}")
        parts.append("<ol start='0'>")
        for sub in s.subtasks:
            dest = f", destination {html.escape(sub['destination'])}" if sub.get("destination") else ""
            parts.append(
                f"<li>{html.escape(sub['text'])} (target {html.escape(sub['target'])}{dest}; frames "
                f"{sub['start_frame']}-{sub['end_frame']})</li>"
            )
        parts.append("</ol>")
        r = rendered.get(s.episode_index)
        if r:
            for v in r["mp4"]:
                parts.append(f"<video src='{html.escape(v)}' controls loop muted></video>")
            for p in r["png"]:
                parts.append(f"<div><img src='{html.escape(p)}' loading='lazy'></div>")
    parts.append("</body></html>\n")
    path = out / "report.html"
    atomic_write(path, "".join(parts))
    return path


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.2f} %"


def run(cfg: InspectConfig, echo=print) -> dict:
    """Compute per-episode statistics, render the chosen episodes, write report.html and stats.json."""
    from sam3d.schemas.store import StoreError, StoreReader

    try:
        reader = StoreReader(cfg.store)
    except (StoreError, ValueError) as e:
        raise InspectError(str(e)) from None
    done = sorted(reader.done)
    if not done:
        raise InspectError(f"{cfg.store}: no finished episode to inspect (run `sam3d annotate` first)")
    if cfg.episodes is not None:
        missing = [e for e in cfg.episodes if e not in reader.done]
        if missing:
            raise InspectError(
                f"{cfg.store}: episode {missing[0]} is not in the store (finished episodes: "
                f"{done[0]}..{done[-1]}, {len(done)} in all)"
            )
    stats = sorted((episode_stats(reader, e) for e in done), key=lambda s: (s.badness(), s.episode_index))
    chosen = list(cfg.episodes) if cfg.episodes is not None else [s.episode_index for s in stats[: cfg.worst]]
    out = cfg.out or cfg.store / "inspect"
    out.mkdir(parents=True, exist_ok=True)
    by_ep = {s.episode_index: s for s in stats}
    rendered = {}
    for e in chosen:
        rendered[e] = render_episode(cfg, reader, by_ep[e], out)
        echo(f"episode {e}: {len(rendered[e]['png'])} PNG frames, {len(rendered[e]['mp4'])} MP4 in {out}")
    report = write_report(out, cfg.store, reader.manifest, stats, rendered)
    (out / "stats.json").write_text(
        json.dumps(
            [
                {k: v for k, v in s.__dict__.items() if k != "subtasks"} | {"subtasks": len(s.subtasks)}
                for s in stats
            ],
            indent=1,
            default=lambda x: None if isinstance(x, float) and not np.isfinite(x) else x,
        )
        + "\n"
    )
    return {
        "report": str(report),
        "out": str(out),
        "rendered": rendered,
        "worst": [s.episode_index for s in stats],
    }


app = typer.Typer(add_completion=False)


@app.command("inspect")
def inspect_cmd(
    store: Path = typer.Argument(..., help="The feature store folder written by `sam3d annotate`."),
    episode: list[int] = typer.Option(
        None, "--episode", "-e", help="Render this episode (repeatable). Default: the --worst worst episodes."
    ),
    out: Path = typer.Option(
        None, "--out", help="Where to write the PNGs, MP4s and report.html (default DIR/inspect)."
    ),
    worst: int = typer.Option(3, help="Without --episode: how many of the worst episodes to render."),
    frames: int = typer.Option(
        6, help="PNG frames per rendered episode (evenly spaced, plus subtask starts)."
    ),
    video: bool = typer.Option(
        True, help="Write one MP4 per camera per rendered episode (--no-video skips it)."
    ),
) -> None:
    """Draw box, mask, token grid and subtask label on frames of the store's episodes (PNG + MP4 per camera),
    and write an HTML report: subtask timelines, per-episode statistics, worst episodes first."""
    from sam3d.annotate.ingest.base import IngestError

    cfg = InspectConfig(
        store=store,
        out=out,
        episodes=tuple(episode) if episode else None,
        worst=worst,
        frames=frames,
        video=video,
    )
    try:
        result = run(cfg, echo=typer.echo)
    except (InspectError, IngestError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"report: {result['report']}")
