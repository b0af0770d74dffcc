"""Per-episode statistics of a store, what `sam3d inspect` ranks episodes by (worst first)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sam3d.errors import UserError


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
    boundaries: list[str] | None = None  # per boundary, the evidence that set it (None: not recorded)
    note: str | None = None
    no_target_frames: dict[str, list[int]] = field(default_factory=dict)  # camera -> frame indices

    @property
    def without_target_fraction(self) -> float:
        return self.without_target / max(1, self.camera_frames)

    def badness(self) -> tuple[float, float]:
        area = self.mean_mask_area if np.isfinite(self.mean_mask_area) else -1.0
        return (-self.without_target_fraction, area)


class InspectError(UserError, ValueError):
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
        boundaries=None if sub.boundaries is None else list(sub.boundaries),
        note=sub.note,
        no_target_frames=missing,
    )
