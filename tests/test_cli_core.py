"""The CLI core (`sam3d.errors`, `sam3d.shell`): one user-error type carrying its exit code, one `fail`,
one mapping from error to exit code, and options whose defaults are their config's fields."""

from __future__ import annotations

import dataclasses
import importlib

import pytest
import typer
from typer.testing import CliRunner

from sam3d.errors import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_UNAVAILABLE, FailedError, UserError, exit_code_of
from sam3d.shell import config_from, fail, user_errors

# (module, class, exit code, builtin base it keeps): every user error of the project.
USER_ERRORS = [
    ("sam3d.device", "DeviceError", 2, ValueError),
    ("sam3d.schemas.store", "StoreError", 2, ValueError),
    ("sam3d.schemas.version", "IncompatibleStoreError", 2, ValueError),
    ("sam3d.annotate.pipeline.config", "ConfigError", 2, ValueError),
    ("sam3d.annotate.pipeline.plan", "PlanError", 2, ValueError),
    ("sam3d.annotate.pipeline.output", "OutputError", 2, ValueError),
    ("sam3d.annotate.pipeline.annotator", "AnnotateError", 1, RuntimeError),
    ("sam3d.annotate.ingest.base", "IngestError", 2, Exception),
    ("sam3d.annotate.grounding.models", "ModelLoadError", 2, ValueError),
    ("sam3d.annotate.teacher.weights", "TeacherError", 2, ValueError),
    ("sam3d.annotate.subtasks.config", "UsageError", 2, ValueError),
    ("sam3d.annotate.subtasks.lerobot_language", "LanguageWriteError", 2, ValueError),
    ("sam3d.annotate.subtasks.decompose", "DecompositionError", 1, RuntimeError),
    ("sam3d.annotate.subtasks.backends", "BackendError", 1, RuntimeError),
    ("sam3d.annotate.report", "InspectError", 2, ValueError),
    ("sam3d.train.store_checks", "StoreMismatchError", 2, ValueError),
    ("sam3d.train.checkpoint", "RunDirError", 2, ValueError),
    ("sam3d.train.policy.modeling_pi0_align", "WeightsMismatchError", 2, ValueError),
    ("sam3d.train.export", "ExportError", 2, ValueError),
    ("sam3d.train.run_setup", "SetupError", 2, ValueError),
    ("sam3d.train.eval.policy", "CheckpointError", 2, ValueError),
    ("sam3d.train.probe", "ProbeError", 2, ValueError),
    ("sam3d.train.eval.libero_setup", "LiberoUnavailable", 4, RuntimeError),
    ("sam3d.train.eval.calvin", "CalvinUnavailable", 4, RuntimeError),
]


@pytest.mark.parametrize("module, name, code, base", USER_ERRORS, ids=[e[1] for e in USER_ERRORS])
def test_every_user_error_carries_its_exit_code_and_keeps_its_base(module, name, code, base):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, UserError) and issubclass(cls, base)
    assert cls.exit_code == code


def test_exit_code_of_a_failure_is_its_cause_when_the_cause_is_bad_input():
    class Bad(UserError, ValueError):
        pass

    def failed_from(cause: BaseException | None) -> FailedError:
        try:
            raise FailedError("episode 3 failed") from cause
        except FailedError as e:
            return e

    assert exit_code_of(failed_from(Bad("a corrupt frame"))) == EXIT_BAD_INPUT
    assert exit_code_of(failed_from(RuntimeError("a bug"))) == EXIT_FAILED
    assert exit_code_of(failed_from(None)) == EXIT_FAILED
    assert exit_code_of(ValueError("not a user error")) is None
    assert exit_code_of(Bad("x")) == EXIT_BAD_INPUT


def _app(body) -> typer.Typer:
    app = typer.Typer()

    @app.command()
    def cmd() -> None:
        body()

    return app


def test_fail_and_user_errors_print_one_line_and_exit_with_the_code():
    class Missing(UserError, RuntimeError):
        exit_code = EXIT_UNAVAILABLE

    def unavailable():
        with user_errors():
            raise Missing("the simulator is not installed: pip install it")

    r = CliRunner().invoke(_app(unavailable), [])
    assert r.exit_code == 4 and r.stderr == "error: the simulator is not installed: pip install it\n"

    def bad_value():
        with user_errors(ValueError):
            raise ValueError("--steps must be >= 1")

    r = CliRunner().invoke(_app(bad_value), [])
    assert r.exit_code == 2 and r.stderr == "error: --steps must be >= 1\n"

    def bug():
        with user_errors():
            raise ValueError("a bug keeps its traceback")

    r = CliRunner().invoke(_app(bug), [])
    assert r.exit_code == 1 and isinstance(r.exception, ValueError)

    def message():
        raise fail("policy names must differ")

    r = CliRunner().invoke(_app(message), [])
    assert r.exit_code == 2 and r.stderr == "error: policy names must differ\n"


def test_config_from_refuses_an_option_that_sets_no_field():
    @dataclasses.dataclass(frozen=True)
    class Cfg:
        a: int = 1
        b: str = "x"

    assert config_from(Cfg, {"a": 2, "b": "y", "as_json": True}, ignore=("as_json",)) == Cfg(2, "y")
    assert config_from(Cfg, {"a": 2, "b": "1"}, b="one") == Cfg(2, "one")
    with pytest.raises(TypeError, match="typo"):
        config_from(Cfg, {"a": 2, "typo": 3})


@pytest.mark.parametrize(
    "command, config, renamed",
    [
        ("annotate", "sam3d.annotate.pipeline.config:AnnotateConfig", {"shard": None, "episodes": None}),
        ("subtasks", "sam3d.annotate.subtasks.config:SubtasksConfig", {"cache_dir": None}),
        ("inspect", "sam3d.annotate.report:InspectConfig", {"episodes": None}),
        ("ingest convert", "sam3d.annotate.ingest.convert:ConvertConfig", {}),
    ],
)
def test_option_defaults_are_the_config_defaults(command, config, renamed):
    """Each option's default is its config field's (the options a command converts itself aside)."""
    import click

    from sam3d.cli import app

    module, name = config.split(":")
    cls = getattr(importlib.import_module(module), name)
    defaults = {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    cmd = typer.main.get_command(app)
    for part in command.split():
        cmd = cmd.get_command(click.Context(cmd), part)
    checked = 0
    for param in cmd.params:
        if param.name in defaults and param.name not in renamed and not param.required:
            assert param.default == defaults[param.name], (command, param.name)
            checked += 1
    assert checked >= 3
