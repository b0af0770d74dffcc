"""The user errors of every stage and the exit codes they map to.

An error the user can fix (a bad option, input, store or checkpoint) subclasses `UserError` and carries
its exit code; a command prints its message on one line and exits with that code, with no traceback.
Anything else is a bug and keeps its traceback. This module imports nothing, so every layer (schemas,
the library code of both stages, the CLIs) can use it.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1  # the input was fine but the work failed (an episode, an LLM that gives no valid answer)
EXIT_BAD_INPUT = 2  # options, input, store, checkpoint: fix it and rerun; also click's own usage errors
EXIT_INCOMPLETE = 3  # `sam3d verify`: incomplete but consistent (resume the annotate run)
EXIT_UNAVAILABLE = 4  # an optional dependency (a simulator) is not installed; the message says how
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports SIGINT


class UserError(Exception):
    """An error the user can fix; the message says what and how. Subclasses keep their builtin bases
    too (`class StoreError(UserError, ValueError)`), so `except ValueError` still catches them."""

    exit_code: int = EXIT_BAD_INPUT


class FailedError(UserError):
    """The work failed on valid input (exit 1)."""

    exit_code = EXIT_FAILED


class UnavailableError(UserError):
    """Something the command needs is not installed here (exit 4)."""

    exit_code = EXIT_UNAVAILABLE


def exit_code_of(error: BaseException) -> int | None:
    """The exit code of a user error, None for anything else (a bug, shown with its traceback)."""
    if not isinstance(error, UserError):
        return None
    cause = error.__cause__
    # A failure caused by bad input found mid-run (a corrupt video frame, a NaN in an episode) is still
    # bad input: the cause decides.
    if error.exit_code == EXIT_FAILED and isinstance(cause, UserError):
        return cause.exit_code
    return error.exit_code
