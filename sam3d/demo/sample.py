"""The bundled sample `make demo` runs on: synthetic pick-and-place episodes with distinct coloured
objects, written as a LeRobot v3 dataset by lerobot's own writer (a user's clone has no sample data of its
own, and needs none).

The tests build on it too (`tests/fixtures/`: the same episodes as ROS bags, MCAP, CALVIN files and
feature stores). Each episode carries its ground truth: per-camera object masks, the gripper events and the
subtask spans, so that masks, token masks and subtask boundaries can be checked against it. This module
uses no stage's code (numpy and lerobot's writer only).

Conventions: `state = [x, y, z, gripper]` with gripper 1.0 open and 0.0 closed; `action = [dx, dy, dz,
grip]` with grip -1 = open and +1 = close (LIBERO's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# name -> (RGB colour, shape, half-size in table units)
OBJECTS: dict[str, tuple[tuple[int, int, int], str, float]] = {
    "red cube": ((220, 30, 30), "box", 0.06),
    "blue bowl": ((30, 60, 220), "disc", 0.11),
    "green block": ((30, 190, 60), "box", 0.06),
    "yellow plate": ((235, 215, 40), "disc", 0.12),
    "white mug": ((245, 245, 245), "disc", 0.06),
    "orange box": ((245, 140, 20), "box", 0.09),
}

# (instruction, [(target, destination), ...]) -- what the rule-based decomposer must recover.
TASKS: list[tuple[str, list[tuple[str, str]]]] = [
    ("put the red cube in the blue bowl", [("red cube", "blue bowl")]),
    ("put the green block on the yellow plate", [("green block", "yellow plate")]),
    (
        "put the red cube in the blue bowl and put the green block on the yellow plate",
        [("red cube", "blue bowl"), ("green block", "yellow plate")],
    ),
    ("put the white mug on the yellow plate", [("white mug", "yellow plate")]),
]

DEFAULT_CAMERAS: dict[str, tuple[int, int]] = {
    # A non-square front camera (letterboxed by pi0) and a square wrist camera.
    "observation.images.front": (96, 128),
    "observation.images.wrist": (96, 96),
}


@dataclass(frozen=True)
class SyntheticEpisode:
    instruction: str
    fps: int
    frames: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8 RGB
    masks: dict[str, dict[str, np.ndarray]]  # camera -> object name -> (T, H, W) bool, visible pixels
    state: np.ndarray  # (T, 4) float32
    action: np.ndarray  # (T, 4) float32
    gripper_close_frames: list[int]  # first frame with the gripper closed, per pick
    gripper_open_frames: list[int]  # first frame with the gripper open again, per place
    subtask_spans: list[tuple[int, int]]  # inclusive frame span of each subtask
    targets: list[tuple[str, str]]  # (target, destination) per subtask
    objects: list[str] = field(default_factory=list)

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    def target_of_frame(self, t: int) -> str:
        for (start, end), (target, _) in zip(self.subtask_spans, self.targets, strict=True):
            if start <= t <= end:
                return target
        raise IndexError(t)


def _views(cameras: dict[str, tuple[int, int]]) -> dict[str, tuple[float, float, float, float]]:
    """Each camera looks down on the table [0,1]^2: (x0, y0, x1, y1) of the table region it shows."""
    views = {}
    for i, key in enumerate(cameras):
        # The first camera sees the whole table; the others see a zoomed part (a "wrist" view).
        views[key] = (0.0, 0.0, 1.0, 1.0) if i == 0 else (0.1, 0.15, 0.9, 0.95)
    return views


def _draw(img: np.ndarray, mask: np.ndarray, view, pos: np.ndarray, shape: str, half: float, colour) -> None:
    h, w = img.shape[:2]
    x0, y0, x1, y1 = view
    ys = (np.arange(h) + 0.5) / h * (y1 - y0) + y0
    xs = (np.arange(w) + 0.5) / w * (x1 - x0) + x0
    dx = xs[None, :] - pos[0]
    dy = ys[:, None] - pos[1]
    inside = (np.abs(dx) <= half) & (np.abs(dy) <= half) if shape == "box" else dx**2 + dy**2 <= half**2
    img[inside] = colour
    mask[...] = inside


def make_episode(
    seed: int = 0,
    n_frames: int = 40,
    task: int | None = None,
    cameras: dict[str, tuple[int, int]] | None = None,
    fps: int = 10,
) -> SyntheticEpisode:
    """A scripted pick-and-place episode: for each subtask the gripper moves to the target, closes,
    carries it onto the destination and opens. Deterministic for a given seed."""
    rng = np.random.default_rng(seed)
    cameras = dict(cameras or DEFAULT_CAMERAS)
    instruction, pairs = TASKS[seed % len(TASKS) if task is None else task]
    names = sorted({n for pair in pairs for n in pair})
    # Place objects on a jittered grid so they never overlap at the start.
    slots = [(0.2, 0.25), (0.5, 0.25), (0.8, 0.25), (0.2, 0.72), (0.5, 0.72), (0.8, 0.72)]
    order = rng.permutation(len(slots))
    pos = {
        n: np.array(slots[order[i]], dtype=np.float64) + rng.uniform(-0.03, 0.03, 2)
        for i, n in enumerate(names)
    }
    start_pos = {n: p.copy() for n, p in pos.items()}

    n_sub = len(pairs)
    bounds = np.linspace(0, n_frames, n_sub + 1).round().astype(int)
    spans = [(int(bounds[i]), int(bounds[i + 1]) - 1) for i in range(n_sub)]
    ee = np.array([0.5, 0.5], dtype=np.float64)
    state = np.zeros((n_frames, 4), np.float32)
    action = np.zeros((n_frames, 4), np.float32)
    closes, opens = [], []
    trajectory: list[dict[str, np.ndarray]] = []
    for (start, end), (target, dest) in zip(spans, pairs, strict=True):
        seg = end - start + 1
        t_close = start + max(1, int(0.3 * seg))
        t_open = start + max(2, int(0.8 * seg))
        closes.append(t_close)
        opens.append(t_open)
        tgt0 = pos[target].copy()
        goal = pos[dest].copy()
        for t in range(start, end + 1):
            if t < t_close:  # approach
                a = (t - start + 1) / (t_close - start)
                new_ee = ee + (tgt0 - ee) * min(1.0, a)
                grip = 1.0
            elif t < t_open:  # carry
                a = (t - t_close + 1) / (t_open - t_close)
                new_ee = tgt0 + (goal - tgt0) * a
                pos[target] = new_ee.copy()
                grip = 0.0
            else:  # release and retreat a little
                new_ee = ee + np.array([0.0, -0.01])
                grip = 1.0
            action[t, :2] = new_ee - ee
            action[t, 3] = -1.0 if grip > 0.5 else 1.0
            ee = new_ee
            state[t] = [ee[0], ee[1], 0.1 if grip > 0.5 else 0.02, grip]
            trajectory.append({n: p.copy() for n, p in pos.items()} | {"_ee": ee.copy()})

    frames: dict[str, np.ndarray] = {}
    masks: dict[str, dict[str, np.ndarray]] = {}
    views = _views(cameras)
    for key, (h, w) in cameras.items():
        view = views[key]
        vid = np.empty((n_frames, h, w, 3), np.uint8)
        cam_masks = {n: np.zeros((n_frames, h, w), bool) for n in names}
        ys = np.linspace(0, 1, h)[:, None, None]
        background = (np.array([120, 105, 90]) + ys * np.array([40, 35, 30])).astype(np.uint8)
        for t in range(n_frames):
            img = np.broadcast_to(background, (h, w, 3)).copy()
            # Destinations (flat) first, then the carried objects on top of them.
            draw_order = sorted(names, key=lambda n: OBJECTS[n][1] != "disc")
            scratch = np.zeros((h, w), bool)
            for n in draw_order:
                colour, shape, half = OBJECTS[n]
                _draw(img, scratch, view, trajectory[t][n], shape, half, colour)
                for other in names:  # what is drawn on top hides what is below
                    cam_masks[other][t] &= ~scratch
                cam_masks[n][t] = scratch.copy()
            # The gripper: a small dark square, drawn last (occludes).
            _draw(img, scratch, view, trajectory[t]["_ee"] + [0.0, -0.09], "box", 0.025, (40, 40, 40))
            for n in names:
                cam_masks[n][t] &= ~scratch
            vid[t] = img
        frames[key] = vid
        masks[key] = cam_masks
    del start_pos
    return SyntheticEpisode(
        instruction=instruction,
        fps=fps,
        frames=frames,
        masks=masks,
        state=state,
        action=action,
        gripper_close_frames=closes,
        gripper_open_frames=opens,
        subtask_spans=spans,
        targets=list(pairs),
        objects=names,
    )


def lerobot_features(episode: SyntheticEpisode, use_videos: bool = True) -> dict:
    feats = {
        key: {
            "dtype": "video" if use_videos else "image",
            "shape": tuple(vid.shape[1:]),
            "names": ["height", "width", "channels"],
        }
        for key, vid in episode.frames.items()
    }
    feats["observation.state"] = {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]}
    feats["action"] = {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]}
    return feats


def write_lerobot_dataset(
    root: str | Path,
    episodes: list[SyntheticEpisode],
    repo_id: str = "sam3d/synthetic",
    use_videos: bool = True,
):
    """Write episodes as a LeRobot v3 dataset with lerobot's own writer; returns the read-only
    `LeRobotDataset` reopened from `root` (offline)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    fps = episodes[0].fps
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=fps,
        features=lerobot_features(episodes[0], use_videos),
        root=root,
        robot_type="synthetic",
        video_backend="pyav",
        use_videos=use_videos,
    )
    for ep in episodes:
        for t in range(ep.length):
            frame = {key: vid[t] for key, vid in ep.frames.items()}
            frame["observation.state"] = ep.state[t]
            frame["action"] = ep.action[t]
            frame["task"] = ep.instruction
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def make_dataset(root: str | Path, n_episodes: int = 4, n_frames: int = 40, seed: int = 0, **kw):
    """The standard fixture/demo dataset: `n_episodes` synthetic episodes cycling through `TASKS`."""
    eps = [make_episode(seed=seed + i, n_frames=n_frames, **kw) for i in range(n_episodes)]
    return write_lerobot_dataset(root, eps), eps


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="Write the synthetic sample dataset (LeRobot v3).")
    p.add_argument("out", type=Path)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=40)
    args = p.parse_args()
    from sam3d import console

    with console.library_log(None):  # the encoder's banner and lerobot's bars: not for the terminal
        ds, _ = make_dataset(args.out, args.episodes, args.frames)
    console.result(f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {args.out}")
