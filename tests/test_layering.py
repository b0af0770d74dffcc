"""The layout is the architecture: schemas/ is the only thing the two stages share.

A static check over every module's imports (the runtime check of a training run is in tests/train).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> dict[str, set[str]]:
    found = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        found[str(path.relative_to(ROOT))] = names
    return found


def test_train_never_imports_annotate():
    bad = {f: n & {"annotate"} for f, n in _imports("train").items() if "annotate" in n}
    assert not bad, f"train/ imports annotate/: {bad}"


def test_annotate_never_imports_train():
    bad = {f: n & {"train"} for f, n in _imports("annotate").items() if "train" in n}
    assert not bad, f"annotate/ imports train/: {bad}"


def test_schemas_hold_no_model_code():
    forbidden = {"annotate", "train", "torch", "transformers", "timm", "lerobot", "ray"}
    bad = {f: n & forbidden for f, n in _imports("schemas").items() if n & forbidden}
    assert not bad, f"schemas/ must stay a pure contract: {bad}"
