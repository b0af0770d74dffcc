"""One time-ordered message stream over ROS 1 bags, ROS 2 bags (folder, bare .db3 / .mcap, split) and
plain MCAP files: `open_log(paths)` picks the reader from what the files are.

| files                                                      | reader                                      |
|------------------------------------------------------------|---------------------------------------------|
| `.bag`, `.db3`, a ROS 2 bag folder, a ros2-profile `.mcap` | `rosbags_log.RosbagsLog`                    |
| any other `.mcap`, or a ros2-profile one cut short         | `mcap_log.McapLog` (linear without summary) |

Each reader's module says what real files do that its library alone would get wrong, and what is done
instead (a ROS 2 metadata.yaml that disagrees with its storage, one unparsable type definition, a truncated
MCAP).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.mcap_log import McapLog
from sam3d.annotate.ingest.message_log import MessageLog
from sam3d.annotate.ingest.rosbags_log import RosbagsLog

BAG_SUFFIXES = (".bag", ".db3", ".mcap")


def is_bag_path(path: Path) -> bool:
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (
        path.is_dir() and (path / "metadata.yaml").exists()
    )


def mcap_profile(path: Path) -> str | None:
    """The MCAP header's profile ("ros2", "ros1", "" ...), or None when the file has no valid header."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                return getattr(record, "profile", None)
    except (McapError, OSError, ValueError):
        return None
    return None


def open_log(paths: Sequence[Path]) -> MessageLog:
    """Open one recording (one or several files of the same kind, merged in time)."""
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise IngestError("no such file or folder", file=p)
    kinds = {_kind(p) for p in paths}
    if len(kinds) > 1:
        raise IngestError(
            f"cannot merge files of different kinds ({sorted(kinds)}) into one recording", file=paths[0]
        )
    kind = kinds.pop()
    if kind == "mcap-plain":
        return McapLog.open(paths)
    if kind == "ros2-mcap":
        try:
            return RosbagsLog.open(paths)
        except IngestError as err:
            # rosbags needs the summary; a file cut short has none, so read it linearly instead.
            log = McapLog.open(paths)
            log.notes.append(f"rosbags could not open it ({err.reason}); read linearly with mcap")
            return log
    return RosbagsLog.open(paths)


def _kind(path: Path) -> str:
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise IngestError("folder is not a ROS 2 bag (no metadata.yaml)", file=path)
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == ".db3":
        return "ros2"
    if path.suffix == ".mcap":
        return "ros2-mcap" if mcap_profile(path) == "ros2" else "mcap-plain"
    raise IngestError(
        f"not a bag or MCAP file (suffix {path.suffix!r}; expected .bag, .db3, .mcap or a ROS 2 bag folder)",
        file=path,
    )
