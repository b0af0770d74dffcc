"""`sam3d ingest inspect`: what a bag / MCAP holds, and a proposed mapping for it.

One pass over the log times of every topic (no decoding) gives counts, rates and the time span; the first
message of each camera topic is decoded to check its encoding and shape and whether its header stamps are
usable. The proposal guesses cameras, state, action, instruction and the episode split from message types
and topic names; it is meant to be read and edited, then passed back with `--mapping`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.fields import header_stamp_ns
from sam3d.annotate.ingest.images import decode_image_message
from sam3d.annotate.ingest.mapping import Mapping, mapping_from_dict, render_mapping
from sam3d.annotate.ingest.message_log import MessageLog
from sam3d.annotate.ingest.messages import is_bag_path, open_log

IMAGE_TYPES = (
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
    "foxglove_msgs/msg/RawImage",
    "foxglove_msgs/msg/CompressedImage",
)
STRING_TYPES = ("std_msgs/msg/String",)
VECTOR_HINTS = ("JointState", "MultiArray", "JointStates")


@dataclass
class TopicReport:
    topic: str
    msgtype: str
    encoding: str
    count: int
    rate_hz: float | None  # from the median interval between messages
    first_s: float | None  # seconds from the log's start
    last_s: float | None
    problem: str | None = None
    detail: str = ""  # image encoding and size, stamp validity, JSON keys
    times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)


@dataclass
class InspectReport:
    path: Path
    files: list[str]
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[TopicReport]
    notes: list[str] = field(default_factory=list)
    proposal: Mapping | None = None
    proposal_notes: dict[str, str] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def mapping_text(self) -> str:
        header = [
            f"sam3d ingest mapping proposed by `sam3d ingest inspect` for {self.path}",
            "Check every table, edit what is wrong, then: sam3d ingest convert SRC --mapping THIS --out DIR",
            "Reference: docs/ingest.md (keys, split modes, sync options).",
        ]
        return render_mapping(self.proposal, header, self.proposal_notes) if self.proposal else ""


TABLE_COLUMNS = ("topic", "type", "count", "rate Hz", "first s", "last s", "notes")


def table_lines(report: InspectReport) -> list[str]:
    """The topic table as plain text: a header and one line per topic, columns padded to their longest cell
    and never wrapped or cut (so `grep TOPIC` finds a topic's whole row whatever the terminal width); the
    free-text notes column comes last."""
    rows = [
        (
            t.topic,
            t.msgtype,
            str(t.count),
            f"{t.rate_hz:.2f}" if t.rate_hz else "-",
            f"{t.first_s:.3f}" if t.first_s is not None else "-",
            f"{t.last_s:.3f}" if t.last_s is not None else "-",
            f"cannot decode: {t.problem}" if t.problem else t.detail,
        )
        for t in report.topics
    ]
    rows = [tuple(" ".join(c.split()) for c in r) for r in rows]  # a newline in a detail would split a row
    widths = [max(len(r[i]) for r in [TABLE_COLUMNS, *rows]) for i in range(len(TABLE_COLUMNS))]
    numeric = {2, 3, 4, 5}

    def line(cells) -> str:
        out = [
            c.rjust(w) if i in numeric else c.ljust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "  ".join(out).rstrip()

    return [line(TABLE_COLUMNS), line(["-" * w for w in widths]), *(line(r) for r in rows)]


def report_json(report: InspectReport) -> dict:
    """The report for scripts (`sam3d ingest inspect --json`): one entry per topic, the notes and the
    proposed mapping as its TOML text (null when no camera topic was found)."""
    return {
        "path": str(report.path),
        "files": report.files,
        "start_ns": report.start_ns,
        "end_ns": report.end_ns,
        "duration_s": report.duration_s,
        "message_count": report.message_count,
        "topics": [
            {
                "topic": t.topic,
                "type": t.msgtype,
                "encoding": t.encoding,
                "count": t.count,
                "rate_hz": t.rate_hz,
                "first_s": t.first_s,
                "last_s": t.last_s,
                "problem": t.problem,
                "detail": t.detail,
            }
            for t in report.topics
        ],
        "notes": list(report.notes),
        "proposed_mapping": report.mapping_text() or None,
    }


def inspect_path(path: str | Path, progress=None) -> InspectReport:
    """Inspect a bag, MCAP file or a folder of them (the folder's files are read as one recording)."""
    path = Path(path)
    if path.is_dir() and not (path / "metadata.yaml").exists():
        files = sorted(c for c in path.iterdir() if is_bag_path(c))
        if not files:
            raise IngestError("folder holds no bag or MCAP file", file=path)
    else:
        files = [path]
    note = None
    try:
        log = open_log(files)
    except IngestError as err:
        if len(files) == 1 or "different kinds" not in err.reason:
            raise
        # A folder of per-episode recordings in different formats: they cannot be read as one; show one.
        note = (
            f"{len(files)} recordings of different kinds: {files[0].name} is shown; each file is one episode"
        )
        log = open_log(files[:1])
    with log:
        report = _report(path, log, progress)
    if note:
        report.notes.insert(0, note)
    report.proposal, report.proposal_notes = propose_mapping(report, split_per_file=len(files) > 1)
    return report


def _report(path: Path, log: MessageLog, progress) -> InspectReport:
    readable = [t for t, info in log.topics.items() if not info.problem]
    times: dict[str, list[int]] = {t: [] for t in log.topics}
    stop = None if log.truncated_at_ns is None else log.truncated_at_ns + 1
    for topic, t, _ in log.raw(readable, stop_ns=stop):
        times[topic].append(t)
        if progress is not None:
            progress()
    reports = []
    for topic, info in sorted(log.topics.items()):
        ts = np.asarray(times[topic], np.int64)
        gaps = np.diff(ts)
        gaps = gaps[gaps > 0]
        rate = (
            1e9 / float(np.median(gaps)) if gaps.size else None
        )  # median: robust to pauses between episodes
        rep = TopicReport(
            topic,
            info.msgtype,
            info.encoding,
            len(ts) if not info.problem else info.count,
            rate,
            (ts[0] - log.start_ns) / 1e9 if len(ts) else None,
            (ts[-1] - log.start_ns) / 1e9 if len(ts) else None,
            info.problem,
            times_ns=ts,
        )
        if not info.problem and len(ts):
            rep.detail = _detail(log, topic, info.msgtype)
        reports.append(rep)
    return InspectReport(
        path,
        [str(f) for f in log.files],
        log.start_ns,
        log.end_ns,
        log.message_count,
        reports,
        list(log.notes),
    )


def _detail(log: MessageLog, topic: str, msgtype: str) -> str:
    try:
        msg = next(log.messages([topic])).data
    except IngestError as err:
        return f"cannot decode: {err.reason}"
    parts = []
    if msgtype in IMAGE_TYPES or _looks_like_image(msg):
        try:
            img = decode_image_message(msg, topic=topic)
            enc = (
                msg.get("encoding") or msg.get("format")
                if isinstance(msg, dict)
                else (getattr(msg, "encoding", None) or getattr(msg, "format", None))
            )
            parts.append(f"{enc} {img.shape[1]}x{img.shape[0]}")
        except IngestError as err:
            parts.append(err.reason)
    stamp = header_stamp_ns(msg)
    if stamp is not None:
        parts.append("header stamp 0 (log time will be used)" if stamp <= 0 else "header stamps")
    if isinstance(msg, dict):
        parts.append("keys: " + ", ".join(sorted(msg))[:80])
    return "; ".join(parts)


def _looks_like_image(msg) -> bool:
    keys = (
        set(msg) if isinstance(msg, dict) else {k for k in ("data", "format", "encoding") if hasattr(msg, k)}
    )
    return "data" in keys and ("format" in keys or "encoding" in keys)


def camera_key_for(topic: str, taken: set[str]) -> str:
    """`/camera/front/image_raw` -> observation.images.front (more of the topic if that is taken)."""
    noise = {
        "image_raw",
        "image_color",
        "image_rect_color",
        "image_rect",
        "image",
        "compressed",
        "raw",
        "color",
        "rgb",
        "camera",
        "cameras",
        "images",
        "",
    }
    parts = [re.sub(r"[^0-9a-zA-Z_]", "_", p) for p in topic.strip("/").split("/")]
    useful = [p for p in parts if p.lower() not in noise] or [parts[-1] or "camera"]
    for n in range(1, len(useful) + 1):
        key = "observation.images." + "_".join(useful[-n:])
        if key not in taken:
            return key
    i = 2
    while f"observation.images.{useful[-1]}_{i}" in taken:
        i += 1
    return f"observation.images.{useful[-1]}_{i}"


def propose_mapping(
    report: InspectReport, split_per_file: bool = False
) -> tuple[Mapping | None, dict[str, str]]:
    """A best guess from types and names; None when there is no camera topic at all."""
    ok = [t for t in report.topics if not t.problem and t.count]
    images = [t for t in ok if t.msgtype in IMAGE_TYPES or _is_image_detail(t)]
    notes: dict[str, str] = {}
    if not images:
        return None, {}
    # The same camera raw and compressed (image_transport publishes both): keep the raw one.
    bases = {t.topic: re.sub(r"/compressed$", "", t.topic) for t in images}
    raw_bases = {bases[t.topic] for t in images if not t.topic.endswith("/compressed")}
    cams = [t for t in images if not (t.topic.endswith("/compressed") and bases[t.topic] in raw_bases)]
    dropped = [t.topic for t in images if t not in cams]
    if dropped:
        notes["cameras"] = f"compressed duplicates left out: {', '.join(dropped)}"
    taken: set[str] = set()
    cameras = []
    for t in cams:
        key = camera_key_for(t.topic, taken)
        taken.add(key)
        cameras.append({"topic": t.topic, "key": key})

    def score(t: TopicReport, words: tuple[str, ...]) -> int:
        name = t.topic.lower()
        return sum(3 for w in words if w in name) + (2 if any(h in t.msgtype for h in VECTOR_HINTS) else 0)

    def json_keys(t: TopicReport) -> set[str]:
        m = re.search(r"keys: (.*)$", t.detail)
        return set(m.group(1).split(", ")) if m else set()

    vectors = [
        t
        for t in ok
        if t not in images
        and (any(h in t.msgtype for h in VECTOR_HINTS) or json_keys(t) & {"position", "data", "values"})
    ]
    state = max(vectors, key=lambda t: score(t, ("joint_state", "state", "obs")), default=None)
    rest = [t for t in vectors if t is not state]
    action = max(rest, key=lambda t: score(t, ("action", "command", "cmd", "target", "leader")), default=None)
    if state is None:
        notes["state"] = "no JointState / array topic found: set the state topic and field by hand"
    if action is None:
        action = state
        notes["action"] = (
            "no separate action topic found: the state topic stands in; point this at the action"
        )
    strings = [t for t in ok if t.msgtype in STRING_TYPES or "text" in json_keys(t)]
    instr = max(strings, key=lambda t: score(t, ("instruction", "task", "language", "prompt")), default=None)
    instruction = {"topic": instr.topic} if instr else {"text": "describe the task here"}
    if instr is None:
        notes["instruction"] = "no instruction topic found: the fixed text below is used for every episode"

    episodes: dict = {"split": "file"}
    clock = cams[0]
    if not split_per_file:
        gaps = _long_gaps(clock.times_ns)
        if gaps:
            episodes = {"split": "gap", "gap_s": round(min(gaps) / 2, 3)}
            notes["episodes"] = (
                f"{len(gaps)} silences on {clock.topic} longer than 1 s: one episode per stretch"
            )
        elif instr is not None and instr.count > 1:
            episodes = {"split": "marker", "marker_topic": instr.topic}
            notes["episodes"] = f"{instr.count} messages on {instr.topic}: each starts an episode"
    sync = {"fps": int(round(clock.rate_hz))} if clock.rate_hz else {}
    notes.setdefault(
        "sync", "fps from the first camera's median rate; tolerance defaults to one frame (1/fps)"
    )
    data = {
        "cameras": cameras,
        "state": {"topic": state.topic if state else "/set/the/state/topic"},
        "action": {"topic": action.topic if action else "/set/the/action/topic"},
        "instruction": instruction,
        "episodes": episodes,
        "sync": sync,
    }
    return mapping_from_dict(data, source=report.path), notes


def _is_image_detail(t: TopicReport) -> bool:
    return bool(re.match(r"^\S+ \d+x\d+", t.detail))


def _long_gaps(ts: np.ndarray) -> list[float]:
    """Silences (s) longer than 1 s and than 10 frame periods."""
    if len(ts) < 3:
        return []
    d = np.diff(ts) / 1e9
    med = float(np.median(d))
    return [float(x) for x in d if x > max(1.0, 10 * med)]
