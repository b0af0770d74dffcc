"""The simulator's fast path (`make_task_env(fast=True)`): the render context kept across hard resets and the
cameras rendered only where their images are used give the observations of lerobot's `LiberoEnv` as it is."""

from __future__ import annotations

import copy

import numpy as np
import pytest

SUITE, TASK, INIT_STATES, STEPS = "libero_10", 5, (0, 3), 6
OBSERVED = {2, 5}  # the steps whose images the fast env renders (as after a chunk's last action)


def _actions() -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (STEPS, 7)).astype(np.float32)


def _record(env, le, observe=lambda k: True) -> list[list[tuple]]:
    """Per initial state: (agent view, wrist view, 8-D state) after the reset and after each step."""
    runs = []
    for i in INIT_STATES:
        obs = le.reset_to(env, i)
        run = [(obs["pixels"]["image"], obs["pixels"]["image2"], le.robot_state(obs))]
        for k, action in enumerate(_actions()):
            obs, *_ = le.step(env, action, observe=observe(k))
            run.append((obs["pixels"]["image"], obs["pixels"]["image2"], le.robot_state(obs)))
        runs.append(run)
    return runs


@pytest.fixture(scope="module")
def plain():
    """lerobot's env as it is, and what it observes."""
    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()
    env = le.make_task_env(SUITE, TASK, fast=False)
    assert le.camera_gate(env) is None and "_initialize_sim" not in vars(env._env.env)
    reference = _record(env, le)
    yield env, reference
    env.close()


@pytest.fixture(scope="module")
def fast():
    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()
    env = le.make_task_env(SUITE, TASK)
    yield env
    env.close()


def _keeper(env):
    return vars(env._env.env)["close"].__self__


def test_fast_env_observes_what_lerobots_env_observes(plain, fast):
    """Same pixels and states after every reset and every observed step; the physics (state) at every step.
    The context was reused at every hard reset, and the steps nobody reads were not rendered."""
    from sam3d.train.eval import libero_env as le

    _, reference = plain
    gate, keeper = le.camera_gate(fast), _keeper(fast)
    before = keeper.reused
    runs = _record(fast, le, observe=lambda k: k in OBSERVED)
    assert keeper.reused == before + len(INIT_STATES) and keeper.remade == 0
    for ref, run in zip(reference, runs, strict=True):
        for t, ((a0, b0, s0), (a1, b1, s1)) in enumerate(zip(ref, run, strict=True)):
            np.testing.assert_array_equal(s1, s0)
            if t == 0 or t - 1 in OBSERVED:
                np.testing.assert_array_equal(a1, a0)
                np.testing.assert_array_equal(b1, b0)
                assert a1.std() > 10 and b1.std() > 10
            else:  # not rendered: blank, as `step(observe=False)` says
                assert not a1.any() and not b1.any()
    # 13 renders per camera in a hard reset, 1 used; 4 of the 6 steps unobserved.
    assert gate.skipped >= len(INIT_STATES) * 2 * (12 + STEPS - len(OBSERVED))


def test_kept_context_not_reused_once_another_env_freed_its_objects(plain, fast):
    """robosuite frees a render context in whichever GL context is current. A plain env's hard reset right
    after the fast env rendered deletes the fast env's GL objects; the fast env then makes a new context
    (and renders right) instead of reusing the broken one."""
    from sam3d.train.eval import libero_env as le

    env, reference = plain
    keeper = _keeper(fast)
    le.reset_to(fast, INIT_STATES[0])
    le.reset_to(env, INIT_STATES[0])  # frees its old context while the fast env's is current
    remade = keeper.remade
    obs = le.reset_to(fast, INIT_STATES[1])
    assert keeper.remade == remade + 1
    np.testing.assert_array_equal(obs["pixels"]["image"], reference[1][0][0])
    np.testing.assert_array_equal(obs["pixels"]["image2"], reference[1][0][1])
    reused = keeper.reused
    le.reset_to(fast, INIT_STATES[0])  # nothing freed in between: the new context is kept again
    assert keeper.reused == reused + 1


def test_render_inputs_ignore_placements_only(fast):
    from sam3d.train.eval.libero_render import same_render_inputs

    model = fast._env.env.sim.model._model
    other = copy.copy(model)
    assert same_render_inputs(model, other)
    other.body_pos[1] += 0.1  # LIBERO's hard reset moves bodies: not in the render context
    other.site_rgba[:] = 0.5
    assert same_render_inputs(model, other)
    for change in (
        lambda m: m.tex_data.__setitem__(len(m.tex_data) // 2, m.tex_data[len(m.tex_data) // 2] ^ 1),
        lambda m: m.mat_rgba.__setitem__((0, 0), m.mat_rgba[0, 0] + 0.5),
        lambda m: setattr(m.vis.quality, "shadowsize", m.vis.quality.shadowsize // 2),
        lambda m: setattr(m.stat, "extent", m.stat.extent * 2),
    ):
        changed = copy.copy(model)
        change(changed)
        assert not same_render_inputs(model, changed)


def test_a_reset_without_the_expected_settle_steps_is_refused(fast):
    """The gate renders only in the last settle step; a reset that runs another number of them would return
    unrendered images, so it raises instead."""
    from sam3d.train.eval import libero_env as le

    gate = le.camera_gate(fast)
    with (
        pytest.raises(RuntimeError, match="ran 10 settle steps \\(expected 11\\)"),
        gate.settling(fast.num_steps_wait + 1),
    ):
        fast.reset(seed=le.SEED)
    obs = le.reset_to(fast, INIT_STATES[0])  # the env is fine afterwards
    assert obs["pixels"]["image"].std() > 10


def test_worker_environment_shares_the_cores(monkeypatch):
    """llvmpipe's threads per worker: the cores shared out, at least one; BLAS/OpenMP single-threaded; huge pages
    for glibc's mapped blocks; a variable the user set is left as it is."""
    import os

    from sam3d.train.eval import libero_workers as lw

    for var in (*lw.WORKER_THREAD_VARS, "LP_NUM_THREADS", "GLIBC_TUNABLES"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert lw.worker_environment(1)["LP_NUM_THREADS"] == "4"
    assert lw.worker_environment(2)["LP_NUM_THREADS"] == "2"
    assert lw.worker_environment(8)["LP_NUM_THREADS"] == "1"
    env = lw.worker_environment(2)
    assert all(env[v] == "1" for v in lw.WORKER_THREAD_VARS)
    assert env.get("GLIBC_TUNABLES") == "glibc.malloc.hugetlb=1"
    monkeypatch.setenv("LP_NUM_THREADS", "3")
    assert "LP_NUM_THREADS" not in lw.worker_environment(2)
