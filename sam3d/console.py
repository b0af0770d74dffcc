"""What a person sees: the one place user-facing output goes through, and where library noise goes instead.

- `say(text)`: what happened or how far it is (suppressed by `--quiet`); `result(text)`: the final
  summary (always printed); `error(text)`: `error: ...` on stderr (always printed).
- `progress(description, total, unit)`: one rich line on a terminal (description, bar, n/total, elapsed,
  eta, status) that ends with a newline, or disappears if `transient`. Off a terminal (a job's log, a
  pipe) a plain line `description: k/total unit, elapsed Xs, eta Ys, status` at most every `every`
  seconds (default `$SAM3D_PROGRESS_EVERY`, else 30) and always one at the end; never a `\\r`.
- `library_log(path)`: for the duration of a command's work, third-party logging, warnings, progress
  bars and whatever C libraries (video encoders, muxers) write to fd 1/2 go to the log file `path`
  (`<out>/<command>.log`), not to the terminal. Our own output keeps reaching the terminal: it is written
  to a duplicate of the original fd taken before the redirection.

Quiet mode (`set_quiet`) is set by the `--quiet` option every `sam3d` command has (`sam3d.cli`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import click

QUIET_HELP = "Print only errors and the final summary."
PROGRESS_EVERY_ENV = "SAM3D_PROGRESS_EVERY"
# Read by huggingface_hub (and through it transformers) and datasets when they are imported: their bars
# are noise next to ours ("Writing model shards", per-episode `map` bars).
_BAR_ENV = {"HF_HUB_DISABLE_PROGRESS_BARS": "1", "HF_DATASETS_DISABLE_PROGRESS_BARS": "1"}


class _State:
    quiet = False
    # The terminal's streams while `library_log` has fd 1/2 redirected (None: sys.stdout/sys.stderr).
    out: IO[str] | None = None
    err: IO[str] | None = None
    rich: Any = None  # the rich Console over `stdout()`, made when first needed
    rich_file: Any = None


_state = _State()


def set_quiet(quiet: bool) -> None:
    _state.quiet = bool(quiet)


def is_quiet() -> bool:
    return _state.quiet


def stdout() -> IO[str]:
    """The stream our own output goes to: the terminal (or whatever stdout was), even while fd 1 is
    redirected into a log."""
    return _state.out or sys.stdout


def stderr() -> IO[str]:
    return _state.err or sys.stderr


def is_terminal() -> bool:
    try:
        return stdout().isatty()
    except (AttributeError, ValueError):
        return False


def rich_console():
    """A rich Console over `stdout()` (one per stream, so its live displays and `say` lines share it:
    a line printed while a bar is live goes above the bar instead of into it)."""
    from rich.console import Console

    stream = stdout()
    if _state.rich is None or _state.rich_file is not stream:
        _state.rich, _state.rich_file = Console(file=stream, highlight=False), stream
    return _state.rich


def _write(stream: IO[str], text: str) -> None:
    stream.write(text + "\n")
    stream.flush()


def say(text: str) -> None:
    """A line about what happened or how far it is; nothing with --quiet."""
    if not _state.quiet:
        result(text)


def result(text: str) -> None:
    """The final summary (where the results are): printed even with --quiet."""
    if is_terminal():
        rich_console().print(text, markup=False, highlight=False, soft_wrap=True)
    else:
        _write(stdout(), text)


def error(text: str) -> None:
    """`error: TEXT` on stderr, red on a terminal; printed even with --quiet."""
    stream = stderr()
    click.secho(f"error: {text}", file=stream, fg="red")
    stream.flush()


def warn(text: str) -> None:
    """A problem the user should see (not a failure) on stderr; printed even with --quiet."""
    _write(stderr(), text)


def _seconds(s: float) -> str:
    return f"{s:.1f}s" if s < 10 else f"{s:.0f}s"


class Bar:
    """A progress bar's position; `progress` returns the kind that renders where the output goes."""

    def __init__(self, description: str, total: int | None, unit: str):
        self.description, self.total, self.unit = description, total, unit
        self.completed, self.status = 0, ""
        self.started = time.perf_counter()

    def advance(self, k: int = 1) -> None:
        self.update(completed=self.completed + k)

    def update(self, completed: int | None = None, status: str | None = None, total: int | None = None):
        """Set the absolute position, the trailing status text and/or the total (known late)."""
        if completed is not None:
            self.completed = completed
        if status is not None:
            self.status = status
        if total is not None:
            self.total = total
        self._changed()

    def line(self) -> str:
        """`description: k/total unit, elapsed Xs, eta Ys, status`."""
        elapsed = time.perf_counter() - self.started
        count = f"{self.completed}/{self.total}" if self.total is not None else f"{self.completed}"
        parts = [f"{count} {self.unit}", f"elapsed {_seconds(elapsed)}"]
        if self.total and 0 < self.completed < self.total:
            parts.append(f"eta {_seconds(elapsed / self.completed * (self.total - self.completed))}")
        if self.status:
            parts.append(self.status)
        return f"{self.description}: " + ", ".join(parts)

    def _changed(self) -> None:
        pass

    def _close(self) -> None:
        pass


