"""A simulator's truth, written beside a LeRobot dataset's episodes: what stage one should have found.

```
DATASET/sim_truth/episode_000000.json   SimTruth: the instruction's objects, the stages and their windows
DATASET/sim_truth/episode_000000.npz    per camera feature key, `T H W` uint8 instance labels
```

Labels are in the dataset's image orientation: 0 is none of the named objects, k is `objects[k - 1]`
(each pixel shows at most one object: the masks are what the camera sees). A stage's window is where its
boundaries may lie: a pick stage runs from its first grasp to its last release (a regrasp of the same
object stays inside it), a press from the hand's first touch of the fixture to its last. Written by
`sam3d eval annotate`'s expert (`train/eval/`), read by the oracle grounding (`annotate/grounding/`) and
the scorer.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from sam3d.schemas.fileio import atomic_write

TRUTH_DIR = "sim_truth"


class Stage(BaseModel):
    kind: str  # "grasp" (a pick-and-place) or "contact" (a press with the hand closed on nothing)
    object: str  # the object moved or the fixture pressed (one of SimTruth.objects)
    goal: str | None = None
    start: int  # first frame of the stage's interaction (first grasp, first touch)
    end: int  # last frame of it (last release, last touch); -1: it never happened
    grasps: list[tuple[int, int]] = Field(default_factory=list)  # (grasp, release) frames per hold


class SimTruth(BaseModel):
    episode_index: int
    source: str  # e.g. "libero"
    suite: str
    task_id: int
    init_state: int
    instruction: str
    length: int
    cameras: list[str]
    objects: list[str]  # label k is objects[k - 1]
    phrases: dict[str, str]  # object -> the words the instruction uses for it
    stages: list[Stage]
    success: bool  # the simulator's own success check at the end
    variant: str = "plain"  # plain | press | regrasp

    def boundary_windows(self) -> list[tuple[int, int]]:
        """Per boundary between stage k and k+1: the inclusive frames [end of k, start of k+1] where the
        next subtask may begin."""
        return [(a.end, b.start) for a, b in zip(self.stages[:-1], self.stages[1:], strict=True)]


def truth_paths(dataset: str | Path, episode: int) -> tuple[Path, Path]:
    base = Path(dataset) / TRUTH_DIR / f"episode_{episode:06d}"
    return base.with_suffix(".json"), base.with_suffix(".npz")


def write_truth(dataset: str | Path, truth: SimTruth, labels: dict[str, np.ndarray]) -> None:
    meta, arrays = truth_paths(dataset, truth.episode_index)
    meta.parent.mkdir(parents=True, exist_ok=True)
    for cam in truth.cameras:
        if labels[cam].shape[0] != truth.length:
            raise ValueError(f"{cam}: {labels[cam].shape[0]} label frames for {truth.length} frames")
    buf = io.BytesIO()
    np.savez_compressed(buf, **{cam: np.asarray(labels[cam], np.uint8) for cam in truth.cameras})
    atomic_write(arrays, buf.getvalue())
    atomic_write(meta, truth.model_dump_json(indent=1))


def has_truth(dataset: str | Path) -> bool:
    return (Path(dataset) / TRUTH_DIR).is_dir()


def read_truth(dataset: str | Path, episode: int) -> SimTruth:
    meta, _ = truth_paths(dataset, episode)
    if not meta.is_file():
        raise FileNotFoundError(f"{meta}: no simulator truth for episode {episode}")
    return SimTruth.model_validate(json.loads(meta.read_text()))


def read_labels(dataset: str | Path, episode: int) -> dict[str, np.ndarray]:
    """Camera feature key -> `T H W` uint8 labels."""
    _, arrays = truth_paths(dataset, episode)
    with np.load(arrays) as z:
        return {k: z[k] for k in z.files}


def phrase_object(truth: SimTruth, phrase: str) -> str | None:
    """The named object a target phrase means: most words shared with its phrase (ties: the shorter
    phrase), None when it shares none."""
    words = set(phrase.lower().replace("_", " ").split())
    best, score = None, (0, 0)
    for name in truth.objects:
        theirs = set(truth.phrases.get(name, name).lower().replace("_", " ").split())
        s = (len(words & theirs), -len(theirs))
        if s[0] and s > score:
            best, score = name, s
    return best
