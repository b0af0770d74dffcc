"""LIBERO's per-task environment: the suites and their step budgets (openpi's), lerobot's `LiberoEnv` for
one task (with the fast render path of `libero_render`), reset, step, and the observations in the datasets'
terms. Every entry point runs `libero_setup.prepare_libero` first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sam3d.train.eval.libero_render import CameraGate, RenderContextKeeper
from sam3d.train.eval.libero_setup import prepare_libero

# openpi's `examples/libero/main.py` (and lerobot's names for the suites).
SUITES: dict[str, str] = {
    "spatial": "libero_spatial",
    "object": "libero_object",
    "goal": "libero_goal",
    "10": "libero_10",
}
# Policy steps after the wait steps; openpi's numbers (lerobot uses 280 for spatial).
MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
}
NUM_STEPS_WAIT = 10
ENV_RESOLUTION = 256
SEED = 7
# A no-op: zero end-effector delta, gripper open (LIBERO's -1).
DUMMY_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
CAMERAS = {"agentview_image": "image", "robot0_eye_in_hand_image": "image2"}


@dataclass(frozen=True)
class TaskSpec:
    suite: str  # libero_spatial ...
    task_id: int
    name: str
    instruction: str
    n_init_states: int


def suite_tasks(suite: str) -> list[TaskSpec]:
    """The tasks of a LIBERO suite (`libero_spatial`, ...) in the benchmark's order."""
    prepare_libero()
    from lerobot.envs.libero import _get_suite, get_task_init_states

    s = _get_suite(suite)
    out = []
    for i, task in enumerate(s.tasks):
        n = len(get_task_init_states(s, i))
        out.append(TaskSpec(suite, i, task.name, task.language, n))
    return out


def import_simulator() -> None:
    """Import lerobot's LIBERO env and with it LIBERO, robosuite, MuJoCo and torch (after `prepare_libero`)."""
    prepare_libero()
    import lerobot.envs.libero  # noqa: F401


def make_task_env(
    suite: str,
    task_id: int,
    resolution: int = ENV_RESOLUTION,
    episode_length: int | None = None,
    fast: bool = True,
) -> Any:
    """lerobot's `LiberoEnv` for one task: fixed initial states, 10 settle steps inside `reset`, two 256 px
    cameras (`image` = agent view, `image2` = wrist), state in `robot_state`. Call `reset_to(env, i)`.
    `fast` keeps the render context across hard resets and renders only the images that are used
    (`RenderContextKeeper`, `CameraGate`): the same observations; `fast=False` is lerobot's env as it is."""
    prepare_libero()
    from lerobot.envs.libero import LiberoEnv, _get_suite

    env = LiberoEnv(
        task_suite=_get_suite(suite),
        task_id=task_id,
        task_suite_name=suite,
        episode_length=episode_length if episode_length is not None else MAX_STEPS.get(suite, 500),
        camera_name=",".join(CAMERAS),
        camera_name_mapping=dict(CAMERAS),
        obs_type="pixels_agent_pos",
        observation_width=resolution,
        observation_height=resolution,
        init_states=True,
        num_steps_wait=NUM_STEPS_WAIT,
        control_freq=20,
    )
    # lerobot builds the simulator (LIBERO's OffScreenRenderEnv, its model, renderer and a first reset) lazily,
    # inside the first `reset`. Built here instead, the one-off cost is paid where the env is made, and every
    # episode's time is the episode's own (the eval's per-episode figures and ETA). The same calls run in
    # the same order, so the episodes are unchanged. The render context keeper and the camera gate go on the
    # robosuite env as `_ensure_env` makes it, before its first reset, so that this reset already reuses the
    # render context, as every later one does.
    import lerobot.envs.libero as lerobot_libero

    ensure = getattr(env, "_ensure_env", None)
    made = lerobot_libero.OffScreenRenderEnv
    if ensure is not None and not fast:
        ensure()
    elif ensure is not None:

        def make_and_wrap(*args: Any, **kwargs: Any) -> Any:
            offscreen = made(*args, **kwargs)
            RenderContextKeeper(offscreen.env)
            CameraGate(offscreen.env)
            return offscreen

        lerobot_libero.OffScreenRenderEnv = make_and_wrap
        try:
            ensure()
        finally:
            lerobot_libero.OffScreenRenderEnv = made
    return env


def reset_to(env: Any, init_state: int, seed: int = SEED) -> dict:
    """Reset `env` to its task's fixed initial state number `init_state` (then the wait steps run)."""
    env.init_state_id = init_state
    gate = camera_gate(env)
    if gate is None:
        obs, _ = env.reset(seed=seed)
        return obs
    with gate.settling(env.num_steps_wait):
        obs, _ = env.reset(seed=seed)
    return obs


def step(env: Any, action: np.ndarray, observe: bool = True) -> tuple:
    """`env.step(action)`. With `observe=False` the cameras are not rendered for this step, and the returned
    observation's `pixels` are blank: for steps whose images nobody reads (mid-chunk, no video)."""
    gate = camera_gate(env)
    if observe or gate is None:
        return env.step(action)
    with gate.blind():
        return env.step(action)


def camera_gate(env: Any) -> CameraGate | None:
    """The `CameraGate` that `make_task_env` installed on `env`, if any."""
    inner = getattr(env, "_env", None)
    return getattr(getattr(inner, "env", None), "camera_gate", None)


def robot_state(obs: dict) -> np.ndarray:
    """LIBERO datasets' 8-D state: end-effector position, axis-angle, two gripper joints."""
    rs = obs["robot_state"]
    return np.concatenate(
        [rs["eef"]["pos"], quat2axisangle(rs["eef"]["quat"]), rs["gripper"]["qpos"]]
    ).astype(np.float32)


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis-angle, as robosuite/openpi compute it."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if den < 1e-8:
        return np.zeros(3, np.float32)
    return (q[:3] * 2.0 * np.arccos(w) / den).astype(np.float32)


def dataset_view(image: np.ndarray) -> np.ndarray:
    """Simulator image -> the LIBERO datasets' orientation (rotated 180 degrees: both axes flipped)."""
    return np.ascontiguousarray(image[::-1, ::-1])
