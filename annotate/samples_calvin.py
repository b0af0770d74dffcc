"""Synthetic episodes written in CALVIN's raw layout (a split folder as the CALVIN download has it):
`episode_XXXXXXX.npz` per frame with CALVIN's keys, shapes and dtypes, and
`lang_annotations/auto_lang_ann.npy` with `info.indx` windows and `language.ann` / `language.task`.

Frame ids start at `first_frame_id` (CALVIN's do not start at 0) and the episodes follow each other; each
episode is one language window. `robot_obs` holds the synthetic state in CALVIN's slots (tcp position,
gripper width and gripper action), `rel_actions` the synthetic action (dx, dy, dz, ..., gripper).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from annotate.samples import SyntheticEpisode, make_episode

CALVIN_CAMERAS = {"rgb_static": (200, 200), "rgb_gripper": (84, 84)}


def calvin_robot_obs(state: np.ndarray) -> np.ndarray:
    """(T, 4) synthetic state [x, y, z, gripper] -> (T, 15) CALVIN robot_obs."""
    obs = np.zeros((len(state), 15), np.float32)
    obs[:, :3] = state[:, :3]
    obs[:, 6] = state[:, 3] * 0.08  # gripper opening width (m)
    obs[:, 7:14] = np.linspace(-0.5, 0.5, 7, dtype=np.float32)  # joint angles: fixed, non-zero
    obs[:, 14] = np.where(state[:, 3] > 0.5, 1.0, -1.0)
    return obs


def calvin_rel_actions(action: np.ndarray) -> np.ndarray:
    """(T, 4) synthetic action [dx, dy, dz, grip] -> (T, 7) CALVIN rel_actions."""
    rel = np.zeros((len(action), 7), np.float32)
    rel[:, :3] = action[:, :3]
    rel[:, 6] = -action[:, 3]  # CALVIN: 1 open, -1 close
    return rel


def make_calvin_episodes(n_episodes: int = 2, n_frames: int = 12, seed: int = 0) -> list[SyntheticEpisode]:
    return [
        make_episode(seed=seed + i, n_frames=n_frames, cameras=CALVIN_CAMERAS, fps=30)
        for i in range(n_episodes)
    ]


def write_calvin_split(
    root: str | Path, episodes: Sequence[SyntheticEpisode], first_frame_id: int = 53819
) -> list[tuple[int, int]]:
    """Write a CALVIN split folder; returns the (first, last) frame id of each language window."""
    root = Path(root)
    (root / "lang_annotations").mkdir(parents=True, exist_ok=False)
    windows, fid = [], first_frame_id
    for ep in episodes:
        obs, rel = calvin_robot_obs(ep.state), calvin_rel_actions(ep.action)
        windows.append((fid, fid + ep.length - 1))
        for t in range(ep.length):
            static, gripper = ep.frames["rgb_static"][t], ep.frames["rgb_gripper"][t]
            np.savez_compressed(
                root / f"episode_{fid:07d}.npz",
                actions=np.concatenate([obs[t, :6], rel[t, 6:]]).astype(np.float64),
                rel_actions=rel[t].astype(np.float64),
                robot_obs=obs[t].astype(np.float64),
                scene_obs=np.zeros(24, np.float64),
                rgb_static=static,
                rgb_gripper=gripper,
                rgb_tactile=np.zeros((160, 120, 6), np.uint8),
                depth_static=np.zeros((200, 200), np.float32),
                depth_gripper=np.zeros((84, 84), np.float32),
                depth_tactile=np.zeros((160, 120, 2), np.float32),
            )
            fid += 1
    ann = {
        "info": {"episodes": [], "indx": windows},
        "language": {
            "ann": [ep.instruction for ep in episodes],
            "task": [ep.instruction.replace(" ", "_") for ep in episodes],
            "emb": np.zeros((len(episodes), 1, 384), np.float32),
        },
    }
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    np.save(root / "ep_start_end_ids.npy", np.asarray([[windows[0][0], windows[-1][1]]]))
    return windows
