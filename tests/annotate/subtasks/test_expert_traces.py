"""The frame assignment on state traces made by the scripted expert in LIBERO's simulator: real physics.

`data/libero_expert_traces.npz` holds, per episode, the 8-D state and 7-D action the expert recorded and
the simulator's truth (`sam3d.schemas.sim_truth.SimTruth`: each stage's window from the finger contacts).
It was written by `benchmarks/expert_boundaries.py --suite 10 --tasks 0,1,4,6,7 --states 2 --save ...`
(30 episodes) on LIBERO-10's multi-stage pick-and-place tasks in three variants: plain, regrasp (the first
object let go mid-carry and grasped again) and press (between the two pick-and-places, the hand closed on
nothing presses the basket's rim or the first plate).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
from sam3d.schemas.sim_truth import SimTruth

TRACES = Path(__file__).parent / "data" / "libero_expert_traces.npz"
# LIBERO's datasets' names (sam3d.train.eval.libero_rollouts writes them so).
STATE_NAMES = ("eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def _episodes():
    z = np.load(TRACES)
    for i, m in enumerate(json.loads(str(z["meta"]))):
        yield SimTruth.model_validate(m["truth"]), z[f"state_{i}"], z[f"action_{i}"]


def test_boundaries_on_the_experts_simulated_traces():
    """At least 0.9 of the boundaries inside the windows, from the last release (or last touch) of one
    stage to the first grasp (or touch) of the next; every variant among them."""
    step = SubtaskStep()
    inside, counted, variants = 0, 0, set()
    for truth, state, action in _episodes():
        subs = step.subtasks(
            EpisodeInput(
                truth.episode_index,
                truth.instruction,
                state,
                action,
                len(state),
                state_names=STATE_NAMES,
                action_names=ACTION_NAMES,
            )
        )
        assert len(subs.subtasks) == len(truth.stages), truth.instruction
        for (lo, hi), sub, a, b in zip(
            truth.boundary_windows(), subs.subtasks[1:], truth.stages[:-1], truth.stages[1:], strict=True
        ):
            if a.end < 0 or b.end < 0:
                continue  # a stage the expert did not manage: no window
            counted += 1
            inside += lo <= sub.start_frame <= hi
        variants.add(truth.variant)
    assert variants == {"plain", "regrasp", "press"} and counted >= 30
    assert inside / counted >= 0.9, (inside, counted)


def test_the_press_is_its_own_subtask_and_the_regrasp_stays_in_its_objects():
    """The press (fingers closed on nothing) gets the frames of its touches, not the next object's
    subtask; both holds of a regrasped object stay in its subtask."""
    step = SubtaskStep()
    seen = set()
    for truth, state, action in _episodes():
        if truth.variant == "plain" or any(s.end < 0 for s in truth.stages):
            continue
        subs = step.subtasks(
            EpisodeInput(0, truth.instruction, state, action, len(state), state_names=STATE_NAMES)
        ).subtasks
        for stage, sub in zip(truth.stages, subs, strict=True):
            assert sub.start_frame <= stage.start and stage.end <= sub.end_frame + 1, (truth.variant, stage)
        seen.add(truth.variant)
    assert seen == {"regrasp", "press"}
