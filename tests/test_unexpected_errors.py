"""No traceback reaches a user: an unexpected exception in any command is one line (what failed, where)
naming a log file that holds the traceback and the library output before it, exit 1; `--debug` shows the
traceback. The error is injected into a real step of a real command."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from sam3d.cli import app


def _boom(*args, **kwargs):
    logging.getLogger("somelib").warning("a library line before the failure")  # to the log, not the terminal
    raise RuntimeError("injected failure")


@pytest.fixture
def injected(monkeypatch, tmp_path):
    monkeypatch.setenv("SAM3D_CACHE", str(tmp_path / "cache"))
    from sam3d.annotate.ingest.lerobot import LeRobotSource

    monkeypatch.setattr(LeRobotSource, "episodes", _boom)


def test_unexpected_error_is_one_line_and_a_log(injected, lerobot_dataset_root, tmp_path):
    res = CliRunner().invoke(app, ["ingest", "inspect", str(lerobot_dataset_root)], catch_exceptions=False)
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1, res.output
    line = lines[0]
    assert line.startswith("error: sam3d ingest inspect failed unexpectedly: RuntimeError: injected failure")
    assert "test_unexpected_errors.py" in line and "in _boom" in line and "--debug" in line
    log = Path(re.search(r"the traceback is in (\S+)", line).group(1))
    assert log.parent == tmp_path / "cache" / "logs"
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "RuntimeError: injected failure" in text
    assert "a library line before the failure" in text


def test_debug_shows_the_traceback(injected, lerobot_dataset_root):
    with pytest.raises(RuntimeError, match="injected failure"):
        CliRunner().invoke(
            app, ["ingest", "inspect", str(lerobot_dataset_root), "--debug"], catch_exceptions=False
        )
