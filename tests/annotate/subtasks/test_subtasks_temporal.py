"""Temporal assignment: gripper events, proportional fallback, dataset spans."""

from __future__ import annotations

import numpy as np
import pytest

from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
from sam3d.annotate.subtasks.temporal import (
    AssignmentConfig,
    assign_frames,
    detect_gripper_events,
    frame_subtask_index,
    gripper_channel,
    gripper_closed,
    proportional_spans,
    spans_from_cycles,
    tile_spans,
)
from sam3d.demo.sample import TASKS, make_episode

TWO_SUBTASK_TASK = next(i for i, (_, pairs) in enumerate(TASKS) if len(pairs) == 2)


def _square(length: int, closed: list[tuple[int, int]], open_v: float, closed_v: float) -> np.ndarray:
    x = np.full(length, open_v, np.float32)
    for a, b in closed:
        x[a:b] = closed_v
    return x


@pytest.mark.parametrize(
    "open_v, closed_v", [(-1.0, 1.0), (1.0, -1.0), (0.04, 0.0), (0.0, 255.0), (1.0, 0.0)], ids=str
)
def test_events_from_either_polarity(open_v, closed_v):
    """LIBERO's action (-1 open, +1 close), a finger width (open high), a 0-255 command: all the same."""
    x = _square(60, [(10, 22), (35, 50)], open_v, closed_v)
    ev = detect_gripper_events(x)
    assert ev.closes == (10, 35) and ev.opens == (22, 50)
    assert ev.cycles(60) == [(10, 22), (35, 50)]


def test_explicit_polarity_and_closed_at_the_end():
    x = _square(40, [(5, 12), (30, 40)], 0.0, 1.0)  # still closed at the last frame
    ev = detect_gripper_events(x, polarity="closed_high")
    assert ev.closes == (5, 30) and ev.opens == (12,)
    assert ev.cycles(40) == [(5, 12), (30, 40)]
    # The wrong polarity reads the complement (and says so by giving different events).
    assert detect_gripper_events(x, polarity="closed_low").closes != ev.closes


def test_noise_and_chatter_are_not_events():
    rng = np.random.default_rng(0)
    x = _square(80, [(20, 45)], 0.04, 0.0) + rng.normal(0, 0.002, 80).astype(np.float32)
    x[30] = 0.04  # one-frame blip open while holding
    x[60] = 0.0  # one-frame blip closed while open
    ev = detect_gripper_events(x, min_hold=2)
    assert ev.closes == (20,) and ev.opens == (45,)


def test_partly_closed_on_an_object_still_counts():
    # Closing on a wide object stops the fingers at 60 % of the open width; an empty grasp closes fully.
    x = np.full(60, 0.04, np.float32)
    x[10:20] = 0.024
    x[35:45] = 0.0
    assert detect_gripper_events(x).closes == (10, 35)


def test_constant_or_empty_signal_has_no_events():
    assert detect_gripper_events(np.ones(20)).closes == ()
    assert detect_gripper_events(np.zeros(0)).closes == ()
    assert not gripper_closed(np.full(5, np.nan)).any()


def test_nan_samples_hold_the_last_value():
    x = _square(30, [(10, 20)], -1.0, 1.0)
    x[15] = np.nan
    x[0] = np.nan
    ev = detect_gripper_events(x)
    assert ev.closes == (10,) and ev.opens == (20,)


def test_direct_arrays_boundaries_within_two_frames():
    """Known events: three pick-and-places; the true boundary lies between release k and grasp k+1."""
    length = 90
    closed = [(8, 22), (38, 52), (68, 82)]
    action = np.zeros((length, 7), np.float32)
    action[:, -1] = _square(length, closed, -1.0, 1.0)
    truth = [0, 30, 60]  # half way between releases (22, 52) and grasps (38, 68)
    a = assign_frames(3, length, action=action)
    assert a.method == "gripper_events" and a.note is None
    assert all(abs(s - t) <= 2 for (s, _), t in zip(a.spans, truth, strict=True))
    assert a.spans[-1][1] == length - 1


@pytest.mark.parametrize("n_frames", [30, 40, 57])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("source", ["action", "state"])
def test_fixture_episodes_boundaries_within_two_frames(n_frames, seed, source):
    ep = make_episode(seed=seed, n_frames=n_frames, task=TWO_SUBTASK_TASK)
    record = SubtaskStep().subtasks(
        EpisodeInput(
            seed,
            ep.instruction,
            ep.state if source == "state" else None,
            ep.action if source == "action" else None,
            ep.length,
            state_names=("x", "y", "z", "gripper"),
            action_names=("dx", "dy", "dz", "grip"),
        )
    )
    assert record.assignment == "gripper_events"
    assert [(s.target, s.destination) for s in record.subtasks] == [tuple(p) for p in ep.targets]
    for sub, (start, end) in zip(record.subtasks, ep.subtask_spans, strict=True):
        assert abs(sub.start_frame - start) <= 2 and abs(sub.end_frame - end) <= 2
    # Each subtask holds its own grasp and release.
    for sub, c, o in zip(record.subtasks, ep.gripper_close_frames, ep.gripper_open_frames, strict=True):
        assert sub.start_frame <= c < o <= sub.end_frame


