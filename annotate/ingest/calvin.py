"""CALVIN's raw format as a `Source`: each language window is one episode with its instruction.

A split folder (`training/` or `validation/`) holds one `episode_XXXXXXX.npz` per frame (keys `rgb_static`
200x200x3, `rgb_gripper` 84x84x3, `robot_obs` 15, `rel_actions` 7, ...) and
`lang_annotations/auto_lang_ann.npy`, a pickled dict with `info.indx` = [(first frame, last frame), ...]
(inclusive, global frame ids) and `language.ann` / `language.task` per window. Windows may overlap.
State is `robot_obs`, action `rel_actions`; frames are read from the npz files when iterated.

The annotation file is a pickle (that is CALVIN's format): only open data you trust.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, Span, check_finite

LANG_FILE = Path("lang_annotations") / "auto_lang_ann.npy"
CAMERAS = {"observation.images.rgb_static": "rgb_static", "observation.images.rgb_gripper": "rgb_gripper"}
CALVIN_FPS = 30.0  # CALVIN's control frequency
ROBOT_OBS_NAMES = (
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_roll",
    "tcp_pitch",
    "tcp_yaw",
    "gripper_width",
    "joint_1",
    "joint_2",
    "joint_3",
    "joint_4",
    "joint_5",
    "joint_6",
    "joint_7",
    "gripper_action",
)
REL_ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def is_calvin(path: Path) -> bool:
    return path.is_dir() and (path / LANG_FILE).exists()


def frame_file(root: Path, frame_id: int) -> Path:
    return root / f"episode_{frame_id:07d}.npz"


class CalvinSource:
    """A CALVIN split folder; `episodes()` yields one episode per language window."""

    def __init__(self, root: str | Path, *, fps: float = CALVIN_FPS, skip_bad_episodes: bool = False):
        self.root = Path(root)
        self.origin = str(self.root)
        self.fps = float(fps)
        self.skip_bad_episodes = skip_bad_episodes
        self.skipped: list[SkippedEpisode] = []
        lang = self.root / LANG_FILE
        if not lang.exists():
            raise IngestError(f"not a CALVIN split folder (no {LANG_FILE})", file=self.root)
        try:
            ann = np.load(lang, allow_pickle=True).item()
            self.windows = [(int(a), int(b)) for a, b in ann["info"]["indx"]]
            self.texts = [str(t) for t in ann["language"]["ann"]]
            self.tasks = [str(t) for t in ann["language"]["task"]]
        except (KeyError, TypeError, ValueError, OSError) as err:
            raise IngestError(
                f"cannot read CALVIN language annotations ({type(err).__name__}: {err}); expected a "
                "dict with info.indx and language.ann / language.task",
                file=lang,
            ) from None
        if not (len(self.windows) == len(self.texts) == len(self.tasks)):
            raise IngestError(
                f"{len(self.windows)} windows but {len(self.texts)} instructions and {len(self.tasks)} tasks",
                file=lang,
            )

    def episodes(self) -> Iterator[Episode]:
        self.skipped = []
        for i, (first, last) in enumerate(self.windows):
            try:
                yield self._episode(i, first, last)
            except IngestError as err:
                err = err.located(file=self.root, episode=i)
                if not self.skip_bad_episodes:
                    raise err from None
                self.skipped.append(SkippedEpisode.from_error(i, err))

    def _episode(self, i: int, first: int, last: int) -> Episode:
        if last < first:
            raise IngestError(f"zero-length language window ({first}, {last})")
        state, action = [], []
        for k, fid in enumerate(range(first, last + 1)):
            path = frame_file(self.root, fid)
            try:
                with np.load(path) as npz:  # reads only the members asked for, not the images
                    state.append(np.asarray(npz["robot_obs"], np.float32).reshape(-1))
                    action.append(np.asarray(npz["rel_actions"], np.float32).reshape(-1))
            except FileNotFoundError:
                raise IngestError("frame file missing", file=path, index=k) from None
            except (KeyError, ValueError, OSError) as err:
                raise IngestError(
                    f"cannot read frame file ({type(err).__name__}: {err})", file=path, index=k
                ) from None
        st, ac = np.stack(state), np.stack(action)
        check_finite(st, "robot_obs", topic="robot_obs")
        check_finite(ac, "rel_actions", topic="rel_actions")
        n = last - first + 1
        return Episode(
            episode_index=i,
            instruction=self.texts[i],
            fps=self.fps,
            camera_keys=tuple(CAMERAS),
            state=st,
            action=ac,
            timestamps=np.arange(n, dtype=np.float64) / self.fps,
            read_frames=partial(_read_calvin_frames, self.root, first),
            spans=(Span(0, n - 1, self.texts[i], "calvin_window", self.tasks[i]),),
            state_names=ROBOT_OBS_NAMES if st.shape[1] == len(ROBOT_OBS_NAMES) else None,
            action_names=REL_ACTION_NAMES if ac.shape[1] == len(REL_ACTION_NAMES) else None,
            origin=self.origin,
            info={"frame_ids": [first, last], "task": self.tasks[i]},
        )


def _read_calvin_frames(root: Path, first: int, camera: str, indices: Sequence[int]) -> Iterator[np.ndarray]:
    member = CAMERAS[camera]
    for k in indices:
        path = frame_file(root, first + int(k))
        try:
            with np.load(path) as npz:
                img = np.asarray(npz[member])
        except (FileNotFoundError, KeyError, ValueError, OSError) as err:
            raise IngestError(
                f"cannot read {member} ({type(err).__name__}: {err})", file=path, topic=camera, index=int(k)
            ) from None
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise IngestError(
                f"{member} is {img.dtype} {img.shape}, expected H W 3 uint8",
                file=path,
                topic=camera,
                index=int(k),
            )
        yield img
