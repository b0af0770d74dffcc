"""Fixtures of the evaluation tests: a LIBERO-format dataset rolled out in LIBERO's real simulator, a feature
store over it, and a tiny pi0_align trained on it by the project's own training loop (`sam3d.train.loop.run`), so
the LIBERO evaluation runs a real checkpoint in the real simulator. Made once per session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

LIBERO_SUITE = "libero_spatial"
LIBERO_TASK = 0
ROLLOUT_STEPS = 6


def _require_libero():
    from sam3d.train.eval.libero_setup import LiberoUnavailable, prepare_libero

    try:
        prepare_libero()
    except LiberoUnavailable as e:  # the `libero` extra is part of `make install`; say so if it is missing
        pytest.fail(f"LIBERO is not installed in this venv: {e}")


@pytest.fixture(scope="session")
def libero_rollouts(tmp_path_factory) -> Path:
    """One episode of `ROLLOUT_STEPS` frames of libero_spatial task 0 from its fixed initial state 0, scripted."""
    _require_libero()
    from sam3d.train.eval.libero_rollouts import write_rollout_dataset

    root = tmp_path_factory.mktemp("libero") / "rollouts"
    write_rollout_dataset(
        root, LIBERO_SUITE, (LIBERO_TASK,), episodes_per_task=1, steps=ROLLOUT_STEPS, progress=False
    )
    return root


@pytest.fixture(scope="session")
def libero_store(tmp_path_factory, libero_rollouts) -> Path:
    """A store over the rollouts, written by the sample-store writer (the annotation models do not run here):
    the 'target object' is a fixed box in the middle of each camera, the targets the sample colour teacher."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fixtures.store import write_sample_store
    from sam3d.demo.sample import SyntheticEpisode

    ds = LeRobotDataset("sam3d/libero-rollouts", root=libero_rollouts, video_backend="pyav")
    cams = list(ds.meta.camera_keys)
    frames = {
        c: np.stack(
            [(ds[i][c].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(len(ds))]
        )
        for c in cams
    }
    n, h, w = frames[cams[0]].shape[:3]
    box = np.zeros((n, h, w), bool)
    box[:, h // 3 : 2 * h // 3, w // 3 : 2 * w // 3] = True
    task = ds.meta.tasks.index[0]
    ep = SyntheticEpisode(
        instruction=task,
        fps=int(ds.meta.fps),
        frames=frames,
        masks={c: {"bowl": box} for c in cams},
        state=np.zeros((n, 8), np.float32),
        action=np.zeros((n, 7), np.float32),
        gripper_close_frames=[],
        gripper_open_frames=[],
        subtask_spans=[(0, n - 1)],
        targets=[("bowl", "plate")],
        objects=["bowl"],
    )
    root = tmp_path_factory.mktemp("libero_store") / "features"
    write_sample_store(root, libero_rollouts, [ep], dim=64, drop_target_every=1000)
    return root


@pytest.fixture(scope="session")
def tiny_libero_policy(tmp_path_factory, libero_store) -> Path:
    """A tiny pi0_align trained for 2 steps on the LIBERO rollouts (`sam3d train --preset tiny`'s config)."""
    from sam3d.train.loop import run
    from sam3d.train.presets import preset

    out = tmp_path_factory.mktemp("libero_run") / "run"
    run(preset("tiny", cache=str(libero_store), out=str(out), steps=2))
    return out


class SpyRunner:
    """The real `LerobotRunner`, recording what passes through it (observations, action chunks, queries)."""

    def __init__(self, runner):
        self.runner, self.observations, self.actions, self.chunks, self.batches = runner, [], [], 0, []
        self._episodes = {}
        self.input_size = runner.input_size
        predict = runner.policy.predict_action_chunk

        def counted(batch, **kw):
            self.chunks += 1
            return predict(batch, **kw)

        runner.policy.predict_action_chunk = counted

    def act_chunks(self, observations, instructions, rngs):
        self.observations += observations
        self.batches.append(len(observations))
        chunks = self.runner.act_chunks(observations, instructions, rngs)
        self.actions += [a for c in chunks for a in c]
        for obs, rng, chunk in zip(observations, rngs, chunks, strict=True):
            # One generator per episode (kept alive here, so its id is not reused).
            self._episodes.setdefault(id(rng), (rng, obs, []))[2].append(chunk)
        return chunks

    def episodes(self) -> dict[bytes, np.ndarray]:
        """Each episode's actions, keyed by its first observation's robot state (its initial state)."""
        from sam3d.train.eval import libero_env as le

        return {
            le.robot_state(obs).tobytes(): np.concatenate(chunks)
            for _, obs, chunks in self._episodes.values()
        }


@pytest.fixture(scope="session")
def libero_eval_run(tmp_path_factory, tiny_libero_policy):
    """`sam3d eval libero`'s `run` on libero_spatial task 0, 2 trials of 7 policy steps, with the tiny policy
    loaded from its checkpoint: (config, results, spy)."""
    from sam3d.train.eval.libero import LiberoEvalConfig, run
    from sam3d.train.eval.policy import LerobotRunner, load_policy

    out = tmp_path_factory.mktemp("libero_eval") / "eval"
    cfg = LiberoEvalConfig(
        policy=tiny_libero_policy,
        out=out,
        suites=(LIBERO_SUITE,),
        trials=2,
        tasks=(LIBERO_TASK,),
        max_steps=7,
        videos=1,
        device="cpu",
        progress=False,
    )
    spy = SpyRunner(LerobotRunner(*load_policy(tiny_libero_policy, "cpu", n_action_steps=cfg.replan_steps)))
    return cfg, run(cfg, policy=spy), spy
