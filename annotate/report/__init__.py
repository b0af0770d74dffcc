"""`sam3d inspect DIR [--episode N]`: look at the supervision before training on it.

Renders, for the worst episodes (or the one asked for), PNG frames and one MP4 per camera with the
target's box, its mask, the student's 16x16 token grid (object tokens filled) and the subtask label drawn,
and writes `report.html`: per episode a subtask timeline with the frames where the target was not found,
and a table of per-episode statistics, worst episodes first (most camera-frames without a target, then
the smallest masks), so bad supervision is found before a training run spends GPU time on it.
"""

from __future__ import annotations

import json

import numpy as np

from sam3d.annotate.report.draw import render_episode
from sam3d.annotate.report.page import write_report
from sam3d.annotate.report.stats import EpisodeStats, InspectConfig, InspectError, episode_stats
from sam3d.schemas.fileio import atomic_write

__all__ = ["EpisodeStats", "InspectConfig", "InspectError", "episode_stats", "run"]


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
    atomic_write(
        out / "stats.json",
        json.dumps(
            [
                {k: v for k, v in s.__dict__.items() if k != "subtasks"} | {"subtasks": len(s.subtasks)}
                for s in stats
            ],
            indent=1,
            default=lambda x: None if isinstance(x, float) and not np.isfinite(x) else x,
        )
        + "\n",
    )
    return {
        "report": str(report),
        "out": str(out),
        "rendered": rendered,
        "worst": [s.episode_index for s in stats],
    }
