"""A subtask's kind from its text: grasp, contact, or None (either / unknown)."""

from __future__ import annotations

import pytest

from sam3d.annotate.subtasks.kinds import subtask_kind


@pytest.mark.parametrize(
    "text, target, kind",
    [
        ("pick up the black bowl and place it on the plate", None, "grasp"),
        ("put the moka pot on the stove", None, "grasp"),
        ("stack the red block on the blue block", None, "grasp"),
        ("move the cup to the sink", None, "grasp"),
        ("close the top drawer", None, "contact"),
        ("push the plate to the front of the stove", None, "contact"),
        ("turn on the stove", None, "contact"),
        ("then press the button", None, "contact"),
        ("wipe the table", None, "contact"),
        ("wipe the table with the towel", "towel", "grasp"),  # the tool is held
        ("push the block with the gripper open", None, "contact"),
        ("open the top drawer", None, None),  # pulled by its handle or pushed: either
        ("open it", "jar", "grasp"),  # a jar is held to open it
        ("pull out the tray", None, "grasp"),
        ("把碗放在盘子上", None, None),
        ("", None, None),
    ],
)
def test_kinds(text, target, kind):
    assert subtask_kind(text, target) == kind
