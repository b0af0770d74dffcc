"""SAM 3D teacher tokens: SAM 3D's DINOv2-reg condition encoder, resampled onto the student's grid.

Public API (what the annotate pipeline uses):
    load_teacher(path, device, dtype) -> Teacher
    Teacher.targets(frames, token_masks, grid, TargetConfig(...), masks=None) -> TeacherTargets
    Teacher.spec(config) -> schemas.manifest.TeacherSpec
    TeacherStep(teacher, config, grid).targets(episode, token_masks, masks) -> EpisodeTargets
    TeacherStep(...).run(work) -> StepOutput (the pipeline's step, `sam3d.annotate.pipeline.step`)
    convert_checkpoint(ss_generator.ckpt, out, trust_pickle=True) / write_random_teacher(out, "tiny")

Names resolve lazily, so importing the package (e.g. for the CLI) does not import torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "PRESETS": "arch",
    "ProjectionArch": "arch",
    "TeacherModel": "arch",
    "ViTArch": "arch",
    "Window": "geometry",
    "crop_window": "geometry",
    "full_window": "geometry",
    "resampling": "geometry",
    "EpisodeTargets": "step",
    "TeacherStep": "step",
    "TeacherTokens": "step",
    "TargetConfig": "config",
    "Teacher": "teacher",
    "TeacherInputError": "teacher",
    "TeacherTargets": "teacher",
    "load_teacher": "teacher",
    "TeacherError": "checkpoint",
    "convert_checkpoint": "weights",
    "load_teacher_model": "weights",
    "write_random_teacher": "weights",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"sam3d.annotate.teacher.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'sam3d.annotate.teacher' has no attribute {name!r}")
