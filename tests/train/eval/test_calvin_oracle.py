"""The harness counts what CALVIN counts: every task of CALVIN's oracle (`new_playtable_tasks.yaml`), solved in
the real env D through the harness's own chain loop (`play_chain`), is counted as exactly that subtask.

Each chain starts from the initial state of an official chain (`get_sequences(1000)`) whose initial condition
the tasks need. When the harness starts a subtask, the test puts the env into a state where that task's end
condition holds, through the env's own `reset` with a `robot_obs` / `scene_obs` edited as the task requires
(a block turned, pushed, held between the fingers, dropped into the drawer; a door or a light switched), and
then does nothing (zero motion) while the harness steps and asks the oracle. The chain ends with one more
subtask that nobody does: the chain's count must be exactly the edited subtasks. At every success the oracle
over all 34 tasks must see that subtask alone.
"""

from __future__ import annotations

import importlib.util
from dataclasses import replace

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("pybullet", "calvin_env", "calvin_agent")),
    reason="CALVIN is not installed in this venv (make install-calvin)",
)

EP_LEN = 8  # steps the harness allows each subtask here (the edited state settles within 1-3)
BLOCK = {"red": 6, "blue": 12, "pink": 18}  # scene_obs offsets: position (3) and euler angles (3)
GRIP_WIDTH = {"red": 0.05, "blue": 0.04, "pink": 0.045}  # fingers just closed on the block
SLIDER = {
    "slider_left": np.array([-0.2409, 0.0924, 0.4610]),
    "slider_right": np.array([0.0703, 0.0924, 0.4610]),
}
DRAWER_DROP = np.array([0.18, -0.30, 0.40])  # above the open drawer's floor
FREE_TABLE = np.array([0.14, -0.03, 0.461])  # clear of both table spots of the initial states
OPEN, CLOSE = 1.0, -1.0


class SpyOracle:
    """CALVIN's oracle, recording each (subtask, start info, info) it judges solved."""

    def __init__(self, oracle):
        self.oracle, self.solved = oracle, []

    def get_task_info_for_set(self, start_info, info, subtasks):
        found = self.oracle.get_task_info_for_set(start_info, info, subtasks)
        if found:
            self.solved.append((next(iter(subtasks)), start_info, info))
        return found


def _grasp(color):
    def edit(env, r0, robot, scene):
        i = BLOCK[color]
        scene[i : i + 3], scene[i + 3 : i + 6] = r0[:3], (0.0, 0.0, r0[5])  # in the hand, the gripper's yaw
        robot = r0.copy()
        robot[6] = GRIP_WIDTH[color]
        return robot, scene, CLOSE

    return edit


def _release(color, where):
    """Put the held block at `where` (a position, or a function of the scene) and the hand back, open."""

    def edit(env, r0, robot, scene):
        i = BLOCK[color]
        scene[i : i + 3] = where(scene) if callable(where) else where
        scene[i + 3 : i + 6] = (0.0, 0.0, r0[5])
        return r0.copy(), scene, OPEN

    return edit


def _scene(fn):
    def edit(env, r0, robot, scene):
        fn(scene)
        return robot, scene, None

    return edit


def _rotate(color, degrees):
    return _scene(lambda s: s.__setitem__(BLOCK[color] + 5, s[BLOCK[color] + 5] + np.radians(degrees)))


def _push(color, dx):
    return _scene(lambda s: s.__setitem__(BLOCK[color], s[BLOCK[color]] + dx))


def _set(index, value):
    return _scene(lambda s: s.__setitem__(index, value))


def _both(*pairs):
    def fn(s):
        for i, v in pairs:
            s[i] = v

    return _scene(fn)


def _on_top_of(other):
    def where(scene):
        j = BLOCK[other]
        return scene[j : j + 3] + (0.0, 0.0, 0.041)

    return where


