"""The scorer of `sam3d eval annotate` and the oracle grounding, on a real LeRobot dataset (lerobot's writer)
with a hand-made simulator truth: square objects aligned to the student's cells. Both stages meet here
(stage one annotates, stage two's eval scores), so the file sits at the top of tests/. Slow tier: the
boundary accuracy of the subtask step measured live on the expert's LIBERO-10 episodes.

The oracle fed the truth itself scores 1.0; fed the truth shifted right by k pixels it scores what the
geometry says, computed here by hand: two a x a squares offset by k overlap in (a - k) x a, so IoU is
(a - k) / (a + k); a 128 px frame letterboxes to 224 px exactly (8 source px per 14 px token cell), so a
32 px square at x = 16 covers token columns 2..5 and the shifted one the columns whose 8 px cell it covers
at least half of (tau 0.5).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sam3d.schemas.sim_truth import SimTruth, Stage, read_labels, read_truth, write_truth

CAM = "observation.images.image"
SIZE, SIDE = 128, 32
SQUARES = {1: (16, 16), 2: (72, 64)}  # label -> (x0, y0): both on the 8 px cell grid
N_EPISODES = 1


def _truth_dataset(lerobot_dataset_factory, episodes_factory):
    eps = episodes_factory(n_episodes=N_EPISODES, n_frames=24, seed=2, cameras={CAM: (SIZE, SIZE)}, task=2)
    root = lerobot_dataset_factory(eps)
    for e, ep in enumerate(eps):
        labels = np.zeros((ep.length, SIZE, SIZE), np.uint8)
        for k, (x0, y0) in SQUARES.items():
            labels[:, y0 : y0 + SIDE, x0 : x0 + SIDE] = k
        objects = [t for t, _ in ep.targets]
        stages = [
            Stage(kind="grasp", object=o, start=c, end=r, grasps=[(c, r)])
            for o, c, r in zip(objects, ep.gripper_close_frames, ep.gripper_open_frames, strict=True)
        ]
        truth = SimTruth(
            episode_index=e,
            source="synthetic",
            suite="synthetic",
            task_id=0,
            init_state=e,
            instruction=ep.instruction,
            length=ep.length,
            cameras=[CAM],
            objects=objects,
            phrases={o: o for o in objects},
            stages=stages,
            success=True,
        )
        write_truth(root, truth, {CAM: labels})
    return root, eps


def _shifted_copy(root, tmp_path, k):
    """The dataset with its truth shifted right by k pixels (what the oracle will feed as masks)."""
    copy = tmp_path / f"shift{k}"
    shutil.copytree(root, copy)
    for e in range(N_EPISODES):
        lab = read_labels(root, e)[CAM]
        moved = np.zeros_like(lab)
        moved[:, :, k:] = lab[:, :, : SIZE - k]
        write_truth(copy, read_truth(root, e), {CAM: moved})
    return copy


def _oracle_store(dataset, out):
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    summary = run(
        AnnotateConfig(dataset=str(dataset), out=out, preset="tiny", grounding="oracle", progress=False),
        echo=lambda *a: None,
    )
    assert summary["verify"] == 0
    return out


@pytest.fixture(scope="module")
def truth_dataset(lerobot_dataset_factory, episodes_factory):
    return _truth_dataset(lerobot_dataset_factory, episodes_factory)


def test_oracle_scores_one(truth_dataset, tmp_path):
    from sam3d.train.eval.annotate_score import score_store

    root, eps = truth_dataset
    f = score_store(_oracle_store(root, tmp_path / "store"), root)["synthetic"]["all"]
    for key in ("target_hit_rate", "mean_iou", "token_precision", "token_recall", "boundary_accuracy"):
        assert f[key] == pytest.approx(1.0), key
    assert f["wrong_object_rate"] == 0 and f["missed_rate"] == 0
    assert f["camera_frames"] == sum(ep.length for ep in eps) == f["visible_camera_frames"]
    assert f["crop_coverage"] == pytest.approx(1.0)


@pytest.mark.parametrize(("k", "tokens"), [(6, 3 / 4), (14, 2 / 4)])
def test_shifted_masks_score_what_geometry_says(truth_dataset, tmp_path, k, tokens):
    from sam3d.train.eval.annotate_score import score_store

    root, _ = truth_dataset
    store = _oracle_store(_shifted_copy(root, tmp_path, k), tmp_path / "store")
    f = score_store(store, root)["synthetic"]["all"]
    iou = (SIDE - k) / (SIDE + k)  # 0.684 for k = 6, 0.391 for k = 14
    assert f["mean_iou"] == pytest.approx(iou, abs=1e-9)
    assert f["target_hit_rate"] == (1.0 if iou >= 0.5 else 0.0)
    assert f["token_precision"] == pytest.approx(tokens) and f["token_recall"] == pytest.approx(tokens)
    assert f["wrong_object_rate"] == 0 and f["missed_rate"] == 0
    # The crop (SAM 3D's 1.2x box, side 2 * (int(1.2 * 31) // 2) = 36 around the shifted square's centre)
    # keeps the true square's columns from x0 + k + 15.5 - 18 on: 32 - (k - 2) of 32 (rows all inside).
    assert f["crop_coverage"] == pytest.approx((SIDE - (k - 2)) / SIDE, abs=1 / SIDE)


def test_scores_land_on_other_object_and_missing(truth_dataset, tmp_path):
    """The truth's labels swapped: every mask lies on the other named object (wrong object, IoU 0)."""
    from sam3d.train.eval.annotate_score import score_store

    root, _ = truth_dataset
    swapped = tmp_path / "swapped"
    shutil.copytree(root, swapped)
    for e in range(N_EPISODES):
        lab = read_labels(root, e)[CAM]
        write_truth(swapped, read_truth(root, e), {CAM: np.choose(lab, [0, 2, 1]).astype(np.uint8)})
    f = score_store(_oracle_store(swapped, tmp_path / "store"), root)["synthetic"]["all"]
    assert f["wrong_object_rate"] == 1.0 and f["target_hit_rate"] == 0.0 and f["mean_iou"] == 0.0
    assert f["token_precision"] == 0.0


