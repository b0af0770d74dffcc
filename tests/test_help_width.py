"""`sam3d --help` and every subcommand's `--help` at an 80-column terminal: no command or option name is
wrapped or cut (the help table of a narrow terminal folds long cells; a folded `--mapping-out` cannot be
copied or found)."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from sam3d.cli import COMMANDS, app

WIDTH = "80"


def _is_group(cmd) -> bool:
    return hasattr(cmd, "list_commands")  # typer's groups (typer vendors its own click)


def _subcommands(cmd) -> list[str]:
    return cmd.list_commands(None)


def _commands() -> list[tuple[list[str], object]]:
    """Every command path under the root (groups and their subcommands), loaded the way `sam3d` loads them."""
    root = typer.main.get_command(app)
    out = [([], root)]
    stack = [([name], root.get_command(None, name)) for name in sorted(COMMANDS)]
    while stack:
        path, cmd = stack.pop(0)
        out.append((path, cmd))
        if _is_group(cmd):
            stack += [([*path, n], cmd.get_command(None, n)) for n in _subcommands(cmd)]
    return out


COMMAND_PATHS = _commands()


def _whole(name: str, text: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", text) is not None


@pytest.mark.parametrize("path, cmd", COMMAND_PATHS, ids=[" ".join(p) or "sam3d" for p, _ in COMMAND_PATHS])
def test_help_at_80_columns_wraps_no_name(path, cmd):
    r = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": WIDTH, "TERMINAL_WIDTH": WIDTH})
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert max(len(line) for line in lines) <= int(WIDTH), "help wider than the terminal"
    names = [o for p in cmd.params if not p.hidden for o in (*p.opts, *p.secondary_opts) if o.startswith("-")]
    if _is_group(cmd):
        names += _subcommands(cmd)
    broken = [n for n in names if not _whole(n, r.output)]
    assert not broken, f"`sam3d {' '.join(path)} --help` wraps or cuts {broken}:\n{r.output}"
