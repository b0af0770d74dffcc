"""The CLI core every command shares: one way to fail, one mapping from error to exit code, the options
several commands take, and a config built from a command's options.

A command is only a shell (docs/development.md, "Code style"): its options are named as the fields of
the frozen config they set and take their defaults from it, so an option's name, default and help are
each written once; the command builds the config with `config_from` and calls a pure `run`, inside
`user_errors()`.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from sam3d.errors import EXIT_BAD_INPUT, exit_code_of


def fail(message_or_error: str | BaseException, code: int | None = None) -> typer.Exit:
    """Print `error: MESSAGE` on stderr (red on a terminal; also with --quiet, and on the terminal while
    library output goes to a log) and return the `typer.Exit` to raise: `code`, else the error's own exit
    code, else 2 (bad input)."""
    from sam3d import console

    if code is None:
        code = exit_code_of(message_or_error) if isinstance(message_or_error, BaseException) else None
    console.error(str(message_or_error))
    return typer.Exit(EXIT_BAD_INPUT if code is None else code)


def bug_exit(error: BaseException, command: str) -> typer.Exit:
    """An unexpected exception as one line (what failed, where) naming the log file that holds its
    traceback (and the library output before it); exit 1. `--debug` shows the traceback instead."""
    import traceback

    from sam3d import console
    from sam3d.errors import EXIT_FAILED
    from sam3d.library_output import crash_log_of

    frames = traceback.extract_tb(error.__traceback__)
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name}" if frames else ""
    text = " ".join(str(error).split())
    what = f"{type(error).__name__}: {text[:200]}" if text else type(error).__name__
    trace = "".join(traceback.format_exception(error))
    try:
        path = crash_log_of(error)
        with open(path, "a", encoding="utf-8") as f:
            f.write(f"sam3d {command}: unexpected error\n{trace}")
        logged = f"; the traceback is in {path}"
    except OSError as e:  # no writable cache folder: the traceback goes to stderr after all
        console.warn(trace)
        logged = f" (no log written: {e})"
    console.error(f"sam3d {command} failed unexpectedly: {what}{where}{logged} (--debug shows it)")
    return typer.Exit(EXIT_FAILED)


@contextmanager
def user_errors(*bad_input: type[BaseException]) -> Iterator[None]:
    """Turn a `UserError` into its message and exit code, and each of `bad_input` (builtin errors a
    command documents as bad input, e.g. a config's ValueError) into exit 2. Anything else is a bug and
    keeps its traceback."""
    from sam3d.errors import UserError

    try:
        yield
    except (UserError, *bad_input) as e:
        raise fail(e) from None


def config_from(cls: type, options: Mapping[str, Any], *, ignore: tuple[str, ...] = (), **changes: Any):
    """`cls(...)` from a command's options (its `locals()`), each named as the field it sets; `changes`
    are the fields the command converts itself, `ignore` the options that set no field."""
    fields = {f.name for f in dataclasses.fields(cls)}
    stray = set(options) - fields - set(changes) - set(ignore)
    if stray:  # an option that sets nothing is a typo in the command, not the user's mistake
        raise TypeError(f"{cls.__name__} has no field for option(s) {sorted(stray)}")
    return cls(**{k: v for k, v in options.items() if k in fields and k not in changes}, **changes)


def command_from(
    cls: type,
    params: Mapping[str, str | Any],
    *,
    types: Mapping[str, Any] | None = None,
    defaults: Mapping[str, Any] | None = None,
) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Give a command `def cmd(**options)` one parameter per entry of `params`, in order: the type and
    default of the field of `cls` of that name (`types` / `defaults` for an option the command converts
    itself, e.g. text parsed into a range), and its help (a str: an option of that help text, named after
    the field; else the `typer.Option` / `typer.Argument` to use). A field without a default is required.
    So an option is its field: name, type and default are written once, in the config."""
    hints = typing.get_type_hints(cls)
    field_defaults = {
        f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING
    }
    types, defaults = types or {}, defaults or {}

    def wrap(func: Callable[..., None]) -> Callable[..., None]:
        signature = []
        for name, info in params.items():
            info = typer.Option(help=info) if isinstance(info, str) else info
            default = defaults.get(name, field_defaults.get(name, inspect.Parameter.empty))
            annotation = Annotated[types.get(name, hints.get(name)), info]
            # Keyword-only: a required option may follow optional ones (Typer calls with keywords).
            signature.append(
                inspect.Parameter(
                    name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation
                )
            )
        func.__signature__ = inspect.Signature(signature, return_annotation=None)
        func.__annotations__ = {p.name: p.annotation for p in signature}
        return func

    return wrap


def cache_help(sub: str) -> str:
    """Where `sam3d.schemas.fileio.cache_root() / sub` is, for help texts."""
    return f"$SAM3D_CACHE/{sub}, else $XDG_CACHE_HOME/sam3d/{sub}, else ~/.cache/sam3d/{sub}"


# Options several commands take (the default stays at each command: the field of its own config).
DEVICE_HELP = "Torch device: auto (the CUDA GPU when torch sees one, else the CPU), cpu, cuda, cuda:1 ..."
Device = Annotated[str, typer.Option("--device", help=DEVICE_HELP)]
