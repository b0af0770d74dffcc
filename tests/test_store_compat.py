"""A store written before the `sam3d` namespace (format 1.0, by `sam3d annotate --preset tiny` on a ROS 1 bag,
kept in tests/fixtures/data/store_v1_0/ with the bag and its mapping) still verifies, still trains, and
annotating the same bag with 1.0's target settings gives the same supervision: the same frames, masks and
target bytes, and the same subtasks but for the fields added since."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "data" / "store_v1_0"
# The files whose bytes depend only on the data, the models and the code (not on paths or clocks).
STABLE = ("subtasks", "frames", "tokens")


def _sam3d(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sam3d.cli", *args], capture_output=True, text=True, timeout=900
    )


@pytest.fixture
def old_store(tmp_path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(FIXTURE / "store", store)
    return store


def test_old_store_verifies_and_trains(tmp_path, old_store):
    res = _sam3d("verify", str(old_store))
    assert res.returncode == 0, res.stdout + res.stderr
    run = tmp_path / "run"
    res = _sam3d("train", "--cache", str(old_store), "--out", str(run), "--preset", "tiny", "--steps", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics and all("loss" in m for m in metrics)
    assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


# The settings that reproduce a format-1.0 store's targets: the full-frame DINOv2 teacher without projection
# (the 1.0 defaults; today's default is SAM 3D's crop view) and the token rule without the small-object
# fallback. At these values the steps' configs (and so their hashes) are what 1.0 recorded.
V1_0_TARGETS = ("--teacher-mode", "full", "--no-teacher-projection", "--token-fallback", "none")
# What format 1.1 added to each subtasks file: the dataset's own text when an override replaced it, each
# subtask's kind, and the evidence behind each boundary.
NEW_SUBTASK_KEYS = ("source_instruction", "boundaries")


def test_annotating_the_same_bag_gives_the_same_supervision(tmp_path):
    """Frames, masks and targets byte for byte; subtasks the same but for the 1.1 fields."""
    out = tmp_path / "store"
    res = _sam3d(
        "annotate", str(FIXTURE / "run.bag"), "--mapping", str(FIXTURE / "mapping.toml"),
        "--out", str(out), "--preset", "tiny", "--models-dir", str(tmp_path / "models"), "--no-progress",
        *V1_0_TARGETS,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    old, new = FIXTURE / "store", out
    files = sorted(p.relative_to(old) for kind in STABLE for p in (old / kind).rglob("*") if p.is_file())
    assert len(files) == 6
    for rel in files:
        if rel.parts[0] != "subtasks":
            assert (new / rel).read_bytes() == (old / rel).read_bytes(), rel
            continue
        was, now = json.loads((old / rel).read_text()), json.loads((new / rel).read_text())
        assert now["source_instruction"] is None and now["boundaries"] == []  # one subtask each
        assert [s.pop("kind") for s in now["subtasks"]] == ["grasp"] * len(was["subtasks"])
        assert {k: v for k, v in now.items() if k not in NEW_SUBTASK_KEYS} == was, rel

    # The journal's `done` lines carry each episode file's sha256: the same, but for the subtasks files.
    def journal(store):
        lines = [json.loads(line) for line in (store / "journal.jsonl").read_text().splitlines()]
        for e in lines:
            e["files"] = {k: v for k, v in e["files"].items() if not k.startswith("subtasks/")}
        return lines

    assert journal(new) == journal(old)
    m_old, m_new = (json.loads((s / "manifest.json").read_text()) for s in (old, new))

    def records(m):
        out = []
        for s in m["steps"]:
            # The tiny random teacher's file sha256 differs: its folder now also holds SAM 3D's mask branch
            # (the image branch's weights, which made these targets, are drawn first and are unchanged).
            config = {k: v for k, v in s["config"].items() if k != "weights_sha256"}
            out.append((s["name"], config, [Path(i).name for i in s["model_ids"]]))  # ids: local paths
        return out

    assert records(m_new) == records(m_old)
    # The grounding step's config hash is 1.0's; the subtasks step's version moved (1+1 -> 1+2: the
    # kind-aware assignment), so its cache entry is a new one.
    assert m_new["steps"][1]["config_hash"] == m_old["steps"][1]["config_hash"]
    assert [s["version"] for s in m_new["steps"]][1:] == [s["version"] for s in m_old["steps"]][1:]
