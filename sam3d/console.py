"""What a person sees: the one place user-facing output goes through, and where library noise goes instead.

- `say(text)`: what happened or how far it is (suppressed by `--quiet`); `result(text)`: the final
  summary (always printed); `error(text)`: `error: ...` on stderr (always printed).
- `progress(description, total, unit)`: one rich line on a terminal (description, bar, n/total, elapsed,
  eta, status) that ends with a newline, or disappears if `transient`. Off a terminal (a job's log, a
  pipe) a plain line `description: k/total unit, elapsed Xs, eta Ys, status` at most every `every`
  seconds (default `$SAM3D_PROGRESS_EVERY`, else 30) and always one at the end; never a `\\r`.
- `library_log(path)`: for the duration of a command's work, third-party logging, warnings, progress
  bars and whatever C libraries (video encoders, muxers) write to fd 1/2 go to the log file `path`
  (`<out>/<command>.log`), not to the terminal (`sam3d.library_output`). Our own output keeps reaching
  the terminal: it is written to a duplicate of the original fd taken before the redirection.

Quiet mode (`set_quiet`) is set by the `--quiet` option every `sam3d` command has (`sam3d.cli`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from typing import IO, Any

import click

QUIET_HELP = "Print only errors and the final summary."
PROGRESS_EVERY_ENV = "SAM3D_PROGRESS_EVERY"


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
        rich_console().print(text, markup=False, highlight=False, emoji=False, soft_wrap=True)
    else:
        _write(stdout(), text)


def error(text: str) -> None:
    """`error: TEXT` on stderr, red on a terminal; printed even with --quiet."""
    stream = stderr()
    click.secho(f"error: {text}", file=stream, fg="red")
    stream.flush()


def warn(text: str) -> None:
    """A line on stderr, printed even with --quiet: a problem that is not a failure, or a message beside a
    result that stdout carries alone (a report, JSON)."""
    _write(stderr(), text)


def _seconds(s: float) -> str:
    return f"{s:.1f}s" if s < 10 else f"{s:.0f}s"


class Bar:
    """A progress bar's position; `progress` returns the kind that renders where the output goes."""

    def __init__(self, description: str, total: int | None, unit: str, initial: int = 0):
        self.description, self.total, self.unit = description, total, unit
        # `initial`: done before this run (a resume); the eta counts only this run's pace.
        self.completed, self.initial, self.status = initial, initial, ""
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
        done = self.completed - self.initial
        if self.total and done > 0 and self.completed < self.total:
            parts.append(f"eta {_seconds(elapsed / done * (self.total - self.completed))}")
        if self.status:
            parts.append(self.status)
        return f"{self.description}: " + ", ".join(parts)

    def _changed(self) -> None:
        pass

    def _close(self) -> None:
        pass


class _PlainBar(Bar):
    """Off a terminal: one full line at most every `every` seconds, and one at the end."""

    def __init__(self, description, total, unit, initial, every: float):
        super().__init__(description, total, unit, initial)
        self.every, self._printed = every, self.started
        self._shown: tuple | None = None  # the (count, status) of the last line printed

    def _print(self) -> None:
        self._printed, self._shown = time.perf_counter(), (self.completed, self.status)
        _write(stdout(), self.line())

    def _changed(self) -> None:
        if time.perf_counter() - self._printed >= self.every:
            self._print()

    def _close(self) -> None:
        if self._shown != (self.completed, self.status):  # the last line, unless it was just printed
            self._print()


class _RichBar(Bar):
    """On a terminal: one rich line that ends with a newline (or goes, if transient)."""

    def __init__(self, description, total, unit, initial, transient: bool):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        super().__init__(description, total, unit, initial)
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
        self._task = self._progress.add_task(description, total=total, completed=initial, status="")
        self._progress.start()

    def _changed(self) -> None:
        if self.total is not None:
            self._count.text_format = "{task.completed}/{task.total} " + self.unit
        self._progress.update(self._task, completed=self.completed, total=self.total, status=self.status)

    def _close(self) -> None:
        self._changed()
        self._progress.stop()


def progress_every() -> float:
    """Seconds between plain progress lines: `$SAM3D_PROGRESS_EVERY`, else 30."""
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
    initial: int = 0,
    enabled: bool = True,
) -> Iterator[Bar]:
    """A progress bar for the block: `bar.advance()`, `bar.update(completed=k, status=...)`. `initial`:
    the count already done (a resumed run); `enabled=False` (a command's --no-progress): shows nothing,
    as --quiet does."""
    if _state.quiet or not enabled:
        bar = Bar(description, total, unit, initial)
    elif is_terminal():
        bar = _RichBar(description, total, unit, initial, transient)
    else:
        every = progress_every() if every is None else every
        bar = _PlainBar(description, total, unit, initial, every)
    try:
        yield bar
    finally:
        bar._close()


def library_log(path: str | os.PathLike | None):
    """Send library noise to the log file `path` for the duration of the block (None: discard it); see
    `sam3d.library_output.library_log`."""
    from sam3d.library_output import library_log as _library_log

    return _library_log(path)


def use_streams(out: IO[str] | None, err: IO[str] | None) -> tuple[IO[str] | None, IO[str] | None]:
    """Write our own output to `out`/`err` (None: sys.stdout/sys.stderr); returns the previous pair."""
    previous = (_state.out, _state.err)
    _state.out, _state.err = out, err
    return previous
