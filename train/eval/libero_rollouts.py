"""A small LIBERO-format LeRobot dataset made by rolling out LIBERO's own simulator with a scripted policy.

Real scenes, real objects, real instructions, the benchmark's fixed initial states; the motions come from a
simple scripted reach-grasp-lift with noise (no demonstrations are needed, nothing is downloaded). The dataset
has the layout of `lerobot/libero`: `observation.images.image` (agent view) and `observation.images.image2`
(wrist), 256 x 256, stored rotated 180 degrees as the published datasets are; `observation.state` (8: end
effector position, axis-angle, two gripper joints); `action` (7: end-effector delta and gripper, -1 open,
+1 closed); the task's instruction as the task; fps 10, the published datasets' rate. Written by lerobot's own
dataset writer. Used by `make reproduce-libero SMOKE=1` and the tests.

    python -m sam3d.train.eval.libero_rollouts OUT [--suite libero_spatial] [--tasks 0 1] [--episodes 2] [--steps 24]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sam3d import console
from sam3d.train.eval import libero_env as le
from sam3d.train.eval.libero_setup import LiberoUnavailable

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def features(resolution: int = le.ENV_RESOLUTION) -> dict:
    img = {"dtype": "video", "shape": (resolution, resolution, 3), "names": ["height", "width", "channels"]}
    return {
        "observation.images.image": dict(img),
        "observation.images.image2": dict(img),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }


@dataclass
class ScriptedReach:
    """Reach down, close the gripper, lift: a fixed three-phase script with a random horizontal drift and
    noise. Deterministic for a seed."""

    steps: int
    seed: int = 0

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        self.drift = self.rng.uniform(-0.4, 0.4, 2)

    def action(self, t: int) -> np.ndarray:
        a = np.zeros(7, np.float32)
        phase = 3 * t // max(self.steps, 1)
        if phase == 0:  # approach: down and towards a random side
            a[:2], a[2], a[6] = self.drift, -0.6, -1.0
        elif phase == 1:  # grasp
            a[6] = 1.0
        else:  # lift
            a[2], a[6] = 0.6, 1.0
        a[:6] += self.rng.normal(0, 0.05, 6)
        return np.clip(a, -1.0, 1.0)


def dataset_frame(obs: dict, action: np.ndarray, instruction: str) -> dict:
    """One frame of the LIBERO datasets' layout (`features()`) from an observation and the action taken."""
    return {
        "observation.images.image": le.dataset_view(obs["pixels"]["image"]),
        "observation.images.image2": le.dataset_view(obs["pixels"]["image2"]),
        "observation.state": le.robot_state(obs),
        "action": action,
        "task": instruction,
    }


def new_dataset(root: str | Path, suite: str, task_ids, repo_id: str):
    """-> (an empty LeRobot v3 dataset in the LIBERO datasets' layout at `root`, which must not exist; the
    suite's tasks), after checking that every id of `task_ids` is one of the suite's tasks."""
    le.prepare_libero()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} already exists; choose a new folder for the dataset")
    tasks = le.suite_tasks(suite)
    bad = [t for t in task_ids if not 0 <= t < len(tasks)]
    if bad:
        raise ValueError(f"{suite} has tasks 0..{len(tasks) - 1}; {bad} do not exist")
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=10,
        features=features(),
        root=root,
        robot_type="panda",
        use_videos=True,
        video_backend="pyav",
    )
    return ds, tasks


def write_rollout_dataset(
    root: str | Path,
    suite: str = "libero_spatial",
    task_ids: tuple[int, ...] = (0, 1),
    episodes_per_task: int = 2,
    steps: int = 24,
    seed: int = 0,
    repo_id: str = "sam3d/libero-rollouts",
    progress: bool = True,
):
    """Roll out `episodes_per_task` episodes of `steps` frames for each task (trial i from fixed initial state
    i) and write them as a LeRobot v3 dataset at `root` (must not exist). Returns the reopened dataset."""
    ds, tasks = new_dataset(root, suite, task_ids, repo_id)
    total = len(task_ids) * episodes_per_task * steps
    with console.progress(f"rolling out {suite}", total=total, unit="frame", enabled=progress) as bar:
        for tid in task_ids:
            task = tasks[tid]
            env = le.make_task_env(suite, tid, episode_length=steps)
            try:
                for ep in range(episodes_per_task):
                    obs = le.reset_to(env, ep % task.n_init_states)
                    script = ScriptedReach(steps, seed=seed * 1000 + tid * 100 + ep)
                    for t in range(steps):
                        action = script.action(t)
                        ds.add_frame(dataset_frame(obs, action, task.instruction))
                        obs, _, _, _, _ = env.step(action)
                        bar.advance()
                    ds.save_episode()
            finally:
                env.close()
    ds.finalize()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        description="Write a small LIBERO-format LeRobot dataset from simulator rollouts."
    )
    p.add_argument("out", type=Path, help="dataset folder to create (must not exist)")
    p.add_argument("--suite", default="libero_spatial", choices=sorted(le.MAX_STEPS), help="LIBERO suite")
    p.add_argument("--tasks", type=int, nargs="+", default=[0, 1], help="task ids of the suite")
    p.add_argument(
        "--episodes", type=int, default=2, help="episodes per task (trial i starts from initial state i)"
    )
    p.add_argument("--steps", type=int, default=24, help="frames per episode")
    p.add_argument("--seed", type=int, default=0, help="seed of the scripted policy's noise")
    a = p.parse_args(argv)
    # The simulator's and the video encoder's own output goes beside the dataset, not to the terminal.
    log = a.out.parent / f"{a.out.name}.rollouts.log"
    try:
        with console.library_log(log):
            ds = write_rollout_dataset(a.out, a.suite, tuple(a.tasks), a.episodes, a.steps, a.seed)
    except (LiberoUnavailable, FileExistsError, ValueError) as e:
        raise SystemExit(f"error: {e}") from e
    console.result(
        f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames, {len(ds.meta.tasks)} tasks "
        f"to {a.out} (library output {log})"
    )


if __name__ == "__main__":
    main()
