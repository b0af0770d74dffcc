"""`manifest.json`: what a feature store holds and how it was made.

The manifest is the first thing both stages read. `train/` checks its camera order, student grid,
teacher dimension and format version against the policy before step 1; `sam3d verify` checks the rest.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from sam3d.schemas.version import FORMAT_VERSION, parse_version


class _Model(BaseModel):
    # Unknown keys are an error: a typo in a hand-edited manifest must not pass silently.
    model_config = ConfigDict(extra="forbid", frozen=True)


DEFAULT_STATE_KEY, DEFAULT_ACTION_KEY = "observation.state", "action"


class SourceRef(_Model):
    """The dataset the store annotates."""

    kind: Literal["lerobot", "rosbag1", "rosbag2", "mcap", "calvin"]
    path: str | None = Field(None, description="Local path of the source as given to `sam3d annotate`.")
    repo_id: str | None = Field(None, description="Hub repo id, when the source is a LeRobot hub dataset.")
    revision: str | None = Field(None, description="Hub revision (commit) of the source, when known.")
    fingerprint: str = Field(
        description="sha256 over the source's identifying bytes (for LeRobot: meta/info.json, "
        "meta/tasks.parquet, the episodes metadata and every data file's size); changes when the data does."
    )
    dataset_root: str = Field(
        description="Where train/ finds the LeRobot v3 dataset: 'dataset' (inside the store, for a "
        "converted bag/MCAP/CALVIN source) or the source's own root."
    )
    state_key: str = Field(
        DEFAULT_STATE_KEY,
        description="The dataset feature that is the robot state (pi0's observation.state).",
    )
    action_key: str = Field(DEFAULT_ACTION_KEY, description="The dataset feature that is the action.")
    absent_episodes: list[int] = Field(
        default_factory=list,
        description="Episodes of the source absent from its local copy (files missing) when annotated.",
    )

    @model_serializer(mode="wrap")
    def _legacy_form(self, handler):
        # A source with the default keys and nothing absent is written exactly as before these fields.
        d = handler(self)
        for key, default in (("state_key", DEFAULT_STATE_KEY), ("action_key", DEFAULT_ACTION_KEY)):
            if d.get(key) == default:
                d.pop(key, None)
        if not self.absent_episodes:
            d.pop("absent_episodes", None)
        return d

    @model_validator(mode="after")
    def _has_location(self) -> SourceRef:
        if self.path is None and self.repo_id is None:
            raise ValueError("a source needs a path or a repo_id")
        return self


class StudentGrid(_Model):
    """The student's image-token grid: pi0 resizes each camera with padding to `input_size` and cuts
    `patch_size` patches, giving `grid_h x grid_w` tokens per camera in raster order."""

    input_size: int = 224
    patch_size: int = 14
    grid_h: int = 16
    grid_w: int = 16
    resize: Literal["resize_with_pad"] = "resize_with_pad"

    @property
    def tokens_per_camera(self) -> int:
        return self.grid_h * self.grid_w

    @model_validator(mode="after")
    def _consistent(self) -> StudentGrid:
        if self.input_size % self.patch_size or self.input_size // self.patch_size != self.grid_h:
            raise ValueError(
                f"grid {self.grid_h}x{self.grid_w} does not follow from input {self.input_size} / "
                f"patch {self.patch_size}"
            )
        if self.grid_h != self.grid_w:
            raise ValueError("pi0's image grid is square")
        return self


class TeacherSpec(_Model):
    """The frozen teacher whose tokens are the alignment targets, and how its input was made.

    Fields added after format 1.0 default to what every 1.0 store did (the whole frame, the image alone)."""

    name: str = Field(description="e.g. 'sam3d-dinov2-vitl14-reg4' or 'dinov2-vitl14-reg4' (public DINOv2).")
    weights_sha256: str = Field(description="sha256 of the safetensors file the teacher was loaded from.")
    block: int = Field(description="Transformer block whose output gives the tokens (1-based; 24 = last).")
    input_size: int = Field(518, description="Teacher input resolution in pixels (square).")
    dim: int = Field(description="D_T, the token width (1024 for ViT-L; twice that for image+mask concat).")
    patch_grid: int = Field(37, description="Teacher patch grid side before resampling (518 / 14 = 37).")
    input_mode: Literal["full", "crop"] = Field(
        "full",
        description="crop: SAM 3D's `crop_around_mask_with_padding` (the mask's box x crop_factor, square, "
        "zero-padded out of frame) resized to input_size; full: the whole frame padded to a square.",
    )
    crop_factor: float | None = Field(
        None, description="SAM 3D's box_size_factor of the crop (1.2); None in full mode."
    )
    inputs: Literal["image", "image+mask"] = Field(
        "image",
        description="image: the RGB branch (module_list.0) alone; image+mask: also SAM 3D's mask branch "
        "(module_list.1) on the binary mask, combined per token as `combine` says.",
    )
    combine: Literal["concat"] | None = Field(
        None,
        description="image+mask: concat = each branch's token L2-normalised, concatenated and scaled by "
        "1/sqrt(2) (unit norm, D_T = 2 x the width); None with the image alone.",
    )
    projection: bool = Field(
        False,
        description="SAM 3D's learned projection (projection_nets[branch]) + idx_emb[group] applied.",
    )
    preset: str | None = Field(None, description="The named target preset, when one was used.")
    resample: Literal["bilinear"] = "bilinear"
    antialias: bool = False
    normalized: Literal[True] = Field(True, description="Targets are L2-normalised per token before storing.")


class TokenMaskRule(_Model):
    """How a pixel mask becomes a token mask on the student grid (`sam3d.schemas.grid.token_cells`)."""

    tau: float = Field(
        0.5, ge=0.0, le=1.0, description="A cell is an object token when the mask covers >= tau of it."
    )
    dilation: int = Field(0, ge=0, description="Cells of dilation applied to the token mask (0 = none).")
    fallback: Literal["best-covered", "none"] = Field(
        "best-covered",
        description="A non-empty mask that covers no cell by tau: best-covered = its best-covered cell(s) and "
        "every cell covered >= fallback_floor become its tokens; none = it gets no tokens (format 1.0).",
    )
    fallback_floor: float = Field(
        0.25, ge=0.0, le=1.0, description="Coverage floor of the fallback (cells at or above it are kept)."
    )

    @model_serializer(mode="wrap")
    def _legacy_form(self, handler):
        # The 1.0 rule had no fallback; dumped without the new keys it hashes (in the grounding step's
        # config) exactly as 1.0 stores recorded it.
        d = handler(self)
        if self.fallback == "none":
            d.pop("fallback", None)
            d.pop("fallback_floor", None)
        return d


class TokenPackSpec(_Model):
    """How teacher tokens are stored: one safetensors pack per episode."""

    dtype: Literal["float16", "float32", "int8"] = "float16"
    # int8 packs store a per-token fp32 scale (`scales`, shape K) beside `tokens` (K x D_T):
    # value = int8 * scale. fp16/fp32 packs hold `tokens` alone.
    per_token_scale: bool = False
    sparse: Literal[True] = Field(
        True, description="Only object tokens are stored, in camera and raster order."
    )

    @model_validator(mode="after")
    def _scale_iff_int8(self) -> TokenPackSpec:
        if (self.dtype == "int8") != self.per_token_scale:
            raise ValueError("per_token_scale is required for int8 packs and only for them")
        return self


class StepRecord(_Model):
    """One annotation step as it ran: name, version and config, hashed so a changed setting is visible."""

    name: str
    version: str
    config: dict[str, Any] = Field(default_factory=dict)
    config_hash: str
    model_ids: list[str] = Field(default_factory=list)
    weight_hashes: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _hash_matches(self) -> StepRecord:
        if self.config_hash != config_hash(self.config):
            raise ValueError(f"step {self.name}: config_hash does not match its config")
        return self


class EditsRecord(_Model):
    """The edits file a store's supervision was corrected with (`sam3d annotate --edits`)."""

    path: str = Field(description="The edits file as applied (absolute); it lives outside the store.")
    sha256: str = Field(description="sha256 of the file's bytes as applied: `sam3d verify` compares it.")
    rejected: list[int] = Field(
        default_factory=list, description="Episodes rejected (journalled `rejected`; not trained on)."
    )
    supervision: dict[int, str] = Field(
        default_factory=dict,
        description="Episode -> digest of its subtasks/boundaries/target edits as applied: a later "
        "--edits run re-annotates the episodes whose digest changes.",
    )


