"""`sam3d.console`: progress lines off a terminal and on one, quiet mode, the library log, and `--quiet` on
a command."""

from __future__ import annotations

import io
import re
import subprocess
import sys
import textwrap

import pytest
from typer.testing import CliRunner

from sam3d import console
from sam3d.cli import app

ELAPSED = r"elapsed \d+(\.\d)?s"


@pytest.fixture(autouse=True)
def _loud():
    console.set_quiet(False)
    yield
    console.set_quiet(False)


def test_progress_off_a_terminal_prints_plain_lines_and_a_last_one(capsys):
    with console.progress("verify store (full)", total=3, unit="episode", every=0) as bar:
        for _ in range(3):
            bar.advance()
        bar.update(status="loss 0.12")
    out = capsys.readouterr().out
    assert "\r" not in out
    lines = out.splitlines()
    # One per change (every=0); the end repeats no line it has just printed.
    assert len(lines) == 4, out
    assert re.fullmatch(rf"verify store \(full\): 1/3 episode, {ELAPSED}, eta \d+(\.\d)?s", lines[0])
    assert re.fullmatch(rf"verify store \(full\): 3/3 episode, {ELAPSED}, loss 0\.12", lines[-1])


def test_progress_lines_come_at_most_every_every_seconds(capsys, monkeypatch):
    monkeypatch.setenv(console.PROGRESS_EVERY_ENV, "3600")
    with console.progress("reading", unit="message") as bar:  # no total: a count
        for _ in range(100):
            bar.advance()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 and re.fullmatch(rf"reading: 100 message, {ELAPSED}", lines[0])


def test_a_bar_of_nothing_is_a_line_of_its_own(capsys):
    """train/data.py's verify bar over 0 episodes used to leave `0episode [00:00, ?episode/s]` in front of
    the next message."""
    with console.progress("verify store (full)", total=0, unit="episode"):
        pass
    console.say("next message")
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("verify store (full): 0/0 episode, ")
    assert lines[1] == "next message"


def test_quiet_leaves_only_errors_and_the_result(capsys):
    console.set_quiet(True)
    with console.progress("work", total=2, unit="item", every=0) as bar:
        bar.advance(2)
    console.say("a progress line")
    console.result("the summary")
    console.error("what went wrong")
    cap = capsys.readouterr()
    assert cap.out == "the summary\n" and cap.err == "error: what went wrong\n"


def test_a_terminal_bar_ends_its_line_before_the_next_message(monkeypatch):
    from rich.console import Console

    buf = io.StringIO()
    term = Console(file=buf, force_terminal=True, width=120)
    monkeypatch.setattr(console, "is_terminal", lambda: True)
    monkeypatch.setattr(console, "rich_console", lambda: term)
    with console.progress("train", total=4, unit="step") as bar:
        bar.advance(4)
        bar.update(status="loss 0.12")
    console.say("step 4: checkpoint run/checkpoints/000004")
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", buf.getvalue())
    last_bar = text.rsplit("\r", 1)[-1] if "\r" in text else text
    lines = last_bar.splitlines()
    assert "train" in lines[-2] and "4/4 step" in lines[-2] and "loss 0.12" in lines[-2]
    assert lines[-1] == "step 4: checkpoint run/checkpoints/000004"


def _python(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_library_log_takes_the_noise_and_leaves_our_lines(tmp_path):
    """C code writing to fd 1/2 (the encoder's banner), a library's print, warnings and logging go to the
    log file; our lines still reach stdout while the fds are redirected."""
    log = tmp_path / "out" / "cmd.log"
    r = _python(
        f"""
        import logging, os, warnings
        from pathlib import Path
        from sam3d import console
        with console.library_log({str(log)!r}):
            Path({str(log.parent)!r}).mkdir()  # the command makes its output folder during the work
            os.write(1, b"Svt[info]: SVT [version]: SVT-AV1 Encoder Lib\\n")
            os.write(2, b"[mp4 @ 0x1] Starting second pass\\n")
            print("a library's print")
            warnings.warn("a library warning")
            logging.getLogger("somelib").warning("a library log record")
            console.say("our progress line")
        console.result("our summary")
        """,
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout == "our progress line\nour summary\n" and r.stderr == ""
    text = log.read_text()
    for noise in ("Svt[info]", "[mp4 @", "a library's print", "a library warning", "a library log record"):
        assert noise in text


def test_library_log_leaves_the_folder_as_found_on_bad_input(tmp_path):
    r = _python(
        f"""
        from sam3d import console
        from sam3d.errors import UserError
        try:
            with console.library_log({str(tmp_path / "cmd.log")!r}):
                print("noise")
                raise UserError("bad option")
        except UserError as e:
            console.error(str(e))
        """,
        tmp_path,
    )
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "error: bad option\n"
    assert not (tmp_path / "cmd.log").exists()


@pytest.fixture(scope="module")
def store(tmp_path_factory, synthetic_episodes):
    from fixtures.store import write_sample_store

    root = tmp_path_factory.mktemp("store") / "features"
    write_sample_store(root, "/nonexistent/dataset", synthetic_episodes[:2], dim=32)
    return root


def test_quiet_on_a_command_prints_only_the_summary(store, tmp_path):
    loud = CliRunner().invoke(app, ["verify", str(store)])
    quiet = CliRunner().invoke(app, ["verify", str(store), "--quiet"])
    assert loud.exit_code == quiet.exit_code == 0, loud.output
    verdict = f"{store}: complete: 2/2 episodes done"
    assert loud.stdout.splitlines()[0].startswith("verifying: 2/2 episode, elapsed")
    assert len(quiet.stdout.splitlines()) == 1 and quiet.stdout.startswith(verdict)
    # A command without a --quiet of its own gets the console's (sam3d.cli adds it to every command).
    r = CliRunner().invoke(app, ["schema", "export", str(tmp_path / "schemas"), "--quiet"])
    assert r.exit_code == 0 and r.stdout.startswith("wrote 5 JSON Schema files to ")
    assert len(r.stdout.splitlines()) == 1
