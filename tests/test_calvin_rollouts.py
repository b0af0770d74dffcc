"""Episodes rendered by CALVIN's simulator (stage two's rollout tool), in CALVIN's own layout, read by stage one's
`sam3d ingest inspect`. (`make reproduce-calvin SMOKE=1` takes them on through annotate, verify, train and
the eval.)"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from typer.testing import CliRunner

pytestmark = pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("pybullet", "calvin_env", "calvin_agent")),
    reason="CALVIN is not installed in this venv (make install-calvin)",
)
WINDOWS, STEPS = 2, 5


@pytest.fixture(scope="module")
def calvin_rollouts(tmp_path_factory):
    from sam3d.train.eval.calvin_rollouts import write_rollouts

    return write_rollouts(tmp_path_factory.mktemp("calvin") / "rollouts", WINDOWS, STEPS, progress=False)


def test_rollouts_have_calvins_layout_and_instructions(calvin_rollouts):
    from sam3d.train.eval import calvin_setup as cs
    from sam3d.train.eval.calvin_rollouts import training_annotations

    split = calvin_rollouts
    assert split.name == "training"
    files = sorted(p.name for p in split.glob("episode_*.npz"))
    assert files == [f"episode_{i:07d}.npz" for i in range(WINDOWS * STEPS)]
    with np.load(split / files[0]) as f:
        assert set(f.files) == {
            "rgb_static",
            "rgb_gripper",
            "robot_obs",
            "scene_obs",
            "actions",
            "rel_actions",
        }
        assert f["rgb_static"].shape == (200, 200, 3) and f["rgb_static"].dtype == np.uint8
        assert f["rgb_gripper"].shape == (84, 84, 3) and f["rgb_static"].std() > 10  # a rendered scene
        assert f["robot_obs"].shape == (15,) and f["scene_obs"].shape == (24,) and f["actions"].shape == (7,)
        assert set(np.unique(f["rel_actions"][6])) <= {-1.0, 1.0}
        # The first frame of window 0 is official chain 0's initial scene.
        _, scene0 = cs.load_protocol().state_for(cs.official_sequences(1)[0][0])
        np.testing.assert_allclose(f["scene_obs"][:6], scene0[:6], atol=1e-3)
    ann = np.load(split / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    chains = cs.official_sequences(WINDOWS)
    assert ann["info"]["indx"] == [(k * STEPS, k * STEPS + STEPS - 1) for k in range(WINDOWS)]
    assert ann["language"]["task"] == [seq[0] for _, seq in chains]
    phrasings = training_annotations()
    assert all(
        a in phrasings[t] for a, t in zip(ann["language"]["ann"], ann["language"]["task"], strict=True)
    )
    assert np.load(split / "scene_info.npy", allow_pickle=True).item() == {
        "calvin_scene_D": [0, WINDOWS * STEPS - 1]
    }
    # The robot moved: the scripted actions reached the simulator.
    with np.load(split / files[STEPS - 1]) as last, np.load(split / files[0]) as first:
        assert np.abs(last["robot_obs"][:3] - first["robot_obs"][:3]).max() > 0.005


def test_stage_one_reads_the_rendered_episodes(calvin_rollouts):
    from sam3d.annotate.ingest.calvin import CalvinSource
    from sam3d.cli import app

    eps = list(CalvinSource(calvin_rollouts).episodes())
    assert len(eps) == WINDOWS and all(
        e.state.shape == (STEPS, 15) and e.action.shape == (STEPS, 7) for e in eps
    )
    frames = list(eps[0].read_frames("observation.images.rgb_static", range(STEPS)))
    assert len(frames) == STEPS and frames[0].shape == (200, 200, 3)
    r = CliRunner().invoke(app, ["ingest", "inspect", str(calvin_rollouts)])
    assert r.exit_code == 0, r.output
    assert "CalvinSource, 2 episodes, 10 frames" in r.output


@pytest.mark.slow  # stage one's tiny models over the rendered frames: about 2 minutes on 2 cores
def test_annotate_reads_the_rendered_episodes_and_the_store_verifies(calvin_rollouts, tmp_path):
    from sam3d.cli import app

    store = tmp_path / "store"
    r = CliRunner().invoke(app, ["annotate", str(calvin_rollouts), "--out", str(store), "--preset", "tiny"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["verify", str(store)])
    assert r.exit_code == 0 and "complete: 2/2 episodes done" in r.output and "0 problem(s)" in r.output, (
        r.output
    )
