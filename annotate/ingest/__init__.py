"""Ingest: every input format as one lazy stream of episodes (see `base.py` for the interface).

"Ingest" names the stage: this package, the `sam3d ingest` command and `IngestError`. A `Source` is one
opened input (a dataset, a bag, a folder of bags), what the stage reads episodes from.

`open_source(path, mapping=None)` picks the reader from what `path` is:

| path                                                         | source          | mapping |
|--------------------------------------------------------------|-----------------|---------|
| folder with `meta/info.json` (LeRobot v3)                    | `LeRobotSource` | -       |
| `owner/name` that is not a local path (hub id, lerobot cache) | `LeRobotSource` | -       |
| folder with `lang_annotations/auto_lang_ann.npy` (CALVIN)    | `CalvinSource`  | -       |
| `.bag`, `.db3`, `.mcap`, ROS 2 bag folder, folder of those   | `RosSource`     | needed  |
"""

from __future__ import annotations

from pathlib import Path

from sam3d.annotate.ingest.base import Episode, IngestError, SkippedEpisode, Source, Span
from sam3d.annotate.ingest.mapping import Mapping, load_mapping

__all__ = [
    "Episode",
    "IngestError",
    "Mapping",
    "SkippedEpisode",
    "Source",
    "Span",
    "detect_format",
    "load_mapping",
    "open_source",
]


def detect_format(path: str | Path) -> str:
    """ "lerobot", "lerobot-hub", "calvin" or "ros" (bags and MCAP, which need a mapping)."""
    from sam3d.annotate.ingest.calvin import is_calvin
    from sam3d.annotate.ingest.messages import is_bag_path

    p = Path(path)
    if p.exists():
        if p.is_dir() and (p / "meta" / "info.json").exists():
            return "lerobot"
        if is_calvin(p):
            return "calvin"
        if is_bag_path(p) or (p.is_dir() and any(is_bag_path(c) for c in p.iterdir())):
            return "ros"
        if p.is_dir() and (p / "meta").is_dir():
            return "lerobot"  # a LeRobot folder whose info.json is missing: let its reader say so
        raise IngestError(
            "not a LeRobot v3 dataset, CALVIN split folder, bag, MCAP file or folder of bags", file=p
        )
    text = str(path)
    if text.count("/") == 1 and not text.startswith((".", "/")) and all(text.split("/")):
        return "lerobot-hub"
    raise IngestError("no such file or folder", file=p)


def open_source(
    path: str | Path,
    mapping: Mapping | str | Path | None = None,
    *,
    skip_bad_episodes: bool = False,
    video_backend: str = "pyav",
    camera_keys=None,
    state_key: str | None = None,
    action_key: str | None = None,
) -> Source:
    """Open `path` as a `Source`. Bags and MCAP need a mapping (a `Mapping` or a TOML path; write one with
        `sam3d ingest inspect FILE --mapping-out M.toml`); LeRobot and CALVIN inputs ignore it. `camera_keys`,
    `state_key` and `action_key` override a LeRobot dataset's feature choice (`lerobot_features`)."""
    keys = {"camera_keys": camera_keys, "state_key": state_key, "action_key": action_key}
    kind = detect_format(path)
    if kind == "lerobot":
        from sam3d.annotate.ingest.lerobot import LeRobotSource

        return LeRobotSource(
            Path(path), video_backend=video_backend, skip_bad_episodes=skip_bad_episodes, **keys
        )
    if kind == "lerobot-hub":
        from sam3d.annotate.ingest.lerobot import LeRobotSource

        return LeRobotSource(
            repo_id=str(path), video_backend=video_backend, skip_bad_episodes=skip_bad_episodes, **keys
        )
    if kind == "calvin":
        from sam3d.annotate.ingest.calvin import CalvinSource

        return CalvinSource(Path(path), skip_bad_episodes=skip_bad_episodes)
    from sam3d.annotate.ingest.ros import RosSource

    if mapping is None:
        raise IngestError(
            "a bag or MCAP input needs a mapping file: write a proposal with "
            f"`sam3d ingest inspect {path} --mapping-out mapping.toml`, edit it, and pass it with --mapping",
            file=path,
        )
    if not isinstance(mapping, Mapping):
        mapping = load_mapping(mapping)
    return RosSource(Path(path), mapping, skip_bad_episodes=skip_bad_episodes)