def test_fixture_episodes_through_the_session_fixture(synthetic_episodes):
    for i, ep in enumerate(synthetic_episodes):
        rec = SubtaskStep().subtasks(EpisodeInput(i, ep.instruction, ep.state, ep.action, ep.length))
        assert len(rec.subtasks) == len(ep.subtask_spans)
        for sub, (start, _) in zip(rec.subtasks, ep.subtask_spans, strict=True):
            assert abs(sub.start_frame - start) <= 2


def test_count_mismatch_is_aligned_and_keeps_each_grasp_whole():
    """Three grasp cycles for two subtasks (a regrasp): no proportional split any more; every cycle's frames
    stay on one subtask, and the boundary lies between a release and the next grasp."""
    cycles = [(10, 20), (30, 40), (45, 55)]
    action = _square(60, cycles, -1.0, 1.0)
    a = assign_frames(2, 60, action=action, config=AssignmentConfig(gripper="action"))
    assert a.method == "aligned" and a.evidence == ("grasp",)
    b = a.spans[1][0]
    assert b in (25, 43)  # half way from release 20 to grasp 30, or from release 40 to grasp 45
    assert all(not (c < b < o) for c, o in cycles)


def test_a_contact_subtask_gets_no_grasp_without_motion():
    """kinds alone: one grasp and a contact subtask after it; no state to see the push in, so the contact
    shares the travel after the release (never the held frames)."""
    action = _square(60, [(10, 25)], -1.0, 1.0)
    a = assign_frames(2, 60, action=action, kinds=["grasp", "contact"])
    assert a.method == "aligned" and a.spans[0][1] >= 25 and a.evidence == ("release",)


def test_auto_tries_state_when_action_does_not_fit():
    state = np.zeros((60, 2), np.float32)
    state[:, 1] = _square(60, [(10, 20), (40, 50)], 1.0, 0.0)
    action = np.zeros((60, 2), np.float32)  # no gripper command recorded
    a = assign_frames(2, 60, state=state, action=action)
    assert a.method == "gripper_events" and a.spans[1][0] == 30


def test_no_gripper_data_is_proportional_and_recorded():
    a = assign_frames(3, 10)
    assert a.method == "proportional" and a.spans == ((0, 2), (3, 6), (7, 9))
    assert "no action" in a.note and "no state" in a.note
    assert a.evidence == ("proportional", "proportional")
    a = assign_frames(2, 10, action=np.ones(12))
    assert "action has 12 frames, episode 10" in a.note


def test_single_subtask_and_dataset_spans():
    assert assign_frames(1, 15).method == "single"
    a = assign_frames(2, 30, dataset_spans=[(2, 11), (14, 29)])
    assert a.method == "dataset_spans" and a.spans == ((0, 13), (14, 29))
    a = assign_frames(2, 30, dataset_spans=[(0, 29)], action=_square(30, [(3, 8), (18, 25)], -1, 1))
    assert a.method == "gripper_events" and "1 span(s) do not match the 2 subtasks" in a.note


def test_dataset_spans_with_texts_take_precedence():
    """A LeRobot 0.6 / CALVIN-style episode with its own labelled spans: each span's text is decomposed."""
    from sam3d.annotate.subtasks.lerobot_language import LanguageSpan

    spans = (LanguageSpan(0, 11, "open the drawer"), LanguageSpan(12, 29, "put the cup in the drawer"))
    rec = SubtaskStep().subtasks(EpisodeInput(3, "tidy up", None, None, 30, spans=spans))
    assert rec.assignment == "dataset_spans"
    assert [(s.target, s.destination, s.start_frame, s.end_frame) for s in rec.subtasks] == [
        ("drawer", None, 0, 11),
        ("cup", "drawer", 12, 29),
    ]
    # A span whose text has two subtasks is split by the gripper inside it.
    action = _square(30, [(14, 18), (23, 27)], -1.0, 1.0)
    spans = (
        LanguageSpan(0, 11, "open the drawer"),
        LanguageSpan(12, 29, "put the cup in the drawer and put the spoon in the drawer"),
    )
    rec = SubtaskStep().subtasks(EpisodeInput(3, "tidy up", None, action, 30, spans=spans))
    assert [(s.target, s.start_frame) for s in rec.subtasks] == [("drawer", 0), ("cup", 12), ("spoon", 21)]


