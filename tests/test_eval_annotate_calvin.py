"""`sam3d eval annotate --suite calvin`: env D's rollouts with the simulator's truth beside them (PyBullet's
segmentation buffer for the masks, the task oracle for the windows), annotated by stage one's CALVIN reader
with the oracle grounding, which must then score 1.0. Both stages meet here, so the file sits at the top of
tests/."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("pybullet", "calvin_env", "calvin_agent")),
    reason="CALVIN is not installed in this venv (make install-calvin)",
)
STEPS = 4


def test_calvin_truth_and_oracle_scores_one(tmp_path):
    from typer.testing import CliRunner

    from sam3d.cli import app
    from sam3d.schemas.sim_truth import read_labels, read_truth
    from sam3d.train.eval.calvin_truth import CAMERAS, task_object

    out = tmp_path / "eval"
    args = ["--suite", "calvin", "--episodes", "1", "--steps", str(STEPS), "--grounding", "oracle"]
    r = CliRunner().invoke(app, ["eval", "annotate", *args, "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    split = out / "episodes" / "training"
    truth = read_truth(split, 0)
    ann = np.load(split / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert (
        truth.source == "calvin" and truth.length == STEPS and truth.instruction == ann["language"]["ann"][0]
    )
    assert truth.objects[0] == truth.stages[0].object == task_object(ann["language"]["task"][0])
    labels = read_labels(split, 0)
    assert set(labels) == set(CAMERAS)
    assert labels["observation.images.rgb_static"].shape == (STEPS, 200, 200)
    assert labels["observation.images.rgb_gripper"].shape == (STEPS, 84, 84)
    assert (labels["observation.images.rgb_static"] == 1).any(axis=(1, 2)).all()  # the target, every frame
    f = res["suites"]["calvin"]
    assert f["visible_camera_frames"] >= STEPS
    for key in ("target_hit_rate", "mean_iou", "token_precision", "token_recall"):
        assert f[key] == pytest.approx(1.0), key
    assert f["wrong_object_rate"] == 0 and f["missed_rate"] == 0 and f["boundary_accuracy"] is None
    assert f["episodes"] == 1 and f["expert_success_rate"] in (0.0, 1.0)
    assert "| calvin | all | 1 |" in (out / "table.md").read_text()
