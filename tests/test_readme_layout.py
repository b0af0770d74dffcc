"""docs/architecture.md's folder table and "where to start reading" table name what is in the tree."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = (ROOT / "docs" / "architecture.md").read_text()


def _section(start: str, end: str) -> str:
    return ARCHITECTURE[ARCHITECTURE.index(start) : ARCHITECTURE.index(end, ARCHITECTURE.index(start))]


def test_folder_table_matches_the_top_level_folders():
    table = _section("| folder | import name |", "## The step abstraction")
    named = set(re.findall(r"^\| `([\w-]+)/` \|", table, flags=re.M))
    on_disk = {
        p.name
        for p in ROOT.iterdir()
        if p.is_dir() and not p.name.startswith(".") and any(p.rglob("*.py")) | any(p.glob("*.sh"))
    }
    on_disk -= {"demo_out", "runs", "build"}
    assert named == on_disk


def test_every_path_the_layout_names_exists():
    text = _section("| folder | import name |", "## Steps")
    paths = set(re.findall(r"`((?:sam3d|annotate|schemas|train|tests)/[\w/]+(?:\.py)?)`", text))
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, missing
    # The architecture table: "then" files are named relative to the "open first" file's package.
    rows = re.findall(
        r"^\| [^|]+ \| `([\w/]+\.py)`[^|]* \| ([^|]+) \|$", _section("| stage |", "## Steps"), re.M
    )
    assert len(rows) >= 9
    for first, then in rows:
        here = (ROOT / first).parent
        for name in re.findall(r"`([\w/]+\.py)`", then):
            cands = [ROOT / name, here / name, here.parent / name]
            assert any(c.is_file() for c in cands), f"{name} (after {first})"
