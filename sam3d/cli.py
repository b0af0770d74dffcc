"""The `sam3d` command line: one root Typer app whose subcommands load lazily.

Each stage registers its commands in `COMMANDS` by module path, so `sam3d train` never imports
annotation code (no teacher, detector or LLM) and `sam3d --help` stays fast.
"""

from __future__ import annotations

import functools
import importlib

import click
import typer
from typer.core import TyperGroup

from sam3d import console, library_output, shell

# name -> (module, attribute, short help). The attribute is a typer.Typer app (a command group or a
# single command) or a click command.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "schema": ("sam3d.schemas.cli", "schema_app", "Export the store contract as JSON Schema."),
    "verify": ("sam3d.schemas.cli", "verify_app", "Check a feature store against the contract (exit 0/3/1)."),
    "annotate": (
        "sam3d.annotate.cli",
        "app",
        "Annotate a dataset into a feature store (resumable; runs verify at the end).",
    ),
    "inspect": (
        "sam3d.annotate.report.cli",
        "app",
        "Render masks, boxes, token grids and subtasks of a store; HTML report.",
    ),
    "review": (
        "sam3d.annotate.review.cli",
        "app",
        "Review and correct a store's supervision in a browser; writes an edits file.",
    ),
    "train": (
        "sam3d.train.cli",
        "train_app",
        "Train pi0 with the cached object-centric alignment loss (pi0_align).",
    ),
    "export": (
        "sam3d.train.cli",
        "export_app",
        "Write a plain lerobot pi0 checkpoint from a pi0_align one (projector dropped).",
    ),
    "eval": (
        "sam3d.train.eval.cli",
        "eval_app",
        "Evaluate a policy in LIBERO or CALVIN under the paper's protocols.",
    ),
    "probe": (
        "sam3d.train.eval.cli",
        "probe_app",
        "Frozen-representation probe of layer-m features vs the cached targets.",
    ),
    "subtasks": (
        "sam3d.annotate.subtasks.cli",
        "subtasks_app",
        "Split an instruction into subtasks with targets.",
    ),
    "ingest": (
        "sam3d.annotate.ingest.cli",
        "ingest_app",
        "Inspect bags/MCAP/LeRobot/CALVIN; convert bags and MCAP to LeRobot v3.",
    ),
    "teacher": (
        "sam3d.annotate.teacher.cli",
        "app",
        "SAM 3D teacher weights: convert ss_generator.ckpt, make a random one, inspect.",
    ),
}


class LazyGroup(TyperGroup):
    """A click group that imports a subcommand's module only when that subcommand is needed."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module, attr, short_help = COMMANDS[cmd_name]
        obj = getattr(importlib.import_module(module), attr)
        cmd = typer.main.get_command(obj) if isinstance(obj, typer.Typer) else obj
        cmd.name = cmd_name
        # Shell completion is offered once, by the root, not by every subcommand.
        cmd.params = [p for p in cmd.params if p.name not in ("install_completion", "show_completion")]
        cmd.short_help = cmd.short_help or short_help
        _plain_help(cmd)
        _add_quiet(cmd)
        return cmd


def _add_quiet(cmd: click.Command) -> None:
    """Give every leaf command `--quiet` (the console's quiet mode for the duration of the command) and
    `--debug`: options written once, here, instead of in each command. A command with its own `quiet`
    option (`sam3d verify`) keeps it, and it sets the console's quiet mode too. An unexpected exception
    in any command is one line naming the log file with its traceback, exit 1 (`shell.bug_exit`);
    `--debug` lets it through with its traceback."""
    if hasattr(cmd, "commands"):  # a group (Typer's own click classes: not `click.Group`)
        for sub_name, sub in cmd.commands.items():
            sub._sam3d_path = f"{_command_path(cmd)} {sub_name}"
            _add_quiet(sub)
        return
    if cmd.callback is None or getattr(cmd.callback, "_sam3d_quiet", False):
        return
    own = any(p.name == "quiet" for p in cmd.params)
    if not own:
        cmd.params.append(_flag_option("quiet", console.QUIET_HELP))
    cmd.params.append(_flag_option("debug", DEBUG_HELP))
    callback = cmd.callback
    name = _command_path(cmd)

    def quiet_callback(*args, **kwargs):
        quiet = kwargs["quiet"] if own else kwargs.pop("quiet", False)
        debug = kwargs.pop("debug", False)
        console.set_quiet(quiet)
        try:
            return callback(*args, **kwargs)
        except Exception as e:
            # No traceback reaches a user: an unexpected error is one line and a log file (--debug: raise).
            if debug or not library_output.is_bug(e):
                raise
            raise shell.bug_exit(e, name) from None
        finally:
            console.set_quiet(False)

    quiet_callback._sam3d_quiet = True  # type: ignore[attr-defined]
    functools.update_wrapper(quiet_callback, callback)
    cmd.callback = quiet_callback


DEBUG_HELP = "Show the traceback of an unexpected error (without it: one line and the log file holding it)."


def _flag_option(name: str, help: str):
    """A fresh `--NAME` flag, made by Typer (whose vendored click classes a command's options must be)."""
    probe = typer.Typer()

    @probe.command()
    def _probe(flag: bool = typer.Option(False, f"--{name}", help=help)) -> None: ...

    option = next(iter(typer.main.get_command(probe).params))
    option.name = name
    return option


def _command_path(cmd: click.Command) -> str:
    return getattr(cmd, "_sam3d_path", None) or cmd.name or "command"


def _plain_help(cmd: click.Command) -> None:
    """Click's own help layout for `cmd` and its subcommands, instead of Typer's rich panels: at 80 columns
    the panels fold long option names over two lines (`--gradient-checkpoin` / `ting`), while click puts a
    long name on a line of its own and never breaks it."""
    if hasattr(cmd, "rich_markup_mode"):
        cmd.rich_markup_mode = None
    for sub in getattr(cmd, "commands", {}).values():
        _plain_help(sub)


app = typer.Typer(
    cls=LazyGroup,
    help="sam3d: SAM3D-guided object-centric representation alignment for pi0.\n\n"
    "Stage one, `sam3d annotate`, turns raw episodes into a feature store; stage two, `sam3d train`, "
    "trains lerobot's pi0 against the cached targets.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,  # the same plain layout as every subcommand's help (see `_plain_help`)
    context_settings={"help_option_names": ["-h", "--help"]},
)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", help="Print the sam3d-vla version and exit.", is_eager=True
    ),
) -> None:
    if version:
        from importlib.metadata import version as _v

        typer.echo(f"sam3d-vla {_v('sam3d-vla')}")
        raise typer.Exit()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