class _PlainBar(Bar):
    """Off a terminal: one full line at most every `every` seconds, and one at the end."""

    def __init__(self, description, total, unit, every: float):
        super().__init__(description, total, unit)
        self.every, self._printed = every, self.started

    def _changed(self) -> None:
        now = time.perf_counter()
        if now - self._printed >= self.every:
            self._printed = now
            _write(stdout(), self.line())

    def _close(self) -> None:
        _write(stdout(), self.line())


class _RichBar(Bar):
    """On a terminal: one rich line that ends with a newline (or goes, if transient)."""

    def __init__(self, description, total, unit, transient: bool):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        super().__init__(description, total, unit)
        count = "{task.completed}/{task.total} " if total is not None else "{task.completed} "
        self._count = TextColumn(count + unit)
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            self._count,
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[status]}"),
            console=rich_console(),
            transient=transient,
            # Library output is not ours to place: it goes where it would have gone (the log), not above.
            redirect_stdout=False,
            redirect_stderr=False,
        )
        self._task = self._progress.add_task(description, total=total, status="")
        self._progress.start()

    def _changed(self) -> None:
        if self.total is not None:
            self._count.text_format = "{task.completed}/{task.total} " + self.unit
        self._progress.update(self._task, completed=self.completed, total=self.total, status=self.status)

    def _close(self) -> None:
        self._changed()
        self._progress.stop()


def _every() -> float:
    try:
        return float(os.environ.get(PROGRESS_EVERY_ENV, "30"))
    except ValueError:
        return 30.0


@contextlib.contextmanager
def progress(
    description: str,
    total: int | None = None,
    unit: str = "item",
    transient: bool = False,
    every: float | None = None,
) -> Iterator[Bar]:
    """A progress bar for the block: `bar.advance()`, `bar.update(completed=k, status=...)`."""
    if _state.quiet:
        bar = Bar(description, total, unit)
    elif is_terminal():
        bar = _RichBar(description, total, unit, transient)
    else:
        bar = _PlainBar(description, total, unit, _every() if every is None else every)
    try:
        yield bar
    finally:
        bar._close()


def _fd_stream(fd: int) -> IO[str]:
    return io.TextIOWrapper(
        os.fdopen(fd, "wb", buffering=0),
        encoding="utf-8",
        errors="replace",
        line_buffering=True,
        write_through=True,
    )


