"""The scripted expert in LIBERO's real simulator, and the truth it writes beside its episodes.

Default tier: one short expert episode of libero_object task 0 (fixed initial state 0), rendered and
written by lerobot's writer, with its instance labels and the grasp read from the finger contacts. Slow
tier (minutes of simulator time on 2 cores): the expert's success on LIBERO-Object's first initial
states, and `sam3d eval annotate` with the oracle on a real expert episode. Stage one on the expert's
episodes (the boundaries) is tested in `tests/test_eval_annotate.py` and
`tests/annotate/subtasks/test_expert_traces.py`, since tests/train never reaches annotate/.
"""

from __future__ import annotations

import numpy as np
import pytest

from sam3d.train.eval.libero_setup import prepare_libero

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


@pytest.mark.slow  # about 10 simulator resets and 1200 blind steps: minutes on 2 cores
def test_expert_succeeds_on_libero_object():
    prepare_libero()  # LIBERO is part of `make install`: its absence fails here, saying how to install it
    from sam3d.train.eval.libero_expert_episodes import success_rates

    rates = success_rates("libero_object", tuple(range(10)), 1, progress=False)
    assert rates["trials"] == 10 and rates["success_rate"] >= 0.6, rates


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
