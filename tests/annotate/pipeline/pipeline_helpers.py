"""Helpers of the pipeline tests (imported by basename: the test folders are not packages)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def annotate(*args: str) -> tuple[int, str]:
    """`sam3d annotate ARGS` through the real CLI in-process: (exit code, stdout+stderr)."""
    from typer.testing import CliRunner

    from sam3d_cli import app

    res = CliRunner().invoke(app, ["annotate", *args, "--no-progress"], catch_exceptions=False)
    return res.exit_code, res.output


def verify_code(store: Path) -> int:
    from schemas.verify import verify_store

    return verify_store(store).exit_code


def canonical_safetensors(data: bytes) -> bytes:
    """A safetensors file with its JSON header re-serialised with sorted keys.

    The store writer passes two metadata keys to `safetensors.numpy.save`, which serialises them from a
    Rust HashMap: their order changes from process to process, so the same tensors make different bytes
    (and different sha256s in the journal). This is the one exception the byte-identity checks allow;
    with a writer that emits a canonical header it changes nothing."""
    import struct

    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    blob = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return blob + data[8 + n :]


def store_files(root: Path, skip_cache: bool = False) -> dict[str, bytes]:
    """Every file of a store by relative path; the manifest without its creation time; the summary (run
    timings) left out; token packs and their journal checksums under `canonical_safetensors`."""
    import hashlib

    out = {}
    for p in sorted(Path(root).rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel == "annotate_summary.json" or (skip_cache and rel.startswith("step_cache/")):
            continue
        data = p.read_bytes()
        if rel == "manifest.json":
            m = json.loads(data)
            m.pop("created")
            data = json.dumps(m, sort_keys=True).encode()
        if rel.endswith(".safetensors"):
            data = canonical_safetensors(data)
        out[rel] = data
    if "journal.jsonl" in out:
        lines = []
        for line in out["journal.jsonl"].decode().splitlines():
            e = json.loads(line)
            for f in e.get("files", {}):
                if f.endswith(".safetensors"):
                    e["files"][f] = hashlib.sha256(out[f]).hexdigest() if f in out else "missing"
            lines.append(json.dumps(e, sort_keys=True))
        out["journal.jsonl"] = "\n".join(lines).encode()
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