def test_eval_annotate_table_and_results(truth_dataset, tmp_path):
    """`run` on a folder of episodes: results.json in the documented shape, and table.md."""
    from sam3d.train.eval.annotate_eval import AnnotateEvalConfig, run

    root, _ = truth_dataset
    out = tmp_path / "eval"
    res = run(AnnotateEvalConfig(suite="object", out=out, dataset=root, grounding="oracle", progress=False))
    keys = {
        "target_hit_rate",
        "mean_iou",
        "wrong_object_rate",
        "missed_rate",
        "token_precision",
        "token_recall",
        "boundary_accuracy",
        "crop_coverage",
        "expert_success_rate",
        "episodes",
        "camera_frames",
    }
    on_disk = json.loads((out / "results.json").read_text())
    assert keys <= set(on_disk["suites"]["synthetic"]) and on_disk == json.loads(json.dumps(res))
    text = (out / "table.md").read_text()
    assert "| synthetic | all | 1 |" in text and "oracle" in text


def test_cli_exit_codes(tmp_path, monkeypatch):
    """Bad options and a folder without truth exit 2; CALVIN not installed exits 4 and says how."""
    from typer.testing import CliRunner

    from sam3d.cli import app
    from sam3d.train.eval import calvin_setup

    def run(*args):
        return CliRunner().invoke(app, ["eval", "annotate", *args, "--out", str(tmp_path / "o")])

    assert run("--suite", "kitchen").exit_code == 2
    assert run("--suite", "object", "--variants", "wobble").exit_code == 2
    r = run("--suite", "object", "--dataset", str(tmp_path))
    assert r.exit_code == 2 and "no sim_truth/" in r.output

    def missing():
        raise calvin_setup.CalvinUnavailable("calvin_env not installed; make install-calvin")

    monkeypatch.setattr(calvin_setup, "require_calvin", missing)
    r = run("--suite", "calvin")
    assert r.exit_code == 4 and "calvin_env not installed" in r.output


@pytest.mark.slow  # 9 multi-stage expert episodes (up to 900 blind steps each): many minutes on 2 cores
def test_boundary_accuracy_live_on_libero_10():
    import importlib.util

    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    path = Path(__file__).parents[1] / "benchmarks" / "expert_boundaries.py"
    spec = importlib.util.spec_from_file_location("expert_boundaries", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.run("10", [0, 1, 7], 1, ["plain", "regrasp", "press"])
    hit, n = sum(r["hit"] for r in rows), sum(r["counted"] for r in rows)
    assert {r["variant"] for r in rows} == {"plain", "regrasp", "press"} and hit / n >= 0.9, (hit, n)