def _flush_c_stdio() -> None:
    """Flush C stdio buffers (an encoder's fprintf to a pipe is block-buffered) into the log before
    fd 1/2 are restored, so that nothing written during the work lands on the terminal afterwards."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


def _quiet_libraries() -> contextlib.ExitStack:
    """Progress bars of huggingface_hub / transformers / datasets off, PyAV's FFmpeg logging at errors."""
    stack = contextlib.ExitStack()
    old_env = {k: os.environ.get(k) for k in _BAR_ENV}
    os.environ.update(_BAR_ENV)

    def restore_env():
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    stack.callback(restore_env)
    # Modules already imported read the environment too early: tell them directly.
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
    if "datasets" in sys.modules:
        from datasets.utils import logging as ds_logging

        if ds_logging.is_progress_bar_enabled():
            ds_logging.disable_progress_bar()
            stack.callback(ds_logging.enable_progress_bar)
    return stack


class _Active:
    depth = 0


@contextlib.contextmanager
def library_log(path: str | os.PathLike | None) -> Iterator[Path | None]:
    """Send library noise to the log file `path` for the duration of the block (None: discard it).

    Third-party logging (a handler on the root logger) and warnings (`logging.captureWarnings`), their
    progress bars (turned off), and everything written to fd 1/2 by C code (SVT-AV1's banner, the mp4
    muxer) or by Python code that is not ours go to the log. `say`/`result`/`error` keep writing to the
    terminal through duplicates of the original fds.

    A folder that does not exist yet (the command creates it) gets the log at the end: until then it is
    an unnamed temporary file, also when the folder is replaced during the work. Nested calls log into
    the outermost one's file."""
    if _Active.depth:
        _Active.depth += 1
        try:
            yield Path(path) if path is not None else None
        finally:
            _Active.depth -= 1
        return
    target = Path(path) if path is not None else None
    if target is not None and target.parent.is_dir():
        log = open(target, "a+", encoding="utf-8", errors="replace")  # noqa: SIM115 - closed below
    else:
        log = tempfile.TemporaryFile("w+", encoding="utf-8", errors="replace")  # noqa: SIM115
    saved = (_state.out, _state.err)
    redirected: list[tuple[int, int]] = []  # (fd, its saved duplicate)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    # Our streams: a duplicate of the original fd where sys.stdout/sys.stderr write to fd 1/2 (a real
    # terminal or pipe), else the stream itself (a test's capture never writes to fd 1/2).
    for fd, name in ((1, "out"), (2, "err")):
        stream = getattr(sys, "stdout" if fd == 1 else "stderr")
        try:
            writes_fd = stream.fileno() == fd
        except (AttributeError, ValueError, io.UnsupportedOperation):
            writes_fd = False
        setattr(_state, name, _fd_stream(os.dup(fd)) if writes_fd else stream)
    for fd in (1, 2):
        try:
            saved_fd = os.dup(fd)
        except OSError:
            continue
        os.dup2(log.fileno(), fd)
        redirected.append((fd, saved_fd))
    handler = logging.StreamHandler(log)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    captured = logging._warnings_showwarning is not None  # already captured by someone else
    logging.captureWarnings(True)
    _Active.depth = 1
    try:
        with _quiet_libraries():
            yield target
    finally:
        _Active.depth = 0
        logging.captureWarnings(captured)
        root.removeHandler(handler)
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        _flush_c_stdio()
        for fd, saved_fd in redirected:
            os.dup2(saved_fd, fd)
            os.close(saved_fd)
        for name in ("out", "err"):
            stream = getattr(_state, name)
            if stream is not sys.stdout and stream is not sys.stderr:
                with contextlib.suppress(Exception):
                    stream.close()
        _state.out, _state.err = saved
        log.flush()
        _keep(log, target)
        log.close()


def _keep(log: IO[str], target: Path | None) -> None:
    """Write what `log` holds to `target` where it is not already that file and its folder exists."""
    if target is None or not target.parent.is_dir():
        return
    try:
        same = os.path.samestat(os.fstat(log.fileno()), target.stat())
    except OSError:
        same = False
    if same:
        return
    log.seek(0)
    with open(target, "a", encoding="utf-8", errors="replace") as f:
        f.write(log.read())
