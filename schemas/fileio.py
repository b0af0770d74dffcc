"""File I/O every stage shares: atomic writes, sha256 digests and the cache root.

One rule each, here, so that a store, a training run, an evaluation journal and a model cache all survive
a kill the same way: a reader sees either the old file or the whole new one, never a part.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"  # every temporary name ends so; `sam3d annotate` clears leftovers of a killed run


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def fsync_dir(path: str | Path) -> None:
    """A rename is durable only once its directory entry is."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; once the block has written it, fsync it and rename it onto
    `path`. On an error the temporary file is removed and `path` is untouched. The temporary name is unique
    (several workers may write the same cache entry at once) and keeps `path`'s extension before
    `TMP_SUFFIX`, so writers that pick a format by extension (matplotlib, PyAV) still can."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f"{path.suffix}{TMP_SUFFIX}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def temporary_of(name: str) -> str | None:
    """The stem of the file or folder that `name` is a temporary of, else None. Every temporary name this
    project makes is `.<stem>.<anything>` + `TMP_SUFFIX` (`atomic_path`, `atomic_dir`, `replace_dir`'s
    moved-aside folder, a conversion's partial dataset): what a killed run may leave beside its output."""
    if name.startswith(".") and name.endswith(TMP_SUFFIX) and len(name) > 1 + len(TMP_SUFFIX):
        return name[1:].split(".", 1)[0]
    return None


def remove_temporaries(root: str | Path, *, skip: tuple[str, ...] = ()) -> None:
    """Remove the temporary files and folders (`temporary_of`) under `root`, except under the top-level
    folders in `skip`. For a finished output whose writers have all stopped: a killed run's leftovers,
    never a write in flight."""
    root = Path(root)
    for parent, dirs, files in os.walk(root):
        for d in list(dirs):
            if (d in skip and Path(parent) == root) or temporary_of(d) is not None:
                dirs.remove(d)  # not walked into
                if temporary_of(d) is not None:
                    shutil.rmtree(Path(parent) / d, ignore_errors=True)
        for f in files:
            if temporary_of(f) is not None:
                (Path(parent) / f).unlink(missing_ok=True)


@contextmanager
def file_lock(lock: str | Path) -> Iterator[None]:
    """An exclusive advisory lock (`flock`) on the file `lock`, made if absent, held for the block: one
    writer at a time across processes."""
    import fcntl

    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """Write `data` (bytes, or text as UTF-8) to `path` atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = 2, **dump_kw: Any) -> None:
    """`json.dump` of `obj` to `path` atomically, with a final newline; `dump_kw` go to `json.dumps`."""
    atomic_write(path, json.dumps(obj, indent=indent, **dump_kw) + "\n")


def replace_dir(tmp: str | Path, out: str | Path) -> None:
    """Rename the finished folder `tmp` onto `out`, durably. An existing `out` is moved aside first and
    removed last, so a kill leaves the old folder or the new one at `out`, never neither half-way."""
    tmp, out = Path(tmp), Path(out)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}{TMP_SUFFIX}"
        os.replace(out, old)
    os.replace(tmp, out)
    fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def cache_root() -> Path:
    """The project's cache folder: `$SAM3D_CACHE` when set, else `$XDG_CACHE_HOME/sam3d`, else
    `~/.cache/sam3d`. Built tiny models, LLM answers and the LIBERO config live under it."""
    if explicit := os.environ.get("SAM3D_CACHE"):
        return Path(explicit)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sam3d"


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; once the block has filled it, rename it onto `path`
    (`replace_dir`). On an error it is removed, and `path` is as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent))
    try:
        yield tmp
        replace_dir(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
