"""The layout is the architecture: schemas/ is the only thing the two stages share.

A static check over every module's imports, lazy (function-level) ones included, in the product and in
tests/ and benchmarks/. The runtime check of a training run is in tests/train/test_train_cli.py.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
# import name -> folder, as pyproject.toml's package-dir maps them
PACKAGES = {
    "sam3d.annotate": "annotate",
    "sam3d.train": "train",
    "sam3d.schemas": "schemas",
    "sam3d": "sam3d",
}
OLD_NAMES = {"annotate", "train", "schemas", "sam3d_cli"}


def _py_files(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py") if "fixtures/data" not in str(p))


@cache
def _imports(path: Path) -> frozenset[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}  # `from pkg import module`
    return frozenset(names)


def _local_file(name: str, near: Path) -> Path | None:
    """The project file an import name resolves to: a product module, `tests/fixtures`, or a helper module
    beside the importing test (pytest puts each test folder on the path)."""
    for prefix, folder in sorted(PACKAGES.items(), key=lambda kv: -len(kv[0])):
        if name == prefix or name.startswith(prefix + "."):
            rel = Path(folder, *name[len(prefix) + 1 :].split(".")) if name != prefix else Path(folder)
            break
    else:
        if name.split(".")[0] == "fixtures":
            rel = Path("tests", *name.split("."))
        elif (near.parent / f"{name.split('.')[0]}.py").is_file():
            return near.parent / f"{name.split('.')[0]}.py"
        else:
            return None
    for cand in (ROOT / rel.with_suffix(".py"), ROOT / rel / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _closure(start: list[Path]) -> dict[Path, Path]:
    """Every project file reachable by imports from `start`, each with the file that first imported it."""
    seen: dict[Path, Path] = {p: p for p in start}
    todo = list(start)
    while todo:
        path = todo.pop()
        for name in _imports(path):
            dep = _local_file(name, path)
            if dep is not None and dep not in seen:
                seen[dep] = path
                todo.append(dep)
    return seen


def _in(path: Path, folder: str) -> bool:
    return (ROOT / folder) in path.parents


def _conftests(test: Path) -> list[Path]:
    return [d / "conftest.py" for d in [test.parent, *test.parents] if TESTS in [d, *d.parents]]


def _reaching(start: list[Path], folder: str) -> dict[str, str]:
    return {
        str(p.relative_to(ROOT)): str(via.relative_to(ROOT))
        for p, via in _closure(start).items()
        if _in(p, folder)
    }


def test_train_never_imports_annotate():
    bad = _reaching(_py_files("train"), "annotate")
    assert not bad, f"train/ reaches annotate/ (module: imported by): {bad}"


def test_annotate_never_imports_train():
    bad = _reaching(_py_files("annotate"), "train")
    assert not bad, f"annotate/ reaches train/ (module: imported by): {bad}"


def test_schemas_hold_no_model_code():
    forbidden = {"sam3d.annotate", "sam3d.train", "torch", "transformers", "timm", "lerobot", "ray"}
    bad = {
        str(f.relative_to(ROOT)): sorted(
            n for n in _imports(f) if n.split(".")[0] in forbidden or n.startswith(tuple(forbidden))
        )
        for f in _py_files("schemas")
    }
    bad = {f: n for f, n in bad.items() if n}
    assert not bad, f"schemas/ must stay a pure contract: {bad}"


@pytest.mark.parametrize("folder", ["tests/train", "tests/schemas"])
def test_train_and_schemas_tests_never_reach_annotate(folder):
    """Through their fixtures (tests/fixtures), conftests and helpers too: stage two is tested without
    stage one's code."""
    tests = _py_files(folder)
    start = sorted({*tests, *(c for t in tests for c in _conftests(t) if c.is_file())})
    bad = _reaching(start, "annotate")
    assert not bad, f"{folder} reaches annotate/ (module: imported by): {bad}"


def test_benchmarks_of_stage_two_never_reach_annotate():
    bad = _reaching([ROOT / "benchmarks" / "train_step.py"], "annotate")
    assert not bad, f"benchmarks/train_step.py reaches annotate/: {bad}"


def test_the_demo_sample_is_plain_data_code():
    """The bundled sample (what tests/fixtures builds on) depends on no stage's code."""
    bad = {
        str(p.relative_to(ROOT))
        for p in _closure([ROOT / "sam3d" / "demo" / "sample.py"])
        if _in(p, "annotate") or _in(p, "train")
    }
    assert not bad, bad


def test_nothing_imports_by_the_old_names():
    """Only `sam3d` is installed: `import train` would work in a checkout and fail for every user."""
    bad = {
        str(f.relative_to(ROOT)): sorted(n for n in _imports(f) if n.split(".")[0] in OLD_NAMES)
        for f in _py_files("annotate", "train", "schemas", "sam3d", "tests", "benchmarks")
    }
    bad = {f: n for f, n in bad.items() if n}
    assert not bad, bad
    # Module paths given to `python -m` in scripts and docs.
    texts = [
        ROOT / "Makefile",
        ROOT / "README.md",
        *(ROOT / "docs").glob("*.md"),
        *(ROOT / "reproduce").glob("*.sh"),
    ]
    for t in texts:
        for old in OLD_NAMES:
            assert f"-m {old}" not in t.read_text(), f"{t.name}: `-m {old}`"
