"""The run's progress display (per-stage rates, ETA) and `annotate_summary.json`.

Counts (`episodes`, `frames`, `camera_frames`, `calls`, `frames_without_target`, `frames_small_object`,
`mean_mask_area`) cover
the store's finished episodes of the run's selection and come from the per-episode records
(`DIR/annotate/chunk-*/episode_*.json`): `calls` are the model invocations it took to produce them, the
same whether an output was computed in this run or reused from the step cache, so the figure matches a
`--dry-run` estimate. `seconds` are this run's wall seconds per stage (`decode`, `llm`, `detector`,
`segmenter`, `teacher`, `write`), `run` what this invocation did. `assignment` counts the finished
episodes by how their frames were assigned to subtasks (every method, zeros included), read from the
store's subtasks files.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sam3d.annotate.pipeline.step import KINDS
from sam3d.schemas.layout import chunk_of, episode_path

RECORDS_DIR = "annotate"
SUMMARY = "annotate_summary.json"
STAGES = ("decode", *KINDS, "write")
ASSIGNMENT_METHODS = ("gripper_events", "aligned", "vlm", "dataset_spans", "proportional", "single")


def record_path(root: Path, episode: int) -> Path:
    return Path(root) / RECORDS_DIR / f"chunk-{chunk_of(episode):03d}" / f"episode_{episode:06d}.json"


def read_records(root: Path, episodes) -> dict[int, dict]:
    out = {}
    for e in episodes:
        try:
            out[e] = json.loads(record_path(root, e).read_text())
        except (OSError, ValueError):
            continue
    return out


def assignment_counts(root: Path, episodes) -> dict[str, int]:
    """Episodes per frame-assignment method (`EpisodeSubtasks.assignment`), every method present."""
    counts = dict.fromkeys(ASSIGNMENT_METHODS, 0)
    for e in episodes:
        try:
            method = json.loads((Path(root) / episode_path("subtasks", e)).read_text())["assignment"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        counts[method] = counts.get(method, 0) + 1
    return counts


def store_bytes(root: Path) -> int:
    """Bytes of the store proper (manifest, journal, episode files, converted dataset); the step cache
    and the annotate records are working state, not part of what train/ reads."""
    total = 0
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        if rel.parts and rel.parts[0] in ("step_cache", RECORDS_DIR, "inspect"):
            dirnames[:] = []
            continue
        total += sum((Path(dirpath) / f).stat().st_size for f in filenames if not f.endswith(".tmp"))
    return total


@dataclass
class RunTotals:
    """What this invocation did, accumulated as results arrive."""

    started: float = field(default_factory=time.perf_counter)
    episodes: int = 0
    camera_frames: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys((*STAGES, "wait"), 0.0))
    frames_by_stage: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    cache_hits: dict[str, int] = field(default_factory=dict)

    def add(self, result, write_seconds: float) -> None:
        self.episodes += 1
        n = len(result.rows)
        self.camera_frames += n
        for k, v in result.seconds.items():
            self.seconds[k] = self.seconds.get(k, 0.0) + v
        self.seconds["write"] += write_seconds
        for k in STAGES:
            if k in ("decode", "write") or result.record["calls"].get(k, 0):
                self.frames_by_stage[k] += n
        for step, hit in result.cache_hits.items():
            self.cache_hits[step] = self.cache_hits.get(step, 0) + int(hit)

    def rates(self) -> dict[str, float]:
        """camera-frames per second of each stage (its own time, not the wall)."""
        return {
            k: self.frames_by_stage[k] / s
            for k in STAGES
            if (s := self.seconds.get(k, 0.0)) > 0 and self.frames_by_stage[k] > 0
        }


def build_summary(
    root: Path, selection: list[int], done: set[int], totals: RunTotals, extra: dict
) -> dict[str, Any]:
    recs = read_records(root, [e for e in selection if e in done])
    calls = dict.fromkeys(KINDS, 0)
    masks, area = 0, 0.0
    for r in recs.values():
        for k in KINDS:
            calls[k] += int(r["calls"].get(k, 0))
        masks += r["masks"]
        area += r["mask_area_sum"]
    wall = time.perf_counter() - totals.started
    return {
        "episodes": len(recs),
        "episodes_planned": len(selection),
        "frames": sum(r["frames"] for r in recs.values()),
        "camera_frames": sum(r["camera_frames"] for r in recs.values()),
        "calls": calls,
        "assignment": assignment_counts(root, sorted(recs)),
        "seconds": {k: round(totals.seconds.get(k, 0.0), 4) for k in STAGES} | {"wall": round(wall, 4)},
        "frames_without_target": sum(r["frames_without_target"] for r in recs.values()),
        # Older records (before the small-object fallback) have no count: 0.
        "frames_small_object": sum(r.get("frames_small_object", 0) for r in recs.values()),
        "mean_mask_area": round(area / masks, 6) if masks else None,
        "object_tokens": sum(r["object_tokens"] for r in recs.values()),
        "store_bytes": store_bytes(root),
        "run": {
            "episodes_annotated": totals.episodes,
            "camera_frames": totals.camera_frames,
            "cache_hits": totals.cache_hits,
            "rates_camera_frames_per_s": {k: round(v, 2) for k, v in totals.rates().items()},
            "wait_for_decode_s": round(totals.seconds.get("wait", 0.0), 4),
        },
    } | extra


def format_summary(s: dict[str, Any]) -> str:
    sec = s["seconds"]
    lines = [
        f"episodes {s['episodes']}/{s['episodes_planned']}  frames {s['frames']}  camera-frames {s['camera_frames']}  "
        f"without target {s['frames_without_target']}  small object {s.get('frames_small_object', 0)}  "
        "mean mask area " + ("-" if s["mean_mask_area"] is None else f"{100 * s['mean_mask_area']:.2f} %"),
        "calls  " + "  ".join(f"{k} {v}" for k, v in s["calls"].items()),
        "seconds  " + "  ".join(f"{k} {v:.2f}" for k, v in sec.items()),
        f"store {s['store_bytes'] / 1e6:.2f} MB, {s['object_tokens']} object tokens; this run annotated "
        f"{s['run']['episodes_annotated']} episode(s)",
    ]
    return "\n".join(lines)


class Progress:
    """A rich display on a terminal: the episodes bar with elapsed time and ETA, and under it each stage's
    rate in camera-frames per second of its own time (which stage is the bottleneck); it stays on screen,
    ended by a newline, when the run ends. Elsewhere (a job's log file) one plain line with the same
    figures every `log_every` seconds (default `$SAM3D_PROGRESS_EVERY`, else 30) and one at the end.
    Nothing with --quiet (`sam3d.console`)."""

    def __init__(self, total: int, enabled: bool = True, log_every: float | None = None, echo=print):
        from rich.console import Group
        from rich.live import Live
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress
        from rich.text import Text

        from sam3d import console

        self.total, self.echo = total, echo
        self.enabled = enabled and total > 0 and not console.is_quiet()
        self.log_every = console.progress_every() if log_every is None else log_every
        terminal = console.is_terminal()
        self.bar = RichProgress(
            TextColumn("episodes"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=console.rich_console(),
        )
        self.task = self.bar.add_task("episodes", total=total)
        self.rates = Text("stages: waiting for the first episode", style="dim")
        self.live = (
            Live(
                Group(self.bar, self.rates),
                console=console.rich_console(),
                refresh_per_second=4,
                # Library output goes to the command's log, not above the display.
                redirect_stdout=False,
                redirect_stderr=False,
            )
            if self.enabled and terminal
            else None
        )
        self._started = self._logged = time.perf_counter()
        self._last: RunTotals | None = None
        self._printed = -1  # the episode count of the last plain line

    def __enter__(self) -> Progress:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)
        elif self.enabled and self._last is not None and self._printed != self._last.episodes:
            self._line(self._last)  # the figures at the end (a stopped run's too)

    def update(self, totals: RunTotals) -> None:
        self._last = totals
        if self.live is not None:
            self.rates.plain = self._rates(totals)
            self.bar.update(self.task, completed=totals.episodes)
        elif self.enabled and (
            time.perf_counter() - self._logged >= self.log_every or totals.episodes == self.total
        ):
            self._line(totals)

    @staticmethod
    def _rates(totals: RunTotals) -> str:
        return "camera-frames/s  " + "  ".join(f"{k} {v:.1f}" for k, v in totals.rates().items())

    def _line(self, totals: RunTotals) -> None:
        self._logged = now = time.perf_counter()
        done = self._printed = totals.episodes
        eta = f"{(now - self._started) / done * (self.total - done):.0f} s" if done else "-"
        self.echo(
            f"episodes {done}/{self.total}  elapsed {now - self._started:.0f} s  eta {eta}  "
            f"{self._rates(totals)}"
        )
