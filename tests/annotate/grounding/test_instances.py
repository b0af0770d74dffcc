"""The instance rule for phrases that match several objects ("put both moka pots on the stove")."""

from __future__ import annotations

import numpy as np

from sam3d.annotate.grounding.instances import (
    Detection,
    best_match,
    box_iou,
    mask_box,
    normalize_phrase,
    rank_instances,
)

POT_A = Detection(box=(10.0, 10.0, 30.0, 40.0), score=0.9, label="moka pot")
POT_B = Detection(box=(60.0, 12.0, 80.0, 42.0), score=0.7, label="moka pot")
STOVE = (55.0, 5.0, 90.0, 50.0)


def test_first_subtask_takes_the_highest_scoring_instance():
    assert rank_instances([POT_B, POT_A])[0] == POT_A


def test_second_subtask_skips_the_instance_the_first_one_placed():
    # Subtask 1 carried pot A onto the stove: its last box there. At subtask 2's keyframe the detector
    # sees pot A on the stove (now the best score) and pot B where it always was.
    placed_a = Detection(box=(62.0, 8.0, 82.0, 38.0), score=0.95, label="moka pot")
    pot_b_now = Detection(box=(10.0, 10.0, 30.0, 40.0), score=0.6, label="moka pot")
    last_box_of_subtask_1 = (61.0, 9.0, 81.0, 39.0)
    ranked = rank_instances([placed_a, pot_b_now], placed=[last_box_of_subtask_1])
    assert ranked == [pot_b_now]


def test_unknown_placement_skips_by_rank_and_nothing_left_means_no_target():
    # Subtask 1 left no box on this camera (its object was not found at its end): the k-th subtask still
    # takes the k-th instance.
    assert rank_instances([POT_A, POT_B], placed=[None]) == [POT_B]
    assert rank_instances([POT_A, POT_B], placed=[None, None]) == []
    # Only the placed instance is visible: never reuse it.
    assert rank_instances([POT_A], placed=[POT_A.box]) == []


def test_phrases_compare_normalised():
    assert normalize_phrase("The Moka pot.") == normalize_phrase("moka pot") == "moka pot"
    assert normalize_phrase("a yellow-and-white mug") == "yellow-and-white mug"
    assert normalize_phrase("the bowl") != normalize_phrase("the plate")


def test_geometry_helpers():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (10, 0, 20, 10)) == 0.0
    assert abs(box_iou((0, 0, 10, 10), (5, 0, 15, 10)) - 1 / 3) < 1e-12
    m = np.zeros((20, 30), bool)
    m[3:7, 10:12] = True
    assert mask_box(m) == (10.0, 3.0, 12.0, 7.0)
    assert mask_box(np.zeros((4, 4), bool)) is None
    hit, iou = best_match([POT_A, POT_B], STOVE)
    assert hit == POT_B and iou > 0.3