def chains():
    """(initial condition filter, [(task, edit), ...]) covering every task of the oracle."""
    out = []
    for c in ("red", "blue", "pink"):
        out.append(
            (
                {f"{c}_block": "table", "drawer": "open"},
                [
                    (f"rotate_{c}_block_right", _rotate(c, -70)),
                    (f"rotate_{c}_block_left", _rotate(c, 70)),
                    (f"push_{c}_block_right", _push(c, 0.105)),
                    (f"push_{c}_block_left", _push(c, -0.105)),
                    (f"lift_{c}_block_table", _grasp(c)),
                    ("place_in_drawer", _release(c, DRAWER_DROP)),
                    (f"lift_{c}_block_drawer", _grasp(c)),
                ],
            )
        )
    out.append(
        (
            {"slider": "right", "drawer": "closed", "led": 0, "lightbulb": 0},
            [
                ("move_slider_left", _set(0, 0.28)),
                ("open_drawer", _set(1, 0.22)),
                ("turn_on_led", _set(5, 1.0)),
                ("turn_on_lightbulb", _both((3, 0.088), (4, 1.0))),
                ("move_slider_right", _set(0, 0.0)),
                ("close_drawer", _set(1, 0.0)),
                ("turn_off_led", _set(5, 0.0)),
                ("turn_off_lightbulb", _both((3, 0.0), (4, 0.0))),
            ],
        )
    )
    # push_into_drawer: a table block into the open drawer while the other two are in the sliders.
    out.append(
        (
            {
                "red_block": "table",
                "blue_block": "slider_left",
                "pink_block": "slider_right",
                "drawer": "open",
            },
            [
                ("push_into_drawer", _release("red", DRAWER_DROP)),
                ("lift_blue_block_slider", _grasp("blue")),
                ("place_in_slider", _release("blue", SLIDER["slider_left"] + (0, 0, 0.002))),
                ("lift_pink_block_slider", _grasp("pink")),
            ],
        )
    )
    out.append(
        (
            {"red_block": "slider_left", "slider": "right", "blue_block": "table"},
            [
                ("lift_red_block_slider", _grasp("red")),
                ("stack_block", _release("red", _on_top_of("blue"))),
                ("unstack_block", _scene(lambda s: s.__setitem__(slice(6, 9), FREE_TABLE))),
            ],
        )
    )
    return out


@pytest.fixture(scope="module")
def calvin_env():
    from sam3d.train.eval import calvin_setup as cs

    env = cs.make_env()
    yield env
    env.close()


def _sentinel(sequence: list[str]) -> str:
    """A subtask nobody does in this chain (the count must stop before it)."""
    for t in ("turn_on_led", "turn_off_led", "rotate_pink_block_left"):
        if t not in sequence:
            return t
    raise AssertionError


def _run_edited_chain(env, protocol, chain_index, condition, steps):
    from sam3d.train.eval.calvin_chains import ChainJob, play_chain

    tasks = [t for t, _ in steps]
    sequence = (*tasks, _sentinel(tasks))
    spy = SpyOracle(protocol.oracle)
    job = ChainJob(chain_index, condition, sequence, tuple(protocol.instruction(t) for t in sequence), EP_LEN)
    r0, _ = protocol.state_for(condition)
    chain = play_chain(env, job, replace(protocol, oracle=spy))
    next(chain)
    edited, gripper = 0, OPEN
    try:
        while True:
            if (
                edited < len(steps) and len(spy.solved) == edited
            ):  # the harness has just started subtask `edited`
                state = env.get_state_obs()
                robot, scene = state["robot_obs"].copy(), state["scene_obs"].copy()
                robot, scene, grip = steps[edited][1](env, r0, robot, scene)
                gripper = gripper if grip is None else grip
                env.reset(robot_obs=robot, scene_obs=scene)
                edited += 1
            chain.send(np.array([[0, 0, 0, 0, 0, 0, gripper]], np.float64))
    except StopIteration as stop:
        return stop.value, spy


def test_every_task_of_the_oracle_is_counted_as_that_subtask_and_no_other(calvin_env):
    from sam3d.train.eval import calvin_setup as cs

    protocol = cs.load_protocol()
    official = cs.official_sequences()
    covered = set()
    for condition_filter, steps in chains():
        index, condition = next(
            (i, s) for i, (s, _) in enumerate(official) if all(s[k] == v for k, v in condition_filter.items())
        )
        result, spy = _run_edited_chain(calvin_env, protocol, index, condition, steps)
        tasks = [t for t, _ in steps]
        assert [t for t, _, _ in spy.solved] == tasks, (condition, result)
        assert result.completed == len(tasks) and result.steps[-1] == EP_LEN, result
        for task, start, end in spy.solved:
            assert protocol.oracle.get_task_info(start, end) == {task}, task
        covered.update(tasks)
    assert covered == set(protocol.oracle.tasks) and len(covered) == 34
