"""One episode through the steps: decoded frames in, the store's rows and object tokens out.

`EpisodeAnnotator` holds the steps (models loaded once, by whoever built it: the local process or one
Ray actor) and the step cache. It never writes the store: the driver does, so the journal has a single
writer per process and the order of its lines does not depend on which worker finished first.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.annotate.pipeline.cache import StepCache, encode
from sam3d.annotate.pipeline.step import KINDS, EpisodeWork, Previous, Step, step_key
from sam3d.errors import FailedError
from sam3d.schemas import codec, grid
from sam3d.schemas.fileio import atomic_write, sha256_bytes
from sam3d.schemas.records import EpisodeSubtasks


class AnnotateError(FailedError, RuntimeError):
    """A step failed on an episode; the message names the episode (and frame / camera where known)."""

    exit_code = 1


@dataclass
class EpisodeResult:
    episode_index: int
    subtasks: EpisodeSubtasks
    rows: list[dict[str, Any]]  # FRAME_ROWS_SCHEMA fields but token_offset / token_count
    tokens: list[np.ndarray]  # per row, k_i D_T
    record: dict[str, Any]  # deterministic facts (calls it took, no-target counts, mask areas)
    seconds: dict[str, float] = field(default_factory=dict)  # this run's wall seconds per stage
    cache_hits: dict[str, bool] = field(default_factory=dict)
    # step-cache entries to write, (path, bytes), before the episode's files (see `write_pending`)
    cache_writes: list[tuple[Path, bytes]] = field(default_factory=list)
    ran: dict[str, int] = field(default_factory=dict)  # model calls this run made (cache hits excluded)

    def write_pending(self) -> None:
        """Write the step-cache entries. Called before the episode is journalled done, so a store whose
        episode is done always has its cache entries (a resumed store matches an uninterrupted one)."""
        for path, data in self.cache_writes:
            atomic_write(path, data)


def decode_frames(episode, cameras: Sequence[str]) -> dict[str, np.ndarray]:
    """Every frame of every camera, `T H W 3` uint8 (one episode's working set)."""
    out = {}
    for cam in cameras:
        frames = list(episode.frames(cam))
        if len(frames) != episode.length:
            raise AnnotateError(
                f"episode {episode.episode_index} camera {cam}: {len(frames)} frames decoded, "
                f"the episode has {episode.length}"
            )
        out[cam] = np.stack(frames)
    return out


@dataclass
class EpisodeAnnotator:
    steps: list[Step]
    cache: StepCache | None
    fingerprint: str  # the source dataset's, part of every cache key
    cameras: tuple[str, ...]
    # (episode, the subtasks step's output) -> the reviewer's version of it, or None: no edit
    # (`annotate.review.apply.revise`); the steps after it key their cache on what it returns.
    revise: Callable[[Any, EpisodeSubtasks], EpisodeSubtasks | None] | None = None
    # episode -> how the store has it now (`step.Previous`), for an edited episode the run re-annotates
    previous: Callable[[int], Previous | None] | None = None

    def __post_init__(self) -> None:
        self._keys = {s.name: step_key(s) for s in self.steps}

    def annotate(self, episode, frames: dict[str, np.ndarray], index_start: int) -> EpisodeResult:
        work = EpisodeWork(episode, frames, self.cameras, index_start)
        e = work.episode_index
        digests: dict[str, str] = {}
        calls = dict.fromkeys(KINDS, 0)
        seconds = dict.fromkeys(KINDS, 0.0)
        hits: dict[str, bool] = {}
        ran: dict[str, int] = {}
        pending: list[tuple[Path, bytes]] = []
        work.previous = self.previous(e) if self.previous is not None else None
        for step in self.steps:
            key = self._keys[step.name]
            if work.previous is not None and step.name == "grounding" and step.cached and self.cache:
                work.previous = self._with_grounding(work.previous, step, key, e)
            ih = StepCache.input_hash(self.fingerprint, e, {n: digests[n] for n in step.needs})
            entry = self.cache.get(key, e, ih) if (step.cached and self.cache is not None) else None
            if entry is not None:
                work.outputs[step.name] = step.load(entry.value)
                digests[step.name] = entry.digest
                step_calls = entry.calls
                hits[step.name] = True
            else:
                try:
                    out = step.run(work)
                except AnnotateError:
                    raise
                except Exception as err:
                    where = getattr(episode, "origin", "")
                    raise AnnotateError(
                        f"{where + ': ' if where else ''}episode {e}: step {step.name} failed: "
                        f"{type(err).__name__}: {err}"
                    ) from err
                work.outputs[step.name] = out.value
                step_calls = out.calls
                for k, v in out.calls.items():
                    ran[k] = ran.get(k, 0) + int(v)
                for k, v in out.seconds.items():
                    seconds[k] = seconds.get(k, 0.0) + v
                if step.cached and self.cache is not None:
                    path, data, digests[step.name] = self.cache.prepare(
                        key, e, ih, step.dump(out.value), dict(out.calls)
                    )
                    pending.append((path, data))
                hits[step.name] = False
            for k, v in step_calls.items():
                calls[k] = calls.get(k, 0) + int(v)
            if step.name == "subtasks" and self.revise is not None:
                revised = self.revise(episode, work.outputs["subtasks"])
                if revised is not None:
                    work.outputs["subtasks"] = revised
                    digests["subtasks"] = sha256_bytes(encode(step.dump(revised)))
        t0 = time.perf_counter()
        result = self._assemble(work, calls)
        seconds["assemble"] = time.perf_counter() - t0
        result.seconds, result.cache_hits, result.cache_writes, result.ran = seconds, hits, pending, ran
        return result

    def _with_grounding(self, previous: Previous, step: Step, key: str, e: int) -> Previous:
        """`previous` with the grounding the step cache keeps for its subtasks (what the store was made from)."""
        subtasks = next(s for s in self.steps if s.name == "subtasks")
        digest = sha256_bytes(encode(subtasks.dump(previous.subtasks)))
        entry = self.cache.get(key, e, StepCache.input_hash(self.fingerprint, e, {"subtasks": digest}))
        return dataclasses.replace(previous, grounding=None if entry is None else step.load(entry.value))

    def _assemble(self, work: EpisodeWork, calls: dict[str, int]) -> EpisodeResult:
        subtasks: EpisodeSubtasks = work.outputs["subtasks"]
        g = work.outputs["grounding"]
        t = work.outputs["teacher"]
        rows, areas, missing = [], [], 0
        for i, row in enumerate(g.rows):
            row = dict(row, token_mask=codec.bitmap_pack(t.token_masks[i]))
            rows.append(row)
            if row["has_target"]:
                areas.append(codec.rle_area(row["mask_rle"]) / max(1, row["mask_height"] * row["mask_width"]))
            else:
                missing += 1
        # Frames whose object covers no cell by tau: their tokens come from the small-object fallback.
        settings = next((getattr(s, "settings", None) for s in self.steps if s.name == "grounding"), None)
        small = grid.small_object_count(g.rows, settings.grid, settings.token_mask) if settings else 0
        record = {
            "episode_index": work.episode_index,
            "frames": subtasks.length,
            "camera_frames": len(rows),
            "calls": calls,
            "frames_without_target": missing,
            "frames_small_object": small,
            "mask_area_sum": float(np.sum(areas)) if areas else 0.0,
            "masks": len(areas),
            "object_tokens": int(sum(len(x) for x in t.tokens)),
            "steps": dict(self._keys),
        }
        return EpisodeResult(work.episode_index, subtasks, rows, t.tokens, record)
