"""CALVIN: the install message, pyhash's stand-in, the policy's keys, and the harness in CALVIN's real env D
(the official chains in order, resumable, the same per-chain results on 1 and 2 workers, a do-nothing policy
at 0). The oracle's tasks one by one: test_calvin_oracle.py. The CALVIN-layout rollouts through stage one: tests/test_calvin_rollouts.py."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sam3d.train.eval import calvin
from sam3d.train.eval.results import calvin_summary, calvin_table

CALVIN_INSTALLED = all(importlib.util.find_spec(m) for m in ("pybullet", "calvin_env", "calvin_agent"))
needs_calvin = pytest.mark.skipif(
    not CALVIN_INSTALLED, reason="CALVIN is not installed here (make install-calvin)"
)

# The first two chains of calvin_agent's get_sequences(1000), as it computed them here (Python 3.12).
CHAIN_0 = (
    {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left"}
    | {"blue_block": "table", "pink_block": "slider_right", "grasped": 0},
    (
        "rotate_blue_block_right",
        "move_slider_right",
        "lift_red_block_slider",
        "place_in_slider",
        "turn_off_lightbulb",
    ),
)
CHAIN_1_TASKS = (
    "turn_off_led",
    "push_into_drawer",
    "lift_blue_block_drawer",
    "place_in_slider",
    "close_drawer",
)


@pytest.mark.skipif(CALVIN_INSTALLED, reason="CALVIN is installed here: the error path cannot be reached")
def test_eval_calvin_without_calvin_says_how_to_install_and_exits_4(tmp_path):
    from sam3d.cli import app

    r = CliRunner().invoke(app, ["eval", "calvin", "--policy", str(tmp_path), "--out", str(tmp_path / "out")])
    assert r.exit_code == 4
    assert "not installed" in r.output and "make install-calvin" in r.output and "mees/calvin" in r.output
    with pytest.raises(calvin.CalvinUnavailable):
        calvin.require_calvin()


def test_pyhash_stand_in_hashes_as_pyhash_does():
    """Reference values from pyhash 0.9.3's fnv1_32() (built on Python 3.8, where it installs): a str hashes
    as UTF-16-LE code units from seed 0; the last is chain 0's initial condition, which seeds its block
    shuffle in get_env_state_for_initial_condition."""
    from sam3d.train.eval.calvin_setup import fnv1_32

    h = fnv1_32()
    assert h("") == 0 and h("a") == 1627429043 and h(b"a") == 97
    assert h(str(CHAIN_0[0].values())) == 2138410836
    assert h(b"dict_values([1, 1, 'left', 'open', 'slider_left', 'table', 'slider_right', 0])") == 47886304


def test_policy_inputs_must_match_calvin_and_the_error_names_the_keys():
    from lerobot.configs import FeatureType, PolicyFeature

    from sam3d.train.eval.policy import CheckpointError

    cams = ("rgb_static", "rgb_gripper")
    img = PolicyFeature(FeatureType.VISUAL, (3, 200, 200))
    good = {
        "observation.images.rgb_static": img,
        "observation.state": PolicyFeature(FeatureType.STATE, (15,)),
    }
    assert calvin.check_features(good, cams) == (["observation.images.rgb_static"], 15)
    libero = {"observation.images.image": img, "observation.state": PolicyFeature(FeatureType.STATE, (15,))}
    with pytest.raises(CheckpointError, match=r"observation\.images\.image.*observation\.images\.rgb_static"):
        calvin.check_features(libero, cams)
    with pytest.raises(CheckpointError, match=r"observation\.state is 8-D"):
        calvin.check_features(good | {"observation.state": PolicyFeature(FeatureType.STATE, (8,))}, cams)
    with pytest.raises(CheckpointError, match=r"observation\.environment_state"):
        calvin.check_features(good | {"observation.environment_state": img}, cams)


def test_calvin_metrics_first_500_and_all():
    lengths = [5] * 250 + [0] * 250 + [3] * 500
    s = calvin_summary(lengths, 500)
    assert s["first_500"]["success_rate_at"] == [0.5] * 5 and s["first_500"]["average_length"] == 2.5
    assert s["all"]["success_rate_at"] == [0.75, 0.75, 0.75, 0.25, 0.25]
    assert s["all"]["average_length"] == pytest.approx(2.75)
    table = calvin_table(s, label="ours")
    assert "| SAM3D-VLA (paper) | 500 | 96.2 | 89.1 | 80.5 | 73.6 | 71.6 | 4.11 |" in table
    assert "| **ours**, first 500 | 500 | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 | 2.50 |" in table
    assert "| **ours**, all | 1000 | 75.0 | 75.0 | 75.0 | 25.0 | 25.0 | 2.75 |" in table


class RandomPolicy:
    """Random 7-D relative actions from each chain's own generator (the harness's per-chain noise)."""

    def __init__(self, scale: float = 1.0):
        self.scale, self.queries = scale, 0

    def act_chunks(self, observations, instructions, rngs):
        self.queries += 1
        for o in observations:
            assert (
                o["rgb_obs"]["rgb_static"].shape == (200, 200, 3)
                and o["rgb_obs"]["rgb_static"].dtype == np.uint8
            )
            assert o["rgb_obs"]["rgb_gripper"].shape == (84, 84, 3) and o["robot_obs"].shape == (15,)
        out = []
        for r in rngs:
            a = r.uniform(-1, 1, (5, 7)) * self.scale
            a[:, 6] = 1.0 if self.scale == 0 else np.sign(a[:, 6])
            out.append(a)
        return out


def _run(tmp_path, name, policy, **kw):
    cfg = calvin.CalvinEvalConfig(policy=tmp_path / "unused", out=tmp_path / name, progress=False, **kw)
    return calvin.run(cfg, policy=policy), cfg.out


@needs_calvin
def test_the_official_chains_in_order_resumable_and_the_same_on_two_workers(tmp_path):
    from sam3d.train.eval import calvin_setup as cs

    official = cs.official_sequences(3)
    assert official[0] == CHAIN_0 and official[1][1] == CHAIN_1_TASKS
    results, out = _run(tmp_path, "w1", RandomPolicy(), chains=3, ep_len=6, workers=1)
    lines = [json.loads(x) for x in (out / "chains.jsonl").read_text().splitlines()]
    assert [x["chain"] for x in lines] == [0, 1, 2]
    assert [tuple(x["sequence"]) for x in lines] == [seq for _, seq in official]
    assert all(x["completed"] == 0 and x["steps"] == [6] for x in lines)  # 6 random steps solve nothing
    settings = json.loads((out / "settings.json").read_text())
    assert "config_data_collection cameras=static_and_gripper scene=calvin_scene_D_eval" in settings["env"]
    assert results["all"]["chains"] == 3 and results["all"]["average_length"] == 0.0
    assert "SAM3D-VLA (paper)" in (out / "table.md").read_text()
    # Two simulator processes: the same records, final states included (the policy noise is per chain).
    _, out2 = _run(tmp_path, "w2", RandomPolicy(), chains=3, ep_len=6, workers=2)
    assert (out2 / "chains.jsonl").read_text() == (out / "chains.jsonl").read_text()
    # A rerun resumes: nothing left to play, no query, the same journal.
    again = RandomPolicy()
    _run(tmp_path, "w1", again, chains=3, ep_len=6, workers=1)
    assert again.queries == 0 and (out / "chains.jsonl").read_text().count("\n") == 3
    with pytest.raises(ValueError, match="other settings"):
        _run(tmp_path, "w1", again, chains=3, ep_len=7)


@needs_calvin
def test_a_policy_that_does_nothing_scores_0(tmp_path):
    results, out = _run(tmp_path, "still", RandomPolicy(scale=0.0), chains=1, ep_len=30)
    assert results["all"]["success_rate_at"] == [0.0] * 5 and results["all"]["average_length"] == 0.0
    assert [json.loads(x)["steps"] for x in (out / "chains.jsonl").read_text().splitlines()] == [[30]]


@needs_calvin
@pytest.mark.slow  # get_sequences(1000) runs CALVIN's sampler afresh: 2 to 7 minutes on 2 cores
def test_the_kept_chains_are_get_sequences_own():
    from sam3d.train.eval import calvin_setup as cs

    cs.evaluation_utils()
    from calvin_agent.evaluation.multistep_sequences import get_sequences

    fresh = [(dict(s), tuple(q)) for s, q in get_sequences(1000)]
    assert cs.official_sequences() == fresh


@needs_calvin
def test_env_d_from_calvin_envs_configs_and_from_a_datasets_merged_config(tmp_path):
    """By default env D is composed from calvin_env's configs; `--dataset` uses the dataset's
    validation/.hydra/merged_config.yaml instead (here: one written from the composed config, as CALVIN's
    renderer saves it), and both make the same env: the same observation from the same initial scene."""
    from omegaconf import OmegaConf

    from sam3d.train.eval import calvin_setup as cs

    cfg, origin = cs.env_config()
    assert "scene=calvin_scene_D_eval" in origin and cfg.scene.objects.fixed_objects.table.file.startswith(
        "calvin_table_D"
    )
    assert (cfg.cameras.static.width, cfg.cameras.gripper.width) == (200, 84)
    merged = tmp_path / "task_D" / "validation" / ".hydra" / "merged_config.yaml"
    merged.parent.mkdir(parents=True)
    OmegaConf.save(OmegaConf.to_container(cfg, resolve=True), merged)
    assert cs.env_config(tmp_path / "task_D")[1] == str(merged)
    robot_obs, scene_obs = cs.load_protocol().state_for(CHAIN_0[0])
    seen = []
    for dataset in (None, tmp_path / "task_D"):
        env = cs.make_env(dataset)
        try:
            obs = env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
            seen.append((obs["robot_obs"], obs["scene_obs"], obs["rgb_obs"]["rgb_static"]))
        finally:
            env.close()
    assert seen[0][2].shape == (200, 200, 3) and seen[0][2].std() > 10
    for a, b in zip(seen[0], seen[1], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(FileNotFoundError, match="merged_config.yaml"):
        cs.env_config(tmp_path)
