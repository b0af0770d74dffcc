"""Kind-aware frame assignment on scripted episodes in LIBERO's layout with known subtask windows."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures.libero_layout import CASES, libero_episode
from sam3d.annotate.subtasks.align import align_events, place_boundaries
from sam3d.annotate.subtasks.evidence import Event, held_runs, mirrored_fingers
from sam3d.annotate.subtasks.kinds import subtask_kind
from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
from sam3d.annotate.subtasks.temporal import assign_frames, detect_gripper_events

SEEDS = range(12)
STATE_NAMES = (
    "eef_x",
    "eef_y",
    "eef_z",
    "axis_angle_0",
    "axis_angle_1",
    "axis_angle_2",
    "finger_0",
    "finger_1",
)


def _assign(ep, **overrides):
    kw = dict(
        state=ep.state,
        action=ep.action,
        state_full=ep.state,
        kinds=[subtask_kind(t, g) for t, g, _ in ep.subtasks],
    )
    kw.update(overrides)
    return assign_frames(len(ep.subtasks), ep.length, **kw)


def _inside(a, ep) -> list[bool]:
    return [lo <= s <= hi for (s, _), (lo, hi) in zip(a.spans[1:], ep.windows, strict=True)]


def test_at_least_90_percent_of_boundaries_in_their_window_per_case():
    for case in CASES:
        hits = [
            h
            for seed in SEEDS
            for h in _inside(_assign(libero_episode(case, seed)), libero_episode(case, seed))
        ]
        assert np.mean(hits) >= 0.9, (case, np.mean(hits))


@pytest.mark.parametrize("variant", ["state_only", "no_kinds", "x_y_z_gripper"])
def test_other_layouts_and_no_kinds_still_land_in_the_windows(variant):
    """Without the action (closures read from the finger width), without kinds (the evidence decides),
    and a generic [x, y, z, gripper] state (the height and width found by name)."""
    hits = []
    for case in CASES:
        for seed in range(6):
            ep = libero_episode(case, seed)
            if variant == "state_only":
                a = _assign(ep, action=None)
            elif variant == "no_kinds":
                a = _assign(ep, kinds=None)
            else:
                st = np.concatenate([ep.state[:, :3], ep.state[:, 6:7] * 2], axis=1)
                a = _assign(ep, state=st, state_full=st, state_names=("x", "y", "z", "gripper"))
            hits += _inside(a, ep)
    assert np.mean(hits) >= 0.9


def test_methods_and_evidence_per_case():
    push = _assign(libero_episode("place_then_push", 0))
    assert push.method == "aligned" and push.evidence == ("release",)
    turn = _assign(libero_episode("turn_then_place", 0))
    assert turn.method == "aligned" and turn.evidence == ("grasp",)
    press = _assign(libero_episode("place_press_place", 0))
    assert press.evidence == ("release", "grasp")
    # Two real grasps for two subtasks: exactly the spans the gripper events gave before kinds existed.
    ep = libero_episode("two_grasps", 0)
    two = _assign(ep)
    assert two.method == "gripper_events" and two.evidence == ("grasp",)
    assert two.spans == assign_frames(2, ep.length, action=ep.action).spans


def test_held_frames_stay_on_their_subtask_and_contacts_between_grasps():
    """The constraints: no boundary inside a held grasp; the press lies between the release and the next
    grasp; a push after the last release starts after it; a turn before the first grasp ends before it."""
    for case in CASES:
        for seed in range(4):
            ep = libero_episode(case, seed)
            a = _assign(ep)
            cycles = detect_gripper_events(ep.action[:, -1]).cycles(ep.length)
            width = ep.state[:, 6] - ep.state[:, 7]
            held = [c for c, h in zip(cycles, held_runs(cycles, width, 0.0), strict=True) if h]
            regrasps = case == "slip_regrasp"  # the slipped object is held twice
            grasps = sum(k == "grasp" for k in [subtask_kind(t) for t, _, _ in ep.subtasks])
            assert len(held) == grasps + regrasps
            starts = [s for s, _ in a.spans[1:]]
            assert not any(c < b < o for c, o in held for b in starts), (case, seed)
            if regrasps:  # both holds of the slipped object stay in its subtask
                assert held[1][1] <= starts[0] <= held[2][0], (seed, held, starts)
            if case in ("place_press_place", "closed_press"):
                assert held[0][1] <= starts[0] and starts[1] <= held[1][0]
            if case == "place_then_push":
                assert starts[0] >= held[0][1]
            if case == "turn_then_place":
                assert starts[0] <= held[0][0]


def test_a_missed_grasp_is_no_cycle():
    """The fingers closing fully on nothing (LIBERO's mirrored finger joints reach 0) are a miss: the
    episode has three closures but two grasps, and the miss stays with the grasp that retries it."""
    ep = libero_episode("missed_grasp", 1)
    assert mirrored_fingers(ep.state) == (6, 7)
    cycles = detect_gripper_events(ep.action[:, -1]).cycles(ep.length)
    width = ep.state[:, 6] - ep.state[:, 7]
    assert len(cycles) == 3 and held_runs(cycles, width, 0.0).count(False) == 1
    a = _assign(ep)
    assert a.method == "aligned" and all(_inside(a, ep))
    # Before: three cycles for two subtasks fell back to a proportional split.
    assert "closure(s) on nothing" not in (a.note or "")


def test_same_closure_everywhere_counts_every_cycle():
    """A single channel whose every closure reads the same level (a 1/0 gripper): no way to tell a miss."""
    x = np.ones(60)
    x[10:20] = 0.0
    x[35:45] = 0.0
    cycles = detect_gripper_events(x).cycles(60)
    assert held_runs(cycles, x, None) == [True, True]
    # A width that stops part way on one object and closes to 0 on the other: the second is a miss.
    x[10:20] = 0.5
    assert held_runs(cycles, x, None) == [True, False]


def test_alignment_costs_follow_the_kinds():
    g1, c, g2 = Event("grasp", 10, 20), Event("contact", 30, 40), Event("grasp", 50, 60)
    groups, _ = align_events(["grasp", "contact", "grasp"], [g1, c, g2])
    assert groups == [[g1], [c], [g2]]
    # A contact subtask with no contact found shares the travel after the release.
    groups, _ = align_events(["grasp", "contact"], [g1])
    assert groups == [[g1], []]
    placed = place_boundaries(groups, 50)
    assert placed.spans == ((0, 34), (35, 49)) and placed.evidence == ("release",)


def test_vlm_spans_are_used_but_kept_off_held_frames():
    ep = libero_episode("two_grasps", 3)
    cycles = detect_gripper_events(ep.action[:, -1]).cycles(ep.length)
    (c1, o1), (c2, _) = cycles
    inside = (c1 + o1) // 2  # a VLM boundary while the first object is still held
    a = _assign(ep, kinds=["grasp", "contact"], vlm_spans=[(0, inside - 1), (inside, ep.length - 1)])
    assert a.method == "vlm" and a.spans[1][0] in (c1, o1) and a.evidence[0] in ("grasp", "release")
    ok = _assign(ep, kinds=["grasp", "contact"], vlm_spans=[(0, o1 + 2), (o1 + 3, ep.length - 1)])
    assert ok.method == "vlm" and ok.spans[1][0] == o1 + 3 and ok.evidence == ("vlm",)
    part = _assign(ep, kinds=["grasp", "contact"], vlm_spans=[(0, 5), None])
    assert part.method == "aligned" and "VLM spans for 1 of 2 subtasks" in part.note


def test_the_step_records_kinds_and_boundary_evidence():
    ep = libero_episode("place_then_push", 2)
    rec = SubtaskStep().subtasks(
        EpisodeInput(0, ep.instruction, ep.state, ep.action, ep.length, state_names=STATE_NAMES)
    )
    assert [s.kind for s in rec.subtasks] == ["grasp", "contact"]
    assert [s.target for s in rec.subtasks] == ["black bowl", "top drawer"]
    assert rec.assignment == "aligned" and rec.boundaries == ["release"]
    lo, hi = ep.windows[0]
    assert lo <= rec.subtasks[1].start_frame <= hi
    assert rec.instruction == ep.instruction and rec.source_instruction is None


def test_any_input_gives_spans_that_tile_the_episode():
    """Random states (any width, LIBERO-like fingers or not), commands, kinds and VLM spans: always a
    tiling, one evidence entry per boundary."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        length = int(rng.integers(1, 120))
        n = int(rng.integers(1, min(length, 6) + 1))
        d = int(rng.choice([1, 4, 6, 8]))
        st = rng.normal(size=(length, d)).cumsum(0) if rng.random() < 0.7 else None
        if st is not None and d == 8:
            w = np.where(rng.random(length) < 0.5, 0.04, rng.uniform(0, 0.04, length))
            st[:, 6], st[:, 7] = w, -w
        act = np.sign(rng.normal(size=(length, 7))) if rng.random() < 0.5 else None
        kinds = [rng.choice(["grasp", "contact", None]) for _ in range(n)]
        vlm = (
            [(int(s), int(s) + 3) for s in sorted(rng.integers(0, length, n))] if rng.random() < 0.2 else None
        )
        a = assign_frames(n, length, state=st, action=act, state_full=st, kinds=kinds, vlm_spans=vlm)
        assert a.spans[0][0] == 0 and a.spans[-1][1] == length - 1 and len(a.spans) == n
        assert all(a.spans[i][1] + 1 == a.spans[i + 1][0] for i in range(n - 1))
        assert all(s <= e for s, e in a.spans) and len(a.evidence) == n - 1
