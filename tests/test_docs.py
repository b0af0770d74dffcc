"""Docs that cannot drift: README.md, docs/ and benchmarks/RESULTS.md against the code.

- every shell block marked `<!-- docs-test: run -->` runs (each page's marked blocks in order, in one
  temporary folder, offline) and exits 0;
- every flag of every `sam3d ...` line in any block exists in that command's `--help`, and the command
  path exists;
- every `make TARGET` the docs name is a target of the Makefile;
- every relative link points to a file that exists, and its `#anchor` to a heading of that file.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "RESULTS.md"]
RUN_MARK = "<!-- docs-test: run -->"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)


def rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def blocks(page: Path) -> list[tuple[int, str, str, bool]]:
    """(line number, language, text, runnable) of every fenced block of `page`."""
    text = page.read_text()
    out = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip().splitlines()
        runnable = bool(before) and before[-1].strip() == RUN_MARK
        out.append((text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2), runnable))
    return out


def command_lines(code: str) -> list[str]:
    """The logical lines of a shell block: continuations joined, a `$ ` prompt dropped, each part of a
    pipeline or `&&` list on its own."""
    joined = re.sub(r"\\\n\s*", " ", code)
    lines = []
    for line in joined.splitlines():
        line = line.strip()
        if line.startswith("$ "):
            line = line[2:]
        for part in re.split(r"\s(?:\|\|?|&&|;)\s", line):
            lines.append(part.strip())
    return [line for line in lines if line]


def sam3d_args(line: str) -> list[str] | None:
    """The arguments after `sam3d` (or `python -m sam3d.cli`, `torchrun ... -m sam3d.cli`), else None."""
    try:
        words = shlex.split(line, comments=True)
    except ValueError:
        return None
    if words[:1] == ["sam3d"]:
        return words[1:]
    if "-m" in words:
        i = words.index("-m")
        if words[i + 1 : i + 2] == ["sam3d.cli"]:
            return words[i + 2 :]
    return None


def all_sam3d_lines() -> list[tuple[str, int, str, list[str]]]:
    found = []
    for page in PAGES:
        for lineno, lang, code, _ in blocks(page):
            if lang in ("python", "toml", "json"):
                continue
            for line in command_lines(code):
                args = sam3d_args(line)
                if args is not None:
                    found.append((rel(page), lineno, line, args))
    return found


@cache
def _root() -> tuple[click.Group, click.Context]:
    import typer

    from sam3d.cli import app

    group = typer.main.get_command(app)
    return group, click.Context(group, info_name="sam3d")


def command_of(args: list[str]) -> tuple[str, click.Command, click.Context, list[str]]:
    """(path, command, its context, the remaining words) for `sam3d ARGS`."""
    cmd, ctx = _root()
    path = ["sam3d"]
    rest = list(args)
    while isinstance(cmd, click.Group) or hasattr(cmd, "commands"):
        if not rest or rest[0].startswith("-"):
            break
        sub = cmd.get_command(ctx, rest[0])
        if sub is None:
            break
        path.append(rest.pop(0))
        cmd, ctx = sub, click.Context(sub, info_name=path[-1], parent=ctx)
    return " ".join(path), cmd, ctx, rest


@cache
def help_options(path: str) -> frozenset[str]:
    """The option names `sam3d PATH --help` lists (each option's names as its help line shows them, not
    every `--flag` its text mentions: `--gpu`'s help names `--dry-run`)."""
    _, cmd, ctx, _ = command_of(path.split()[1:])
    text = cmd.get_help(ctx)
    names = set()
    for param in cmd.get_params(ctx):
        record = param.get_help_record(ctx)
        if record is None:  # an argument, or a hidden option
            continue
        assert record[0].split()[0].rstrip(",") in text  # what --help prints
        names |= {n for n in (*param.opts, *param.secondary_opts) if n.startswith("-")}
    return frozenset(names)


def flags_missing(args: list[str]) -> tuple[str, list[str]]:
    path, _, _, rest = command_of(args)
    names = help_options(path)
    missing = []
    for word in rest:
        if not word.startswith("--") or word == "--":
            continue
        flag = word.split("=", 1)[0]
        if flag not in names:
            missing.append(flag)
    return path, missing


def test_every_sam3d_line_uses_flags_its_help_lists():
    lines = all_sam3d_lines()
    assert len(lines) >= 40, "the docs' command lines were not found"
    problems = []
    for page, lineno, line, args in lines:
        path, missing = flags_missing(args)
        if path == "sam3d" and args and not args[0].startswith("-"):
            problems.append(f"{page}:{lineno}: no command `sam3d {args[0]}`: {line}")
        elif missing:
            problems.append(f"{page}:{lineno}: `{path}` has no {', '.join(missing)}: {line}")
    assert not problems, "\n".join(problems)


def test_the_check_catches_a_renamed_flag_and_command():
    assert flags_missing(["annotate", "data", "--out", "x", "--preset", "tiny"])[1] == []
    assert flags_missing(["annotate", "data", "--outt", "x"])[1] == ["--outt"]
    # A flag only mentioned in another option's help text is not an option.
    assert "--dry-run" in help_options("sam3d annotate")
    assert flags_missing(["verify", "store", "--dry-run"])[1] == ["--dry-run"]
    assert flags_missing(["teacher", "convert", "a.ckpt", "--trust-pickle"]) == ("sam3d teacher convert", [])
    assert command_of(["no-such-command", "--x"])[0] == "sam3d"


def test_every_make_target_the_docs_name_exists():
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, re.M))
    named = set()
    for page in PAGES:
        text = page.read_text()
        named |= set(re.findall(r"`make ([a-z][\w-]*)", text))
        for _, _, code, _ in blocks(page):
            for line in command_lines(code):
                words = line.split()
                if words[:1] == ["make"] and len(words) > 1 and not words[1].startswith("-"):
                    named.add(words[1])
    assert named, "no make target found in the docs"
    assert not named - targets, sorted(named - targets)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {slug(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}


def test_every_relative_link_and_anchor_exists():
    problems = []
    for page in PAGES:
        text = FENCE.sub("", page.read_text())
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            if not dest.exists():
                problems.append(f"{rel(page)}: {target}: no such file")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{rel(page)}: {target}: no heading with that anchor")
    assert not problems, "\n".join(problems)


def test_the_readme_is_a_front_door():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    first_screen = "\n".join(readme.splitlines()[:12])
    assert "make demo" in first_screen and "make test" in first_screen
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name})" in readme, f"the README does not link docs/{page.name}"


RUNNABLE = [page for page in PAGES if any(b[3] for b in blocks(page))]


@pytest.mark.parametrize("page", RUNNABLE, ids=[rel(p) for p in RUNNABLE])
def test_the_runnable_blocks_run(page, tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1", SAM3D_CACHE=str(tmp_path / "cache"), COLUMNS="100")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    for lineno, _, code, runnable in blocks(page):
        if not runnable:
            continue
        proc = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", code],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert proc.returncode == 0, (
            f"{rel(page)}:{lineno} exited {proc.returncode}\n{code}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        )


def test_some_blocks_are_runnable():
    assert len(RUNNABLE) >= 4