def test_more_subtasks_than_frames_is_recorded():
    rec = SubtaskStep().subtasks(EpisodeInput(0, "put both the cup and the bowl in the sink", None, None, 1))
    assert len(rec.subtasks) == 1 and "kept the first 1" in rec.note


def test_helpers():
    assert proportional_spans(3, 10) == [(0, 2), (3, 6), (7, 9)]
    with pytest.raises(ValueError, match="cannot split 2 frames into 3"):
        proportional_spans(3, 2)
    assert spans_from_cycles([(2, 5), (9, 12)], 15, boundary=0.0) == [(0, 4), (5, 14)]
    assert spans_from_cycles([(2, 5), (9, 12)], 15, boundary=1.0) == [(0, 8), (9, 14)]
    assert tile_spans([(5, 9), (12, 20), (12, 14)], 25) == [(0, 11), (12, 24)]
    idx = frame_subtask_index([(0, 3), (4, 9)], 10)
    assert idx.tolist() == [0] * 4 + [1] * 6
    with pytest.raises(ValueError, match="do not cover"):
        frame_subtask_index([(0, 3)], 10)
    with pytest.raises(ValueError, match="boundary"):
        AssignmentConfig(boundary=1.5)


def test_step_pickles_and_memoises_per_instruction():
    import pickle

    from sam3d.annotate.subtasks.decompose import RuleDecomposer, decompose_many

    calls = []

    class Counting(RuleDecomposer):
        def decompose(self, instruction):
            calls.append(instruction)
            return super().decompose(instruction)

    step = SubtaskStep(decomposer=Counting())
    for i in range(6):
        step.subtasks(EpisodeInput(i, ["open the drawer", "close the drawer"][i % 2], None, None, 5))
    assert calls == ["open the drawer", "close the drawer"]
    plain = SubtaskStep()
    plain.subtasks(EpisodeInput(0, "open the drawer", None, None, 5))
    clone = pickle.loads(pickle.dumps(plain))  # Ray/multiprocessing workers get the config, not the memo
    assert clone == plain and clone._memo == {} and len(plain._memo) == 1
    assert plain.config()["decomposer"] == {"backend": "rules", "rules_version": "1"}
    out = decompose_many(RuleDecomposer(), ["open the drawer", " open the drawer", "close it now"][:2])
    assert list(out) == ["open the drawer"]


def test_step_over_the_pipeline_work_item_counts_llm_answers():
    """`run(work)` is `subtasks(episode)` plus the LLM answers it asked for: every attempt of an
    instruction new to the step, none for a memoised one or one the disk cache answered."""
    from dataclasses import replace

    from sam3d.annotate.pipeline.step import EpisodeWork, step_key
    from sam3d.annotate.subtasks.decompose import Attempt, RuleDecomposer

    class TwoAttempts(RuleDecomposer):
        def decompose(self, instruction):
            d = super().decompose(instruction)
            attempts = (Attempt("{", "not JSON"), Attempt("[]", None))
            return replace(d, attempts=attempts, cached=instruction.startswith("close"))

    step = SubtaskStep(decomposer=TwoAttempts(), model_id="rules")

    def work(i: int, text: str) -> EpisodeWork:
        return EpisodeWork(EpisodeInput(i, text, None, None, 5), {}, (), 0)

    first = step.run(work(0, "open the drawer"))
    assert first.value == SubtaskStep().subtasks(EpisodeInput(0, "open the drawer", None, None, 5))
    assert first.calls == {"llm": 2} and set(first.seconds) == {"llm"}
    assert step.run(work(1, "open the drawer")).calls == {"llm": 0}  # memoised
    assert step.run(work(2, "close the drawer")).calls == {"llm": 0}  # answered from the disk cache
    assert step.load(step.dump(first.value)) == first.value
    # The stage's version moved to 2 with subtask kinds and the aligned assignment: step caches written
    # before it are not reused.
    rec = step.record()
    assert (rec.name, rec.version, rec.model_ids, rec.weight_hashes) == ("subtasks", "1+2", ["rules"], {})
    assert rec.config == step.config() and step_key(step).startswith("subtasks-v1+2-")


def test_gripper_channel_of_a_channel_or_an_array():
    arr = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(gripper_channel(arr), arr[:, -1])  # default: the last dimension
    np.testing.assert_array_equal(gripper_channel(arr, 0), arr[:, 0])
    np.testing.assert_array_equal(gripper_channel(arr[:, 1]), arr[:, 1])  # already a channel
    assert gripper_channel(None) is None and gripper_channel(np.zeros((4, 0))) is None
    assert gripper_channel(np.zeros((2, 2, 2))) is None
