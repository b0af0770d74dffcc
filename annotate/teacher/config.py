"""How the teacher's targets are made: `TargetConfig` and its named presets, taken by `Teacher.targets`
(`teacher.py`). The teacher step records its fields in its config, so they feed the step's config hash.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

InputMode = Literal["full", "crop"]
Inputs = Literal["image", "image+mask"]
# Named target settings: `sam3d` = SAM 3D's own view (the default), `dinov2-full` = the full-frame DINOv2
# baseline (what every format-1.0 store holds). A preset sets input_mode, inputs and projection.
TARGET_PRESETS: dict[str, dict] = {
    "sam3d": {"input_mode": "crop", "inputs": "image", "projection": True},
    "dinov2-full": {"input_mode": "full", "inputs": "image", "projection": False},
}


@dataclass(frozen=True)
class TargetConfig:
    """How targets are made (recorded in the manifest's TeacherSpec and the step's config). `preset`, when
    given, sets `input_mode`, `inputs` and `projection` to its values (`TARGET_PRESETS`)."""

    input_mode: InputMode = "crop"
    inputs: Inputs = "image"
    projection: bool = True  # SAM 3D's learned projection + idx_emb on top of the DINOv2 tokens
    antialias: bool = False  # antialiased bilinear resize from 37 x 37 to 16 x 16
    crop_factor: float = 1.2  # SAM 3D's box_size_factor (crop mode)
    batch_size: int = 16  # images per teacher forward
    preset: str | None = None

    def __post_init__(self) -> None:
        if self.preset is not None:
            if self.preset not in TARGET_PRESETS:
                raise ValueError(
                    f"unknown teacher preset {self.preset!r}; choose from {sorted(TARGET_PRESETS)}"
                )
            for k, v in TARGET_PRESETS[self.preset].items():
                object.__setattr__(self, k, v)
        if self.input_mode not in ("full", "crop"):
            raise ValueError(f"input_mode must be 'full' or 'crop', got {self.input_mode!r}")
        if self.inputs not in ("image", "image+mask"):
            raise ValueError(f"inputs must be 'image' or 'image+mask', got {self.inputs!r}")
        if self.batch_size < 1:
            raise ValueError("batch_size must be >= 1")

    @property
    def needs_masks(self) -> bool:
        return self.input_mode == "crop" or self.inputs == "image+mask"

    def replace(self, **changes) -> TargetConfig:
        return dataclasses.replace(self, **changes)
