"""The scripted expert in LIBERO's real simulator, and the truth it writes beside its episodes.

Default tier: one short expert episode of libero_object task 0 (fixed initial state 0), rendered and
written by lerobot's writer, with its instance labels and the grasp read from the finger contacts; and
the boundary rules replayed on state traces the expert made in the simulator (`EXPERT_TRACES`, written by
`benchmarks/expert_boundaries.py --save`). Slow tier (minutes of simulator time on 2 cores): the expert's
success on LIBERO-Object's first initial states, the boundary accuracy measured live on LIBERO-10's
multi-stage tasks in every variant, and `sam3d eval annotate` with the oracle on a real expert episode.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sam3d.train.eval.libero_setup import prepare_libero

EXPERT_TRACES = Path(__file__).parents[2] / "annotate" / "subtasks" / "data" / "libero_expert_traces.npz"
SHORT = 45  # frames: approach, descent and the grasp (about frame 35), not the carry


@pytest.fixture(scope="module")
def short_episode(tmp_path_factory):
    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    from sam3d.train.eval.libero_expert_episodes import write_expert_dataset

    root = tmp_path_factory.mktemp("expert") / "episodes"
    reports = write_expert_dataset(
        root, "libero_object", (0,), 1, ("plain",), progress=False, max_steps=SHORT
    )
    return root, reports


def test_short_expert_episode_layout_and_truth(short_episode):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.schemas.sim_truth import read_labels, read_truth

    root, reports = short_episode
    ds = LeRobotDataset("x", root=root, video_backend="pyav")
    assert ds.meta.total_episodes == 1 and ds.meta.total_frames == SHORT == reports[0].frames
    assert set(ds.meta.features) >= {"observation.images.image", "observation.images.image2", "action"}
    truth, labels = read_truth(root, 0), read_labels(root, 0)
    assert (
        truth.objects == ["alphabet_soup_1", "basket_1"]
        and truth.phrases["alphabet_soup_1"] == "alphabet soup"
    )
    agent = labels["observation.images.image"]
    assert agent.shape == (SHORT, 256, 256) and labels["observation.images.image2"].shape == agent.shape
    soup, basket = agent[0] == 1, agent[0] == 2
    assert 50 < soup.sum() < 2000 and basket.sum() > 500
    # The datasets' orientation: the robot at the top, the table below it; in this scene the basket stands
    # left of the soup can (a flipped or mirrored mapping puts it elsewhere).
    ys, xs = np.nonzero(soup)
    by, bx = np.nonzero(basket)
    assert ys.mean() > 90 and bx.mean() < xs.mean()
    # The grasp, from both finger pads touching the can, starts after the descent and lasts to the cut.
    (stage,) = truth.stages
    assert stage.kind == "grasp" and 25 <= stage.start < SHORT - 2 and stage.grasps[0][0] == stage.start
    assert not truth.success  # cut before the place


def test_boundaries_on_the_experts_simulated_traces():
    """The subtask step on the expert's LIBERO-10 episodes (plain, regrasp, press with closed fingers):
    at least 0.9 of the boundaries inside the windows the simulator's contacts give."""
    from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
    from sam3d.schemas.sim_truth import SimTruth
    from sam3d.train.eval.annotate_score import boundary_hits
    from sam3d.train.eval.libero_rollouts import ACTION_NAMES, STATE_NAMES

    z = np.load(EXPERT_TRACES)
    meta = json.loads(str(z["meta"]))
    step = SubtaskStep()
    hits = counted = 0
    variants = set()
    for i, m in enumerate(meta):
        truth = SimTruth.model_validate(m["truth"])
        state, action = z[f"state_{i}"], z[f"action_{i}"]
        subs = step.subtasks(
            EpisodeInput(
                i,
                truth.instruction,
                state,
                action,
                len(state),
                state_names=tuple(STATE_NAMES),
                action_names=tuple(ACTION_NAMES),
            )
        )
        h, n = boundary_hits(truth, [s.start_frame for s in subs.subtasks[1:]])
        hits, counted = hits + h, counted + n
        variants.add(truth.variant)
    assert variants == {"plain", "regrasp", "press"} and counted >= 8
    assert hits / counted >= 0.9, (hits, counted)


@pytest.mark.slow  # about 10 simulator resets and 1200 blind steps: minutes on 2 cores
def test_expert_succeeds_on_libero_object():
    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    from sam3d.train.eval.libero_expert_episodes import success_rates

    rates = success_rates("libero_object", tuple(range(10)), 1, progress=False)
    assert rates["trials"] == 10 and rates["success_rate"] >= 0.6, rates


@pytest.mark.slow  # 9 multi-stage expert episodes (up to 900 blind steps each): many minutes on 2 cores
def test_boundary_accuracy_live_on_libero_10():
    import importlib.util

    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    path = Path(__file__).parents[3] / "benchmarks" / "expert_boundaries.py"
    spec = importlib.util.spec_from_file_location("expert_boundaries", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.run("10", [0, 1, 7], 1, ["plain", "regrasp", "press"])
    hit, n = sum(r["hit"] for r in rows), sum(r["counted"] for r in rows)
    assert {r["variant"] for r in rows} == {"plain", "regrasp", "press"} and hit / n >= 0.9, (hit, n)


@pytest.mark.slow  # renders a whole expert episode and annotates it: minutes on 2 cores
def test_eval_annotate_oracle_on_an_expert_episode(tmp_path):
    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    from sam3d.train.eval.annotate_eval import AnnotateEvalConfig, run

    res = run(
        AnnotateEvalConfig(suite="object", out=tmp_path, tasks=(0,), grounding="oracle", progress=False)
    )
    f = res["suites"]["libero_object"]
    assert f["target_hit_rate"] == 1.0 and f["mean_iou"] == 1.0
    assert f["token_precision"] == 1.0 and f["token_recall"] == 1.0 and f["expert_success_rate"] == 1.0
