"""Stage one scored against a simulator's truth: a feature store (read through `sam3d.schemas`) against the
`sim_truth/` written beside the dataset's episodes.

Per camera-frame, the true target is the object of the truth's stage with the store's subtask index (when
the store has as many subtasks as the truth has stages; otherwise the object its target phrase names).
The target is *visible* where its true mask is not empty. Figures (docs/eval-annotate.md):
- target hit rate: visible camera-frames whose mask has IoU >= 0.5 with the true mask;
- mean IoU over visible camera-frames (no mask: 0);
- wrong-object rate: visible camera-frames whose mask lies mostly (> half its pixels) on another named object;
- missed rate: visible camera-frames with no mask;
- token precision / recall: object tokens of the store against the token mask of the true mask under the
  store's own rule (`sam3d.schemas.grid.token_mask`), summed over every camera-frame;
- boundary accuracy: the store's subtask starts inside the truth's windows, from the end of one stage's
  interaction (its object's last release, a press's last touch) to the start of the next's (first grasp);
- crop coverage: the share of the true object's pixels inside the teacher's crop (`schemas.crop`, SAM 3D's
  1.2x mask-box square) of the store's mask, over visible camera-frames with a mask.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from sam3d.schemas import codec, grid, layout
from sam3d.schemas.crop import crop_window
from sam3d.schemas.sim_truth import SimTruth, phrase_object, read_labels, read_truth
from sam3d.schemas.store import StoreReader

HIT_IOU = 0.5
KINDS = ("grasp", "contact")


@dataclass
class Tally:
    """Counts behind the figures of one group (a suite, a subtask kind)."""

    camera_frames: int = 0
    visible: int = 0
    hits: int = 0
    iou_sum: float = 0.0
    wrong: int = 0
    missed: int = 0
    tok_tp: int = 0
    tok_pred: int = 0
    tok_true: int = 0
    crop_sum: float = 0.0
    crop_n: int = 0
    boundaries: int = 0
    boundaries_in: int = 0
    episodes: set = field(default_factory=set)
    successes: set = field(default_factory=set)

    def figures(self) -> dict:
        def ratio(a: float, b: float) -> float | None:
            return float(a / b) if b else None

        return {
            "target_hit_rate": ratio(self.hits, self.visible),
            "mean_iou": ratio(self.iou_sum, self.visible),
            "wrong_object_rate": ratio(self.wrong, self.visible),
            "missed_rate": ratio(self.missed, self.visible),
            "token_precision": ratio(self.tok_tp, self.tok_pred),
            "token_recall": ratio(self.tok_tp, self.tok_true),
            "boundary_accuracy": ratio(self.boundaries_in, self.boundaries),
            "crop_coverage": ratio(self.crop_sum, self.crop_n),
            "expert_success_rate": ratio(len(self.successes), len(self.episodes)),
            "episodes": len(self.episodes),
            "camera_frames": self.camera_frames,
            "visible_camera_frames": self.visible,
            "boundaries": self.boundaries,
        }


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int(np.logical_or(a, b).sum())
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def crop_coverage(mask: np.ndarray, truth: np.ndarray) -> float:
    """Share of `truth`'s pixels inside the teacher's crop window of `mask`."""
    x0, y0, x1, y1 = crop_window(mask).box
    h, w = truth.shape
    inside = truth[max(0, y0) : min(h, y1), max(0, x0) : min(w, x1)].sum()
    return float(inside / truth.sum())


def boundary_hits(truth: SimTruth, starts: list[int]) -> tuple[int, int]:
    """(boundaries inside their window, boundaries counted): a store with another number of subtasks than
    the truth has stages misses every boundary; windows of a stage that never happened are not counted."""
    windows = truth.boundary_windows()
    ok = [a.end >= 0 and b.end >= 0 for a, b in zip(truth.stages[:-1], truth.stages[1:], strict=True)]
    counted = sum(ok)
    if len(starts) != len(windows):
        return 0, counted
    return sum(lo <= s <= hi for (lo, hi), s, good in zip(windows, starts, ok, strict=True) if good), counted


def score_episode(reader: StoreReader, dataset: Path, episode: int, suite: dict[str, Tally]) -> None:
    """Add one episode's counts to `suite` (keys: "all" and the stage kinds)."""
    truth = read_truth(dataset, episode)
    labels = read_labels(dataset, episode)
    subs = reader.subtasks(episode).subtasks
    rule, g = reader.manifest.token_mask, reader.manifest.student_grid
    by_order = len(subs) == len(truth.stages)
    targets, kinds = [], []
    for k, sub in enumerate(subs):
        name = truth.stages[k].object if by_order else phrase_object(truth, sub.target)
        targets.append(truth.objects.index(name) + 1 if name in truth.objects else 0)
        kinds.append(truth.stages[k].kind if by_order else (sub.kind or "grasp"))
    for key in ("all", *set(kinds)):
        suite[key].episodes.add(episode)
        if truth.success:
            suite[key].successes.add(episode)
    hit, counted = boundary_hits(truth, [s.start_frame for s in subs[1:]])
    suite["all"].boundaries += counted
    suite["all"].boundaries_in += hit
    rows = pq.read_table(reader.root / layout.episode_path("frames", episode)).to_pylist()
    n_tok = g.tokens_per_camera
    for row in rows:
        k, cam, t = row["subtask_index"], row["camera"], row["frame_index"]
        lab = labels[cam][t]
        true = lab == targets[k] if targets[k] else np.zeros(lab.shape, bool)
        shape = (row["mask_height"], row["mask_width"])
        mask = codec.rle_decode(row["mask_rle"], shape) if row["has_target"] else np.zeros(shape, bool)
        pred_tok = np.unpackbits(
            np.frombuffer(row["token_mask"], np.uint8), bitorder="little", count=n_tok
        ).astype(bool)
        true_tok = grid.token_mask(true, g, rule) if true.any() else np.zeros(n_tok, bool)
        for key in ("all", kinds[k]):
            tl = suite[key]
            tl.camera_frames += 1
            tl.tok_tp += int((pred_tok & true_tok).sum())
            tl.tok_pred += int(pred_tok.sum())
            tl.tok_true += int(true_tok.sum())
            if not true.any():
                continue
            tl.visible += 1
            if not mask.any():
                tl.missed += 1
                continue
            v = iou(mask, true)
            tl.iou_sum += v
            tl.hits += v >= HIT_IOU
            on = np.bincount(lab[mask], minlength=len(truth.objects) + 1)
            on[0] = 0
            on[targets[k]] = 0
            tl.wrong += bool(on.max() * 2 > mask.sum())
            tl.crop_sum += crop_coverage(mask, true)
            tl.crop_n += 1


def score_store(store: str | Path, dataset: str | Path) -> dict[str, dict[str, dict]]:
    """{suite: {"all" | "grasp" | "contact": figures}} over the store's finished episodes."""
    reader = StoreReader(store)
    tallies: dict[str, dict[str, Tally]] = defaultdict(lambda: defaultdict(Tally))
    for episode in sorted(reader.done):
        suite = read_truth(dataset, episode).suite
        score_episode(reader, Path(dataset), episode, tallies[suite])
    return {s: {k: t.figures() for k, t in groups.items()} for s, groups in tallies.items()}
