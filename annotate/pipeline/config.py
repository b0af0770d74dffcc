"""The resolved settings of one `sam3d annotate` run, and the named presets.

`AnnotateConfig` is what the CLI builds and `run()` takes; it is written as JSON beside the store
(`DIR/annotate/config.json`). Presets fill in the models: `tiny` builds each real architecture tiny with
random weights (saved with `save_pretrained`, loaded back through the same path a real checkpoint takes:
tests, the demo), `default` names the real checkpoints (Grounding DINO base, SAM2.1 hiera-large; the
SAM 3D teacher must be given, converted once with `sam3d teacher convert`).
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from sam3d.annotate.grounding.track import GroundingConfig
from sam3d.annotate.pipeline.plan import EpisodeRange, Shard
from sam3d.annotate.subtasks.config import Backend, SubtasksConfig, Vision
from sam3d.errors import UserError
from sam3d.schemas.fileio import cache_root
from sam3d.schemas.manifest import TokenMaskRule

PRESETS = ("tiny", "default")
Executor = Literal["local", "ray"]
TeacherMode = Literal["full", "crop"]  # the whole frame, or SAM 3D's 1.2x mask-box crop
TeacherInputs = Literal["image", "image+mask"]  # the RGB branch, or also SAM 3D's mask branch
TeacherPreset = Literal["sam3d", "dinov2-full"]  # named target settings (annotate.teacher.TARGET_PRESETS)
TokenFallback = Literal["best-covered", "none"]  # a mask too small for any cell by tau: best cells, or none
TokenDtype = Literal["float16", "float32", "int8"]
# The detector + SAM2, or the simulator's true masks (annotate.grounding.oracle).
Grounding = Literal["models", "oracle"]


class ConfigError(UserError, ValueError):
    """A bad option value; the message names the option."""


def default_models_dir() -> Path:
    """Where the `tiny` preset's models are built (once): `models/` under the cache root."""
    return cache_root() / "models"


@dataclass(frozen=True)
class AnnotateConfig:
    dataset: str  # a LeRobot v3 root or repo id, a bag / MCAP file, or a folder of them (with mapping)
    out: Path
    mapping: Path | None = None  # TOML topic mapping for bags / MCAP (`sam3d ingest inspect` proposes one)
    preset: str = "default"
    episodes: EpisodeRange = EpisodeRange()
    shard: Shard = Shard()
    executor: Executor = "local"
    workers: int = 1  # Ray actors (one model copy each); one per GPU on a GPU node
    gpus_per_worker: float = 0.0  # Ray: GPUs each actor reserves (1 on a GPU node)
    overwrite: bool = False
    dry_run: bool = False
    gpu: str = "h100"  # --dry-run: the GPU the estimate is for
    step_cache: Path | None = None  # default DIR/step_cache
    models_dir: Path | None = None  # tiny preset: where the tiny models are built (default_models_dir())
    device: str = "auto"
    dtype: str = "auto"
    cameras: tuple[str, ...] | None = None  # default: every camera of the dataset, in its order
    state_key: str | None = None  # default: found by what it is (ingest.lerobot_features)
    action_key: str | None = None
    progress: bool = True
    # subtasks: SubtasksConfig's backend, url, model, model_path and fallback
    llm: Backend = SubtasksConfig.backend
    llm_model: str | None = SubtasksConfig.model  # openai: the served model name
    llm_url: str = SubtasksConfig.url
    llm_model_path: Path | None = SubtasksConfig.model_path  # local: a transformers causal LM folder
    llm_fallback: bool = SubtasksConfig.fallback  # an LLM that fails validation falls back to the rules
    llm_vision: Vision = SubtasksConfig.vision  # the LLM is shown contact sheets of the episode (a VLM)
    max_subtasks: int = SubtasksConfig.max_subtasks
    # instruction overrides (recorded in the subtasks step's config)
    instruction: str | None = SubtasksConfig.override_instruction  # every episode's instruction
    task_map: Path | None = SubtasksConfig.task_map  # TOML: task string -> instruction or subtasks
    edits: Path | None = None  # a reviewer's edits file (annotate.review.edits): per-episode corrections
    # grounding
    grounding: Grounding = "models"
    detector: str | None = None  # hub id or folder; None: the preset's
    segmenter: str | None = None
    box_threshold: float = GroundingConfig.box_threshold
    text_threshold: float = GroundingConfig.text_threshold
    redetect_every: int = GroundingConfig.redetect_every
    batch_size: int = 16
    # token masks
    tau: float = TokenMaskRule.model_fields["tau"].default
    dilation: int = TokenMaskRule.model_fields["dilation"].default
    token_fallback: TokenFallback = TokenMaskRule.model_fields["fallback"].default
    # teacher
    teacher: str | None = None  # converted SAM 3D teacher folder (or a DINOv2 one); None: the preset's
    # Defaults: SAM 3D's own view of the object (annotate.teacher.TargetConfig's defaults).
    teacher_mode: TeacherMode = "crop"
    teacher_inputs: TeacherInputs = "image"
    teacher_projection: bool = True
    teacher_preset: TeacherPreset | None = None  # when given, sets mode, inputs and projection
    token_dtype: TokenDtype = "float16"
    extra: dict[str, Any] = field(default_factory=dict)  # forward-compatible knobs, recorded verbatim

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            near = difflib.get_close_matches(self.preset, PRESETS, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"--preset {self.preset!r}: unknown preset (one of {', '.join(PRESETS)}){hint}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.redetect_every < 1:
            raise ConfigError(f"--redetect-every must be >= 1, got {self.redetect_every}")
        if not 0.0 <= self.tau <= 1.0:
            raise ConfigError(f"--tau must be within [0, 1], got {self.tau}")
        if self.dilation < 0:
            raise ConfigError(f"--dilation must be >= 0, got {self.dilation}")
        for name in ("box_threshold", "text_threshold"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(
                    f"--{name.replace('_', '-')} must be within [0, 1], got {getattr(self, name)}"
                )

    @property
    def step_cache_dir(self) -> Path:
        return self.step_cache if self.step_cache is not None else self.out / "step_cache"

    @property
    def tiny_models_dir(self) -> Path:
        return self.models_dir if self.models_dir is not None else default_models_dir()

    def replace(self, **changes: Any) -> AnnotateConfig:
        return dataclasses.replace(self, **changes)

    def to_json_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["episodes"] = str(self.episodes)
        d["shard"] = str(self.shard)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
