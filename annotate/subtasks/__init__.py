"""Subtasks: each instruction split into ordered subtasks {text, target, destination}, and every frame of
an episode assigned to one of them.

    from sam3d.annotate.subtasks import SubtaskStep, LLMDecomposer, OpenAIChatBackend
    step = SubtaskStep()                                    # rules + gripper events, the defaults
    step = SubtaskStep(decomposer=LLMDecomposer(OpenAIChatBackend(base_url=..., model=...), fallback=True))
    record = step.subtasks(episode)                         # -> schemas.records.EpisodeSubtasks
"""

from sam3d.annotate.subtasks.backends import BackendError, Completion, LocalCausalLMBackend, OpenAIChatBackend
from sam3d.annotate.subtasks.decompose import (
    Decomposer,
    Decomposition,
    DecompositionError,
    LLMDecomposer,
    RuleDecomposer,
    SubtaskCache,
    decompose_many,
)
from sam3d.annotate.subtasks.lerobot_language import (
    LanguageWriteError,
    read_lerobot_episodes,
    read_lerobot_subtask_spans,
    write_lerobot_language,
)
from sam3d.annotate.subtasks.output import SubtaskOutputError, parse_subtasks, subtasks_json_schema
from sam3d.annotate.subtasks.overrides import OverrideDecomposer, TaskMap, TaskMapError, load_task_map
from sam3d.annotate.subtasks.prompt import Prompt, load_prompt
from sam3d.annotate.subtasks.rules import NoTargetError, RuleParseError, decompose_rules
from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskEpisode, SubtaskStep
from sam3d.annotate.subtasks.temporal import (
    Assignment,
    AssignmentConfig,
    assign_frames,
    detect_gripper_events,
    frame_subtask_index,
)
from sam3d.annotate.subtasks.vlm import LocalVisionBackend, VLMDecomposer

__all__ = [
    "Assignment",
    "AssignmentConfig",
    "BackendError",
    "Completion",
    "Decomposer",
    "Decomposition",
    "DecompositionError",
    "EpisodeInput",
    "LLMDecomposer",
    "LanguageWriteError",
    "LocalCausalLMBackend",
    "LocalVisionBackend",
    "NoTargetError",
    "OverrideDecomposer",
    "OpenAIChatBackend",
    "Prompt",
    "RuleDecomposer",
    "RuleParseError",
    "SubtaskCache",
    "SubtaskEpisode",
    "SubtaskOutputError",
    "SubtaskStep",
    "TaskMap",
    "TaskMapError",
    "VLMDecomposer",
    "assign_frames",
    "decompose_many",
    "decompose_rules",
    "detect_gripper_events",
    "frame_subtask_index",
    "load_task_map",
    "load_prompt",
    "parse_subtasks",
    "read_lerobot_episodes",
    "read_lerobot_subtask_spans",
    "subtasks_json_schema",
    "write_lerobot_language",
]
