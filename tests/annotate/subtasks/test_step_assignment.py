"""The subtasks step and the frame assignment: a decomposer that sees the frames gets each episode (no
memo by instruction), its spans reach the assignment, and an overridden instruction is recorded with the
dataset's own."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from fixtures.libero_layout import libero_episode
from sam3d.annotate.subtasks.decompose import Decomposition, RuleDecomposer
from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
from sam3d.annotate.subtasks.temporal import detect_gripper_events


@dataclass
class FramesDecomposer:
    """A decomposer that looks at the episode (as the VLM ones do): the rules' subtasks for a fixed
    instruction, with spans read from the episode's own gripper command (one grasp, then a push)."""

    instruction: str
    label: str = "frames"
    sees_frames: ClassVar[bool] = True
    seen: list[Any] = field(default_factory=list)

    def describe(self) -> dict:
        return {"backend": "frames"}

    def decompose(self, instruction: str, episode: Any = None) -> Decomposition:
        self.seen.append(episode)
        d = RuleDecomposer().decompose(self.instruction)
        ((_, release),) = detect_gripper_events(episode.action[:, -1]).cycles(episode.length)
        spans = ((0, release + 1), (release + 2, episode.length - 1))
        return Decomposition(d.subtasks, "frames:test", instruction=self.instruction, spans=spans)


def _input(i: int, ep, text: str = "task 1") -> EpisodeInput:
    return EpisodeInput(i, text, ep.state, ep.action, ep.length)


def test_a_decomposer_that_sees_frames_gets_every_episode_and_its_spans_are_used():
    dec = FramesDecomposer("put the black bowl in the top drawer and close it")
    step = SubtaskStep(decomposer=dec)
    eps = [libero_episode("place_then_push", s) for s in (0, 1)]
    recs = [step.subtasks(_input(i, ep)) for i, ep in enumerate(eps)]
    assert [e.episode_index for e in dec.seen] == [0, 1]  # same instruction, no memo: each episode seen
    for rec, ep in zip(recs, eps, strict=True):
        ((_, release),) = detect_gripper_events(ep.action[:, -1]).cycles(ep.length)
        assert rec.assignment == "vlm" and rec.boundaries == ["vlm"]
        assert rec.subtasks[1].start_frame == release + 2
        assert [s.kind for s in rec.subtasks] == ["grasp", "contact"]
        # The effective instruction is recorded, and the dataset's own beside it.
        assert rec.instruction == dec.instruction and rec.source_instruction == "task 1"


def test_rules_decomposer_is_memoised_and_records_no_source_instruction():
    ep = libero_episode("place_press_place", 0)
    step = SubtaskStep()
    a = step.subtasks(_input(0, ep, ep.instruction))
    b = step.subtasks(_input(1, ep, ep.instruction))
    assert a.subtasks == b.subtasks and a.source_instruction is None and a.instruction == ep.instruction
    assert [s.kind for s in a.subtasks] == ["grasp", "contact", "grasp"]
    assert a.assignment == "aligned" and a.boundaries == ["release", "grasp"]
    for (lo, hi), sub in zip(ep.windows, a.subtasks[1:], strict=True):
        assert lo <= sub.start_frame <= hi
