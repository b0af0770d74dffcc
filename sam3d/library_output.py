"""Where library output goes: into a command's log file, never onto the terminal.

What `make demo` used to print among our lines: SVT-AV1's banner (`Svt[info]: ...`) and the mp4 muxer's
lines (C code writing to fd 1/2 while PyAV / lerobot encode videos), the "Writing model shards" bars of
transformers' `save_pretrained`, datasets' `Map` bars and third-party warnings. `library_log` sends all
of it to `<out>/<command>.log`; `sam3d.console` keeps writing our own lines to the terminal.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from sam3d import console

# Read by huggingface_hub (and through it transformers) when it is imported: "Writing model shards".
# (datasets has its own variable, but lerobot turns datasets' bars back on itself, and datasets warns
# when that is refused: its bars go to the log with the rest.)
_BAR_ENV = {"HF_HUB_DISABLE_PROGRESS_BARS": "1"}


@contextlib.contextmanager
def quiet_encoders() -> Iterator[None]:
    """FFmpeg's per-encoder statistics and datasets' per-episode progress bars off while encoding (a
    command draws its own progress line); both are restored afterwards."""
    import av.logging
    from datasets.utils import logging as ds_logging

    level, bars = av.logging.get_level(), ds_logging.is_progress_bar_enabled()
    av.logging.set_level(av.logging.ERROR)
    # lerobot restores FFmpeg's own stderr logger after each video; its threshold is set here too.
    av.logging.set_libav_level(av.logging.ERROR)
    ds_logging.disable_progress_bar()
    try:
        yield
    finally:
        av.logging.set_level(level)
        av.logging.set_libav_level(av.logging.INFO)  # FFmpeg's default
        if bars:
            ds_logging.enable_progress_bar()


def _quiet_libraries() -> contextlib.ExitStack:
    """The progress bars of huggingface_hub and transformers off; undone when the stack closes."""
    stack = contextlib.ExitStack()
    old_env = {k: os.environ.get(k) for k in _BAR_ENV}
    os.environ.update(_BAR_ENV)

    def restore_env() -> None:
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    stack.callback(restore_env)
    # Modules imported already have read the environment: tell them directly.
    if "huggingface_hub" in sys.modules:
        from huggingface_hub import utils as hub_utils

        if not hub_utils.are_progress_bars_disabled():
            hub_utils.disable_progress_bars()
            stack.callback(hub_utils.enable_progress_bars)
    if "transformers" in sys.modules:
        from transformers.utils import logging as hf_logging

        if hf_logging.is_progress_bar_enabled():
            hf_logging.disable_progress_bar()
            stack.callback(hf_logging.enable_progress_bar)
    return stack


def _fd_stream(fd: int) -> IO[str]:
    raw = os.fdopen(fd, "wb", buffering=0)
    return io.TextIOWrapper(raw, encoding="utf-8", errors="replace", line_buffering=True, write_through=True)


def _flush_c_stdio() -> None:
    """Flush C stdio buffers (an encoder's fprintf to a pipe is block-buffered) into the log before fd 1/2
    are restored, so nothing written during the work reaches the terminal afterwards."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


class _Active:
    depth = 0


@contextlib.contextmanager
def library_log(path: str | os.PathLike | None) -> Iterator[Path | None]:
    """Send library noise to the log file `path` for the duration of the block (None: discard it).

    Third-party logging (a handler on the root logger) and warnings (`logging.captureWarnings`) go to the
    log, huggingface_hub's and transformers' progress bars are turned off, and whatever else is written
    to fd 1/2 (by C code such as SVT-AV1 and the mp4 muxer, or by Python code that is not ours) lands in
    the log too. `console.say`/`result`/`error` keep writing to the terminal, through duplicates of the
    original fds.

    Until the block ends the log is an unnamed temporary file; then it is appended to `path` if the
    folder is there (a command creates or replaces its output folder during the work) and the block did
    not stop on bad input: a command that exits 2 leaves its output folder as it found it (or absent).
    Nested calls log into the outermost one's file."""
    if _Active.depth:
        _Active.depth += 1
        try:
            yield Path(path) if path is not None else None
        finally:
            _Active.depth -= 1
        return
    target = Path(path) if path is not None else None
    log = tempfile.TemporaryFile("w+", encoding="utf-8", errors="replace")  # noqa: SIM115 - closed below
    _flush_python()
    # Our streams: a duplicate of the original fd where sys.stdout/sys.stderr write to fd 1/2 (a real
    # terminal or pipe), else the stream itself (a test's capture, which never writes to fd 1/2).
    ours = [_fd_stream(os.dup(fd)) if _writes_fd(stream, fd) else stream for fd, stream in _std()]
    previous = console.use_streams(*ours)
    redirected: list[tuple[int, int]] = []  # (fd, its saved duplicate)
    for fd in (1, 2):
        try:
            saved = os.dup(fd)
        except OSError:  # closed (a daemon): nothing to redirect
            continue
        os.dup2(log.fileno(), fd)
        redirected.append((fd, saved))
    handler = logging.StreamHandler(log)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    captured = logging._warnings_showwarning is not None  # captured already by someone else
    logging.captureWarnings(True)
    _Active.depth = 1
    keep = False
    bug: BaseException | None = None
    try:
        with _quiet_libraries():
            yield target
        keep = True
    except BaseException as e:
        keep = _keeps_log(e)
        bug = e if is_bug(e) else None
        raise
    finally:
        _Active.depth = 0
        logging.captureWarnings(captured)
        root.removeHandler(handler)
        _flush_python()
        _flush_c_stdio()
        for fd, saved in redirected:
            os.dup2(saved, fd)
            os.close(saved)
        console.use_streams(*previous)
        for stream, (_, std) in zip(ours, _std(), strict=True):
            if stream is not std:
                with contextlib.suppress(Exception):
                    stream.close()
        log.flush()
        if keep and target is not None and target.parent.is_dir():
            log.seek(0)
            with open(target, "a", encoding="utf-8", errors="replace") as f:
                f.write(log.read())
        elif bug is not None:
            # A bug keeps what the libraries said before it, in the crash log the error line names (the
            # CLI core appends the traceback: sam3d.shell.bug_exit).
            with contextlib.suppress(OSError):
                path = crash_log_of(bug)
                log.seek(0)
                path.write_text("library output before the error:\n" + log.read(), encoding="utf-8")
        log.close()


def is_bug(error: BaseException) -> bool:
    """An unexpected exception: not a user error, an exit, click's own usage errors or an interrupt."""
    from sam3d.errors import UserError

    return (
        isinstance(error, Exception)
        and not isinstance(error, UserError)
        and type(error).__name__
        not in (
            "Exit",
            "Abort",
            "UsageError",
            "BadParameter",
            "NoSuchOption",
            "MissingParameter",
            "BadOptionUsage",
            "BadArgumentUsage",
        )
    )


def crash_log_of(error: BaseException) -> Path:
    """The log file of an unexpected exception (made once per exception): `logs/` under the cache root,
    named by the time and the process."""
    path = getattr(error, "_sam3d_crash_log", None)
    if path is None:
        import time

        from sam3d.schemas.fileio import cache_root

        folder = cache_root() / "logs"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"sam3d-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        with contextlib.suppress(AttributeError, TypeError):
            error._sam3d_crash_log = path  # type: ignore[attr-defined]
    return Path(path)


def _std() -> tuple[tuple[int, IO[str]], tuple[int, IO[str]]]:
    return (1, sys.stdout), (2, sys.stderr)


def _writes_fd(stream: IO[str], fd: int) -> bool:
    try:
        return stream.fileno() == fd and os.fstat(fd) is not None
    except (AttributeError, ValueError, OSError):  # io.UnsupportedOperation is both
        return False


def _flush_python() -> None:
    for stream in (sys.stdout, sys.stderr, console.stdout(), console.stderr()):
        with contextlib.suppress(Exception):
            stream.flush()


def _keeps_log(error: BaseException) -> bool:
    """Whether a block that raised `error` keeps its log: an interrupted run, or one that failed on valid
    input (exit 1: a resumable store), not bad input (exit 2, or a builtin error a command maps to it) or
    a bug."""
    from sam3d.errors import EXIT_BAD_INPUT, UserError, exit_code_of

    if isinstance(error, KeyboardInterrupt):
        return True
    if isinstance(error, SystemExit):
        return error.code in (0, None)
    if isinstance(error, UserError):
        return exit_code_of(error) != EXIT_BAD_INPUT
    if type(error).__name__ == "Exit":  # typer's / click's Exit
        return getattr(error, "exit_code", EXIT_BAD_INPUT) != EXIT_BAD_INPUT
    return False