class Manifest(_Model):
    format_version: str = FORMAT_VERSION
    package_version: str
    created: datetime = Field(default_factory=lambda: datetime.now(UTC))
    source: SourceRef
    fps: float = Field(gt=0)
    episodes: list[int] = Field(description="Episode indices this store is planned to hold (sorted, unique).")
    cameras: list[str] = Field(
        description="Camera feature keys of the dataset (any key), in the student's order: the dataset's "
        "feature order, which is the order lerobot gives pi0's image inputs (config.image_features)."
    )
    student_grid: StudentGrid = StudentGrid()
    teacher: TeacherSpec
    token_mask: TokenMaskRule = TokenMaskRule()
    token_pack: TokenPackSpec = TokenPackSpec()
    steps: list[StepRecord] = Field(default_factory=list)
    edits: EditsRecord | None = Field(None, description="The review edits applied, if any.")

    @model_serializer(mode="wrap")
    def _no_edits_key(self, handler):
        # A store without edits is written exactly as before the field existed.
        d = handler(self)
        if self.edits is None:
            d.pop("edits", None)
        return d

    @model_validator(mode="before")
    @classmethod
    def _legacy_rule(cls, data: Any) -> Any:
        # A manifest read from JSON whose token-mask rule has no `fallback` key predates the fallback (or
        # was made with it off): it had none. Rules built in code get the new default.
        rule = data.get("token_mask") if isinstance(data, dict) else None
        if isinstance(rule, dict) and "fallback" not in rule:
            data = dict(data, token_mask=dict(rule, fallback="none"))
        return data

    @field_validator("format_version")
    @classmethod
    def _version_form(cls, v: str) -> str:
        parse_version(v)
        return v

    @field_validator("episodes")
    @classmethod
    def _sorted_unique(cls, v: list[int]) -> list[int]:
        if v != sorted(set(v)) or any(e < 0 for e in v):
            raise ValueError("episodes must be sorted, unique and non-negative")
        return v

    @field_validator("cameras")
    @classmethod
    def _camera_keys(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("a store needs at least one camera")
        if len(set(v)) != len(v):
            raise ValueError(f"duplicate camera keys: {v}")
        bad = [c for c in v if not c or c.strip() != c]
        if bad:
            raise ValueError(f"camera keys must be dataset feature keys: {bad}")
        return v

    def to_json(self) -> str:
        return self.model_dump_json(indent=2) + "\n"


def config_hash(config: dict[str, Any]) -> str:
    """A stable short hash of a step's config (sorted-key JSON)."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
