"""Helpers of the pipeline tests (imported by basename: the test folders are not packages)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def annotate(*args: str) -> tuple[int, str]:
    """`sam3d annotate ARGS` through the real CLI in-process: (exit code, stdout+stderr)."""
    from typer.testing import CliRunner

    from sam3d.cli import app

    res = CliRunner().invoke(app, ["annotate", *args, "--no-progress"], catch_exceptions=False)
    return res.exit_code, res.output


def verify_code(store: Path) -> int:
    from sam3d.schemas.verify import verify_store

    return verify_store(store).exit_code


def store_files(root: Path, skip_cache: bool = False) -> dict[str, bytes]:
    """Every file of a store by relative path; the manifest without its creation time; the summary (run
    timings) and the libraries' log (written by the CLI, not by `run`) left out. Everything else, token
    packs and the journal included, byte for byte."""

    out = {}
    for p in sorted(Path(root).rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel in ("annotate_summary.json", "annotate/annotate.log") or (
            skip_cache and rel.startswith("step_cache/")
        ):
            continue
        data = p.read_bytes()
        if rel == "manifest.json":
            m = json.loads(data)
            m.pop("created")
            data = json.dumps(m, sort_keys=True).encode()
        out[rel] = data
    return out


def diff_stores(a: Path, b: Path, skip_cache: bool = False) -> list[str]:
    fa, fb = store_files(a, skip_cache), store_files(b, skip_cache)
    problems = [f"only in {a.name}: {k}" for k in sorted(set(fa) - set(fb))]
    problems += [f"only in {b.name}: {k}" for k in sorted(set(fb) - set(fa))]
    problems += [f"differs: {k}" for k in sorted(set(fa) & set(fb)) if fa[k] != fb[k]]
    return problems


def copy_store(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
