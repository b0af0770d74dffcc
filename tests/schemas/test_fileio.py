"""The shared file I/O: atomic writes leave the old file or the whole new one, temporary names never
collide, and the cache root follows one rule."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from sam3d.schemas import fileio


def test_atomic_write_replaces_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "a.json"
    fileio.atomic_write(path, "old")
    fileio.atomic_write_json(path, {"b": 1, "a": [1, 2]}, sort_keys=True)
    assert path.read_text() == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n'
    assert json.loads(path.read_text()) == {"a": [1, 2], "b": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "a.bin"
    fileio.atomic_write(path, b"old")
    with pytest.raises(RuntimeError), fileio.atomic_path(path) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_temporary_names_are_unique_and_keep_the_extension(tmp_path):
    """Several workers may write one cache entry at once; writers that pick a format by extension
    (matplotlib's savefig, PyAV) still see it."""
    path = tmp_path / "plot.png"
    with fileio.atomic_path(path) as a, fileio.atomic_path(path) as b:
        assert a != b and a.parent == b.parent == tmp_path
        assert a.name.endswith(".png" + fileio.TMP_SUFFIX)
        a.write_bytes(b"a")
        b.write_bytes(b"b")
    assert path.read_bytes() == b"a"  # the later rename (the outer block's) wins
    assert [p.name for p in tmp_path.iterdir()] == ["plot.png"]


def test_atomic_dir_and_replace_dir(tmp_path):
    out = tmp_path / "model"
    with fileio.atomic_dir(out) as tmp:
        (tmp / "w").write_text("1")
        assert not out.exists()
    assert (out / "w").read_text() == "1"
    with pytest.raises(ValueError), fileio.atomic_dir(out) as tmp:
        (tmp / "w").write_text("2")
        raise ValueError
    assert (out / "w").read_text() == "1"  # untouched by the failed build
    new = tmp_path / "new"
    new.mkdir()
    (new / "w").write_text("3")
    fileio.replace_dir(new, out)
    assert (out / "w").read_text() == "3" and not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]


def test_sha256(tmp_path):
    path = tmp_path / "f"
    data = bytes(range(256)) * 5000
    path.write_bytes(data)
    assert (
        fileio.sha256_file(path, chunk=1000) == fileio.sha256_bytes(data) == hashlib.sha256(data).hexdigest()
    )


def test_cache_root_rule(monkeypatch, tmp_path):
    monkeypatch.delenv("SAM3D_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert fileio.cache_root() == tmp_path / ".cache" / "sam3d"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert fileio.cache_root() == tmp_path / "xdg" / "sam3d"
    monkeypatch.setenv("SAM3D_CACHE", str(tmp_path / "mine"))
    assert fileio.cache_root() == Path(tmp_path / "mine")
