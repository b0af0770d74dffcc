"""The edits file: the one record of a person's decisions about a store's supervision, kept outside the
store (TOML, versioned, human readable), applied by `sam3d annotate --edits FILE`, written by
`sam3d review`.

    version = 1
    [episodes.1]
    status = "rejected"          # or "accepted"; a rejection needs a reason
    reason = "the grasp fails"
    [episodes.0]
    boundaries = [140]           # the first frame of each subtask after the first
    target.1 = "the blue box"    # reground subtask 1 with another prompt
    note = "checked"
    # subtasks = [{ text = "...", target = "...", destination = "..." }]  replaces the decomposition

`parse` checks the form (keys, types, order); `check_episodes` checks it against the episodes it names
(lengths, subtask counts). Every error names the file, the episode and the key. `save` writes atomically
under a lock and refuses a stale write (`EditsConflict`): a concurrent save never loses another's edit.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from sam3d.annotate.subtasks.overrides import parse_subtasks
from sam3d.errors import UserError
from sam3d.schemas.fileio import atomic_write, file_lock, sha256_bytes
from sam3d.schemas.records import SubtaskSpec

VERSION = 1
EPISODE_KEYS = ("status", "reason", "subtasks", "boundaries", "target", "note")
STATUSES = ("accepted", "rejected")
MAX_SUBTASKS = 32  # more subtasks than this for one episode is an error


class EditsError(UserError, ValueError):
    """An edits file (or a review page's POST) that breaks the form; names the file, episode and key."""


class EditsConflict(UserError, RuntimeError):
    """The edits file changed since it was read: the save is refused, the other edit kept."""

    exit_code = 1


@dataclass(frozen=True)
class EpisodeEdit:
    """One episode's decisions. `targets`: subtask index -> the prompt that regrounds it."""

    status: Literal["accepted", "rejected"] | None = None
    reason: str | None = None
    subtasks: tuple[SubtaskSpec, ...] | None = None
    boundaries: tuple[int, ...] | None = None
    targets: Mapping[int, str] = field(default_factory=dict)
    note: str | None = None

    @property
    def supervision(self) -> dict[str, Any] | None:
        """What changes the episode's annotation (status and notes change none of it), or None."""
        d: dict[str, Any] = {}
        if self.subtasks is not None:
            d["subtasks"] = [s.model_dump(exclude_none=True, exclude={"kind"}) for s in self.subtasks]
        if self.boundaries is not None:
            d["boundaries"] = list(self.boundaries)
        if self.targets:
            d["target"] = {str(k): v for k, v in sorted(self.targets.items())}
        return d or None

    def digest(self) -> str:
        """sha256 of the whole entry (what a review page's save checks it is replacing)."""
        return sha256_bytes(json.dumps(self.to_table(), sort_keys=True).encode())[:16]

    def to_table(self) -> dict[str, Any]:
        """The entry as the TOML table (and the review page's JSON) holds it."""
        d: dict[str, Any] = {}
        if self.status is not None:
            d["status"] = self.status
        if self.reason is not None:
            d["reason"] = self.reason
        d |= self.supervision or {}
        if self.note is not None:
            d["note"] = self.note
        return d


@dataclass(frozen=True)
class Edits:
    episodes: dict[int, EpisodeEdit] = field(default_factory=dict)

    @property
    def rejected(self) -> list[int]:
        return sorted(e for e, ed in self.episodes.items() if ed.status == "rejected")

    def supervision(self) -> dict[int, str]:
        """Episode -> a digest of its supervision edits (episodes that have some)."""
        out = {}
        for e, ed in sorted(self.episodes.items()):
            if (s := ed.supervision) is not None:
                out[e] = sha256_bytes(json.dumps(s, sort_keys=True).encode())[:16]
        return out


def parse(text: str, where: str) -> Edits:
    """An edits file's text -> `Edits`; any deviation from the form is an `EditsError` naming `where`, the
    episode and the key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise EditsError(f"{where}: not valid TOML ({e})") from None
    unknown = sorted(set(data) - {"version", "episodes"})
    if unknown:
        raise EditsError(f"{where}: unknown key {unknown[0]!r} (the file holds version and [episodes.N])")
    if data.get("version") != VERSION:
        raise EditsError(f"{where}: version: expected {VERSION}, got {data.get('version')!r}")
    episodes = data.get("episodes", {})
    if not isinstance(episodes, dict):
        raise EditsError(f"{where}: episodes: expected tables [episodes.N]")
    out = {}
    for key, table in episodes.items():
        if not key.isdigit():
            raise EditsError(f"{where}: episodes.{key}: an episode index (a number) is expected")
        out[int(key)] = parse_episode(table, f"{where}: episode {int(key)}")
    return Edits(dict(sorted(out.items())))


def parse_episode(table: Any, at: str) -> EpisodeEdit:
    """One `[episodes.N]` table (or a POST's JSON object of the same form) -> `EpisodeEdit`."""
    if not isinstance(table, dict):
        raise EditsError(f"{at}: expected a table of {', '.join(EPISODE_KEYS)}")
    unknown = sorted(set(table) - set(EPISODE_KEYS))
    if unknown:
        raise EditsError(f"{at}: unknown key {unknown[0]!r} (known: {', '.join(EPISODE_KEYS)})")
    status = table.get("status")
    if status is not None and status not in STATUSES:
        raise EditsError(f"{at}: status: {status!r}, expected one of {', '.join(STATUSES)}")
    reason, note = (_text(table, k, at) for k in ("reason", "note"))
    if status == "rejected" and not reason:
        raise EditsError(f"{at}: reason: a rejected episode needs a reason")
    subtasks = None
    if "subtasks" in table:
        subtasks = parse_subtasks(table["subtasks"], f"{at}: subtasks", EditsError)
        if len(subtasks) > MAX_SUBTASKS:
            raise EditsError(f"{at}: subtasks: {len(subtasks)} subtasks, at most {MAX_SUBTASKS}")
    boundaries = None
    if "boundaries" in table:
        b = table["boundaries"]
        if not isinstance(b, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in b):
            raise EditsError(f"{at}: boundaries: expected a list of frame indices, got {b!r}")
        for i in range(1, len(b)):
            if b[i] <= b[i - 1]:
                raise EditsError(f"{at}: boundaries[{i}]: {b[i]} is not after {b[i - 1]} (out of order)")
        boundaries = tuple(b)
    targets: dict[int, str] = {}
    raw = table.get("target", {})
    if not isinstance(raw, dict):
        raise EditsError(f'{at}: target: expected target.<subtask index> = "text"')
    for k, v in raw.items():
        if not str(k).isdigit():
            raise EditsError(f"{at}: target.{k}: the key is a subtask index (0, 1, ...)")
        if not isinstance(v, str) or not v.strip():
            raise EditsError(f"{at}: target.{k}: expected a non-empty prompt")
        targets[int(k)] = " ".join(v.split())
    return EpisodeEdit(status, reason, subtasks, boundaries, dict(sorted(targets.items())), note)


def _text(table: dict, key: str, at: str) -> str | None:
    v = table.get(key)
    if v is not None and not isinstance(v, str):
        raise EditsError(f"{at}: {key}: expected a string")
    return v.strip() or None if v is not None else None


def check_episodes(edits: Edits, lengths: Mapping[int, int], counts: Mapping[int, int], where: str) -> None:
    """The edits against the episodes: each named episode is one of `lengths` (episode -> frames); with
    `counts` (episode -> subtasks before the edit) the boundaries and targets fit its subtasks."""
    for e, ed in edits.episodes.items():
        at = f"{where}: episode {e}"
        if e not in lengths:
            have = ", ".join(map(str, sorted(lengths)[:20]))
            raise EditsError(f"{at}: unknown episode (the store's episodes: {have})")
        n_frames = lengths[e]
        n = len(ed.subtasks) if ed.subtasks is not None else counts.get(e)
        if ed.subtasks is not None and len(ed.subtasks) > n_frames:
            raise EditsError(f"{at}: subtasks: {len(ed.subtasks)} subtasks for {n_frames} frames (too many)")
        if ed.boundaries is not None:
            for i, b in enumerate(ed.boundaries):
                if not 1 <= b <= n_frames - 1:
                    raise EditsError(
                        f"{at}: boundaries[{i}]: frame {b} out of range (1..{n_frames - 1}: the episode has "
                        f"{n_frames} frames)"
                    )
            if n is not None and len(ed.boundaries) != n - 1:
                raise EditsError(
                    f"{at}: boundaries: {len(ed.boundaries)} given for {n} subtasks (expected {n - 1}; "
                    "give subtasks = [...] to change how many there are)"
                )
        for k in ed.targets:
            if n is not None and k >= n:
                raise EditsError(f"{at}: target.{k}: the episode has {n} subtasks (0..{n - 1})")


def load(path: str | Path) -> tuple[Edits, bytes]:
    """(the edits, the file's bytes: what its sha256 is taken of)."""
    path = Path(path)
    if not path.is_file():
        raise EditsError(f"--edits {path}: no such file")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise EditsError(f"--edits {path}: not UTF-8 text") from None
    return parse(text, f"--edits {path}"), data


def dumps(edits: Edits) -> str:
    """The edits as TOML, in the documented form (episodes in index order)."""
    lines = [f"version = {VERSION}"]
    for e, ed in sorted(edits.episodes.items()):
        table = ed.to_table()
        if not table:
            continue
        lines += ["", f"[episodes.{e}]"]
        for k, v in table.items():
            if k == "target":
                lines += [f"target.{i} = {_toml(t)}" for i, t in v.items()]
            elif k == "subtasks":
                items = ", ".join(
                    "{ " + ", ".join(f"{a} = {_toml(b)}" for a, b in s.items()) + " }" for s in v
                )
                lines.append(f"subtasks = [{items}]")
            else:
                lines.append(f"{k} = {_toml(v)}")
    return "\n".join(lines) + "\n"


def _toml(v: Any) -> str:
    # JSON's string and integer-list syntax is TOML's (basic strings use the same escapes).
    return json.dumps(v, ensure_ascii=False)


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    with file_lock(path.parent / f".{path.name}.lock"):
        yield


def read_current(path: Path) -> tuple[Edits, str]:
    """(the edits, the sha256 of the file) of `path`; an absent file is empty edits, etag ''."""
    if not path.exists():
        return Edits(), ""
    edits, data = load(path)
    return edits, sha256_bytes(data)


def save_episode(path: str | Path, episode: int, edit: EpisodeEdit, expected: str | None) -> str:
    """Replace one episode's entry, keeping every other's as the file has it now; -> the file's new
    sha256. `expected`: the digest of the entry the caller read (`EpisodeEdit.digest`); another value in
    the file now is `EditsConflict` (someone else changed this episode), and nothing is written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _locked(path):
        current, _ = read_current(path)
        now = current.episodes.get(episode, EpisodeEdit())
        if expected is not None and now.digest() != expected:
            raise EditsConflict(
                f"{path}: episode {episode} was changed by another save since this page read it; "
                "reload to see it"
            )
        episodes = dict(current.episodes)
        if edit.to_table():
            episodes[episode] = edit
        else:
            episodes.pop(episode, None)
        data = dumps(Edits(dict(sorted(episodes.items())))).encode()
        atomic_write(path, data)
        return sha256_bytes(data)
