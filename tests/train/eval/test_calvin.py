"""CALVIN: the clear error without calvin_env, the chain logic of the official protocol, the metrics."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from typer.testing import CliRunner

from sam3d.train.eval import calvin
from sam3d.train.eval.results import calvin_summary, calvin_table

CALVIN_INSTALLED = all(importlib.util.find_spec(m) for m in ("calvin_env", "calvin_agent"))


@pytest.mark.skipif(CALVIN_INSTALLED, reason="calvin_env is installed here: the error path cannot be reached")
def test_eval_calvin_without_calvin_env_says_how_to_install_and_exits_4(tmp_path):
    from sam3d.cli import app

    r = CliRunner().invoke(
        app,
        [
            "eval",
            "calvin",
            "--policy",
            str(tmp_path),
            "--dataset",
            str(tmp_path),
            "--out",
            str(tmp_path / "out"),
        ],
    )
    assert r.exit_code == 4
    assert "calvin_env and calvin_agent not installed" in r.output and "mees/calvin" in r.output
    assert "install.sh" in r.output and not (tmp_path / "out").exists()
    with pytest.raises(calvin.CalvinUnavailable):
        calvin.require_calvin()


# CALVIN's simulator cannot be installed here (not on PyPI; its pinned stack targets Python 3.8), so the
# chain logic is checked against a stand-in with CALVIN's interface: an env whose oracle reports a subtask
# done after a set number of steps, and a policy that counts its resets.
class _Env:
    def __init__(self, steps_needed: dict[str, int]):
        self.steps_needed, self.t, self.resets, self.stepped = steps_needed, 0, [], []

    def reset(self, robot_obs=None, scene_obs=None):
        self.resets.append((robot_obs, scene_obs))

    def get_obs(self):
        return {"t": self.t}

    def get_info(self):
        return {"t": self.t}

    def step(self, action):
        self.t += 1
        self.stepped.append(action)
        return {"t": self.t}, 0.0, False, {"t": self.t}


class _Oracle:
    def __init__(self, env):
        self.env = env

    def get_task_info_for_set(self, start_info, info, subtasks):
        (task,) = subtasks
        return {task} if info["t"] - start_info["t"] >= self.env.steps_needed[task] else set()


class _Policy:
    def __init__(self):
        self.resets, self.instructions = 0, []

    def reset(self):
        self.resets += 1

    def act(self, obs, instruction):
        self.instructions.append(instruction)
        return np.zeros(7)


def test_chain_counts_subtasks_in_a_row_and_stops_at_the_first_failure():
    seq = ["open_drawer", "lift_red_block", "push_pink_block_left", "turn_on_led", "close_drawer"]
    env = _Env(
        {
            "open_drawer": 3,
            "lift_red_block": 360,
            "push_pink_block_left": 361,
            "turn_on_led": 1,
            "close_drawer": 1,
        }
    )
    pol = _Policy()
    ann = {t: [f"please {t.replace('_', ' ')}"] for t in seq}
    n = calvin.evaluate_chain(
        env, pol, _Oracle(env), {"led": 0}, seq, ann, lambda s: ("robot", s), ep_len=360
    )
    # open_drawer (3 steps) and lift_red_block (exactly 360) succeed; the third needs 361 > 360 and fails.
    assert n == 2
    assert env.resets == [("robot", {"led": 0})] and pol.resets == 3
    assert len(env.stepped) == 3 + 360 + 360
    assert (
        pol.instructions[0] == "please open drawer" and pol.instructions[-1] == "please push pink block left"
    )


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
