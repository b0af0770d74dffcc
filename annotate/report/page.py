"""`report.html`: per episode a subtask timeline with the frames where the target was not found, and the
table of per-episode statistics, worst episodes first."""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from sam3d.annotate.report.draw import PALETTE
from sam3d.annotate.report.stats import EpisodeStats
from sam3d.schemas.fileio import atomic_write


def boundary_labels(stats: EpisodeStats) -> list[tuple[int, str]]:
    """(first frame of the next subtask, the evidence that set it) per boundary; "?" where the store did
    not record it."""
    subs = stats.subtasks[1:]
    ev = stats.boundaries if stats.boundaries and len(stats.boundaries) == len(subs) else ["?"] * len(subs)
    return [(int(s["start_frame"]), e) for s, e in zip(subs, ev, strict=True)]


def _timeline_svg(stats: EpisodeStats, cameras: list[str], width: int = 900) -> str:
    n = max(1, stats.frames)
    x = lambda f: f / n * width  # noqa: E731
    top = 14  # the method and the boundaries' evidence above the subtask bar
    rows = [
        f'<svg width="{width}" height="{top + 30 + 14 * len(cameras)}" class="tl">',
        f'<text x="2" y="10" font-size="10">{html.escape(stats.assignment)}</text>',
        f'<g transform="translate(0,{top})">',
    ]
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
    rows.append("</g>")
    for f, ev in boundary_labels(stats):
        bx = x(f)
        rows.append(
            f'<line x1="{bx:.1f}" y1="{top - 3}" x2="{bx:.1f}" y2="{top + 24}" stroke="#000" stroke-width="2">'
            f"<title>boundary at frame {f}: {html.escape(ev)}</title></line>"
            f'<text x="{bx + 2:.1f}" y="10" font-size="10" class="bd">{html.escape(ev)} @{f}</text>'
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
        f"{manifest.token_mask.tau}, dilation {manifest.token_mask.dilation}. Timeline: subtasks coloured, "
        "the frame assignment's method above them and at each boundary the evidence that set it (grasp, "
        "release, contact, vlm, dataset, proportional); below, one strip per camera, red where the target "
        "was not found.</p>",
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
        bounds = ", ".join(f"frame {f}: {html.escape(e)}" for f, e in boundary_labels(s)) or "none"
        parts.append(
            f"<h3 id='ep{s.episode_index}'>Episode {s.episode_index}</h3>"
            f"<p class='assign'>assignment <b>{html.escape(s.assignment)}</b>; boundaries: {bounds}</p>"
            f"{_timeline_svg(s, cams)}"
        )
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
