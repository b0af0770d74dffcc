"""`--grounding oracle`: the simulator's true masks in place of detection and SAM2, to prove the scorer.

For a dataset written with a simulator's truth beside it (`sam3d.schemas.sim_truth`: `DATASET/sim_truth/`),
each subtask's target phrase is matched to the instruction's named objects (`phrase_object`: the most words
in common), and every frame of the subtask gets that object's true mask on each camera, through the same
token rule (`sam3d.schemas.grid.token_mask`) and on to the same teacher as the models' masks. A frame where
the object does not show has no target, as a lost track has.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from sam3d.annotate.grounding.step import Grounded
from sam3d.annotate.grounding.track import GroundingConfig
from sam3d.annotate.pipeline.step import EpisodeWork, StepOutput, step_record
from sam3d.errors import UserError
from sam3d.schemas import codec, grid
from sam3d.schemas.manifest import StepRecord
from sam3d.schemas.sim_truth import TRUTH_DIR, has_truth, phrase_object, read_labels, read_truth

ORACLE_MODEL = "oracle:sim_truth"


class OracleError(UserError, ValueError):
    """The dataset has no simulator truth for the oracle to read."""


def check_truth(dataset: str | Path) -> Path:
    root = Path(dataset)
    if not has_truth(root):
        raise OracleError(
            f"--grounding oracle: {root} has no {TRUTH_DIR}/ folder (the simulator's truth, written by "
            "`sam3d eval annotate` beside its expert episodes)"
        )
    return root


@dataclass(frozen=True)
class OracleGroundingStep:
    """The grounding step's contract (`name`, rows, token masks) with the truth's masks."""

    name: ClassVar[str] = "grounding"
    version: ClassVar[str] = "oracle-1"
    needs: ClassVar[tuple[str, ...]] = ("subtasks",)
    cached: ClassVar[bool] = True  # cheap, but the pipeline keys the teacher's cache on its digest

    dataset: Path
    settings: GroundingConfig = field(default_factory=GroundingConfig)

    def config(self) -> dict[str, Any]:
        return {"oracle": TRUTH_DIR, **self.settings.to_dict()}

    def record(self) -> StepRecord:
        return step_record(self, [ORACLE_MODEL])

    def cache_config(self) -> dict[str, Any]:
        return {"oracle": TRUTH_DIR, "dataset": str(self.dataset)}

    def dump(self, value: Grounded) -> Any:
        return {"rows": value.rows, "reasons": value.reasons}

    def load(self, obj: Any) -> Grounded:
        tokens = []
        for row in obj["rows"]:
            shape = (row["mask_height"], row["mask_width"])
            mask = codec.rle_decode(row["mask_rle"], shape) if row["has_target"] else np.zeros(shape, bool)
            tokens.append(grid.token_mask(mask, self.settings.grid, self.settings.token_mask))
        return Grounded(obj["rows"], np.stack(tokens), obj["reasons"])

    def run(self, work: EpisodeWork) -> StepOutput:
        truth = read_truth(self.dataset, work.episode_index)
        labels = read_labels(self.dataset, work.episode_index)
        subtasks = work.outputs["subtasks"]
        missing = [c for c in work.cameras if c not in labels]
        if missing:
            raise OracleError(f"episode {work.episode_index}: the truth has no masks for cameras {missing}")
        rows, tokens, reasons = [], [], []
        per_frame = np.zeros(subtasks.length, np.int64)
        targets = []
        for k, sub in enumerate(subtasks.subtasks):
            per_frame[sub.start_frame : sub.end_frame + 1] = k
            name = phrase_object(truth, sub.target)
            targets.append(truth.objects.index(name) + 1 if name is not None else 0)
        for t in range(subtasks.length):
            k = int(per_frame[t])
            for cam in work.cameras:
                lab = labels[cam][t]
                mask = (lab == targets[k]) if targets[k] else np.zeros(lab.shape, bool)
                has = bool(mask.any())
                row = {
                    "episode_index": work.episode_index,
                    "frame_index": t,
                    "index": work.index_start + t,
                    "camera": cam,
                    "subtask_index": k,
                    "has_target": has,
                    "box": _box(mask) if has else None,
                    "score": 1.0 if has else None,
                    "mask_height": int(mask.shape[0]),
                    "mask_width": int(mask.shape[1]),
                    "mask_rle": codec.rle_encode(mask) if has else [],
                }
                rows.append(row)
                tokens.append(grid.token_mask(mask, self.settings.grid, self.settings.token_mask))
                reasons.append(None if has else "not_detected")
        return StepOutput(Grounded(rows, np.stack(tokens), reasons))


def _box(mask: np.ndarray) -> list[float]:
    ys, xs = np.nonzero(mask)
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
