"""A store written before the `sam3d` namespace (format 1.0, by `sam3d annotate --preset tiny` on a ROS 1 bag,
kept in tests/fixtures/data/store_v1_0/ with the bag and its mapping) still verifies, still trains, and
annotating the same bag now writes the same bytes."""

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


def test_annotating_the_same_bag_writes_the_same_store(tmp_path):
    out = tmp_path / "store"
    res = _sam3d(
        "annotate", str(FIXTURE / "run.bag"), "--mapping", str(FIXTURE / "mapping.toml"),
        "--out", str(out), "--preset", "tiny", "--models-dir", str(tmp_path / "models"), "--no-progress",
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    old, new = FIXTURE / "store", out
    files = sorted(p.relative_to(old) for kind in STABLE for p in (old / kind).rglob("*") if p.is_file())
    assert len(files) == 6
    for rel in files:
        assert (new / rel).read_bytes() == (old / rel).read_bytes(), rel
    # The journal's `done` lines carry each episode file's sha256: the same lines, in the same order.
    assert (new / "journal.jsonl").read_text() == (old / "journal.jsonl").read_text()
    # Step records and the config-only cache key (the subtasks step's) are unchanged. The one exception is
    # the tiny random teacher's file sha256: that store's teacher was written while safetensors' metadata
    # order still varied from process to process (two keys; now one), so its bytes were one of two.
    m_old, m_new = (json.loads((s / "manifest.json").read_text()) for s in (old, new))

    def records(m):
        out = []
        for s in m["steps"]:
            config = {k: v for k, v in s["config"].items() if k != "weights_sha256"}
            out.append(
                (s["name"], s["version"], config, [Path(i).name for i in s["model_ids"]])
            )  # ids: local paths
        return out

    assert records(m_new) == records(m_old)
    assert [s["config_hash"] for s in m_new["steps"][:2]] == [s["config_hash"] for s in m_old["steps"][:2]]
    key = lambda s: sorted(p.name for p in (s / "step_cache").iterdir() if p.name.startswith("subtasks"))  # noqa: E731
    assert key(new) == key(old)
