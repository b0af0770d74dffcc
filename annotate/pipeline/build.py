"""Building the steps a config names: the models are loaded here, once per process (or per Ray actor).

The `tiny` preset first writes its models (real architectures, tiny, random weights, seeded so every
build is identical) under `config.tiny_models_dir` and then loads them through exactly the loaders a
real checkpoint goes through.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sam3d.annotate.pipeline.config import AnnotateConfig, ConfigError
from sam3d.annotate.pipeline.step import Step
from sam3d.schemas.manifest import StudentGrid, TokenMaskRule

TINY_TEACHER_DIR = "teacher-tiny-random"

# The fields of each stage's config that `AnnotateConfig` sets: {the stage config's name: AnnotateConfig's}.
SUBTASKS_FIELDS = {
    "backend": "llm",
    "url": "llm_url",
    "model": "llm_model",
    "model_path": "llm_model_path",
    "fallback": "llm_fallback",
    "vision": "llm_vision",
    "max_subtasks": "max_subtasks",
    "override_instruction": "instruction",
    "task_map": "task_map",
}
GROUNDING_FIELDS = {name: name for name in ("box_threshold", "text_threshold", "redetect_every")}
TARGET_FIELDS = {
    "input_mode": "teacher_mode",
    "inputs": "teacher_inputs",
    "projection": "teacher_projection",
    "preset": "teacher_preset",
    "batch_size": "batch_size",
}


def stage_fields(cfg: AnnotateConfig, names: dict[str, str]) -> dict[str, Any]:
    """`cfg`'s values under a stage config's field names (`SUBTASKS_FIELDS`, `GROUNDING_FIELDS`, ...)."""
    return {field: getattr(cfg, ours) for field, ours in names.items()}


@dataclass(frozen=True)
class ModelPaths:
    detector: str
    segmenter: str
    teacher: str


def model_paths(cfg: AnnotateConfig) -> ModelPaths:
    """Where each model comes from (building the tiny preset's models if asked and not there yet)."""
    from sam3d.annotate.grounding.detect import DEFAULT_DETECTOR
    from sam3d.annotate.grounding.segment import DEFAULT_SEGMENTER

    if cfg.preset == "tiny":
        from sam3d.annotate.grounding.tiny import build_tiny

        tiny = None
        if cfg.detector is None or cfg.segmenter is None:
            tiny = build_tiny(cfg.tiny_models_dir)
        teacher = cfg.teacher or str(ensure_tiny_teacher(cfg.tiny_models_dir))
        return ModelPaths(
            detector=cfg.detector or str(tiny.detector),
            segmenter=cfg.segmenter or str(tiny.segmenter),
            teacher=teacher,
        )
    if cfg.teacher is None:
        raise ConfigError(
            "--teacher PATH is required with --preset default: a teacher folder made once from SAM 3D's "
            "checkpoint with `sam3d teacher convert ss_generator.ckpt --out teacher/` (or a DINOv2 one); "
            "--preset tiny uses a tiny random-weight teacher instead"
        )
    return ModelPaths(cfg.detector or DEFAULT_DETECTOR, cfg.segmenter or DEFAULT_SEGMENTER, cfg.teacher)


def ensure_tiny_teacher(root: Path) -> Path:
    from sam3d.annotate.teacher import write_random_teacher
    from sam3d.annotate.teacher.weights import TeacherError, load_teacher_model

    folder = Path(root) / TINY_TEACHER_DIR
    try:
        load_teacher_model(folder)
        return folder
    except (TeacherError, OSError, ValueError):
        return write_random_teacher(folder, "tiny", seed=0)


def token_rule(cfg: AnnotateConfig) -> TokenMaskRule:
    return TokenMaskRule(tau=cfg.tau, dilation=cfg.dilation, fallback=cfg.token_fallback)


def build_subtask_step(cfg: AnnotateConfig):
    """The subtasks step the config names (no model is loaded here: an LLM or VLM loads on first use),
    with the instruction overrides; cheap, so `run` builds it first to check every instruction."""
    from sam3d.annotate.subtasks.config import SubtasksConfig, UsageError, build_decomposer, uses_vision
    from sam3d.annotate.subtasks.step import SubtaskStep
    from sam3d.annotate.subtasks.temporal import AssignmentConfig

    scfg = SubtasksConfig(
        **stage_fields(cfg, SUBTASKS_FIELDS),
        cache_dir=cfg.step_cache_dir / "llm" if cfg.llm != "rules" else None,
    )
    try:
        decomposer = build_decomposer(scfg)
    except UsageError as e:
        raise ConfigError(
            str(e)
            .replace("--backend", "--llm")
            .replace("--vision", "--llm-vision")
            .replace("--model-path", "--llm-model-path")
            .replace("--model ", "--llm-model ")
        ) from None
    model_id = {
        "rules": "rules",
        "openai": f"openai:{cfg.llm_model}",
        "local": f"local:{cfg.llm_model_path}",
    }[cfg.llm]
    if uses_vision(scfg):
        model_id = f"vlm-{model_id}"
    return SubtaskStep(decomposer=decomposer, assignment=AssignmentConfig(), model_id=model_id)


def build_steps(
    cfg: AnnotateConfig, paths: ModelPaths, grid: StudentGrid = StudentGrid(), subtasks: Step | None = None
) -> list[Step]:
    """The steps the pipeline runs, in order: subtasks -> grounding -> teacher, models loaded on
    `cfg.device` (`subtasks`: the step `build_subtask_step` made already)."""
    # Our progress display is the one to watch; transformers' per-model "Loading weights" bars are noise.
    from transformers.utils import logging as hf_logging

    from sam3d.annotate.grounding.detect import load_detector
    from sam3d.annotate.grounding.segment import load_segmenter
    from sam3d.annotate.grounding.step import GroundingConfig, GroundingStep
    from sam3d.annotate.teacher import TargetConfig, TeacherStep, load_teacher
    from sam3d.device import resolve_device

    hf_logging.disable_progress_bar()
    if subtasks is None:
        subtasks = build_subtask_step(cfg)

    device = resolve_device(cfg.device)
    gcfg = GroundingConfig(**stage_fields(cfg, GROUNDING_FIELDS), token_mask=token_rule(cfg), grid=grid)
    if cfg.grounding == "oracle":
        from sam3d.annotate.grounding.oracle import OracleGroundingStep, check_truth

        grounding = OracleGroundingStep(dataset=check_truth(cfg.dataset), settings=gcfg)
    else:
        detector = load_detector(paths.detector, device=device, dtype=cfg.dtype, batch_size=cfg.batch_size)
        segmenter = load_segmenter(paths.segmenter, device=device, dtype=cfg.dtype, batch_size=cfg.batch_size)
        grounding = GroundingStep(detector=detector, segmenter=segmenter, settings=gcfg)

    teacher_dtype = (
        None if cfg.dtype == "auto" else {"bf16": "bfloat16", "fp32": "float32"}.get(cfg.dtype, cfg.dtype)
    )
    teacher = load_teacher(paths.teacher, device=device, dtype=teacher_dtype)
    tcfg = TargetConfig(**stage_fields(cfg, TARGET_FIELDS))
    return [subtasks, grounding, TeacherStep(teacher, tcfg, grid)]
