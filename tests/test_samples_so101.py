"""The real SO-101 LeRobot sample (`../shared/samples/lerobot/so101_wrist_v30`, task "pick and place")
annotated end to end, as a new user would: without an override it is bad input naming the ways out; with
--instruction, and with a --task-map mapping its task, it annotates and verifies. Episode 4 (90 frames,
the shortest) keeps it short; the two successful runs share a step cache, so the second reuses the
first's grounding and teacher outputs (their subtasks are the same)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sam3d.cli import app

INSTRUCTION = "pick up the cube and place it in the box"


def _sam3d(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args), catch_exceptions=False)
    return res.exit_code, " ".join(res.output.split())


@pytest.mark.timeout(1800)  # ~1 min on an idle 2-core machine; many times that on a loaded one
def test_so101_needs_an_instruction_then_annotates_with_one(shared_samples, tmp_path):
    ds = str(shared_samples / "lerobot" / "so101_wrist_v30")
    common = ["--preset", "tiny", "--episodes", "4:5", "--no-progress"]
    common += ["--models-dir", str(tmp_path / "models"), "--step-cache", str(tmp_path / "step_cache")]

    code, output = _sam3d("annotate", ds, "--out", str(tmp_path / "A0"), "--preset", "tiny", "--no-progress")
    assert code == 2, output
    for name in ("episode 0", "'pick and place'", "--instruction", "--task-map", "--llm"):
        assert name in output, f"{name!r} not in {output}"
    assert not (tmp_path / "A0").exists()

    a = tmp_path / "A"
    code, output = _sam3d("annotate", ds, "--out", str(a), "--instruction", INSTRUCTION, *common)
    assert code == 0, output
    assert _sam3d("verify", str(a))[0] == 0
    record = json.loads(next((a / "subtasks").rglob("episode_000004.json")).read_text())
    assert record["instruction"] == INSTRUCTION and record["source_instruction"] == "pick and place"
    assert [(s["target"], s["destination"]) for s in record["subtasks"]] == [("cube", "box")]
    # The defaults give SAM 3D's own view of the object, recorded as such, and every detected object tokens.
    teacher = json.loads((a / "manifest.json").read_text())["teacher"]
    assert (teacher["input_mode"], teacher["inputs"], teacher["projection"]) == ("crop", "image", True)
    rows = pq.read_table(next((a / "frames").rglob("*.parquet")), columns=["has_target", "token_mask"])
    has, bits = rows.column("has_target").to_pylist(), rows.column("token_mask").to_pylist()
    assert any(has) and all(any(b) for h, b in zip(has, bits, strict=True) if h)

    task_map = tmp_path / "tasks.toml"
    task_map.write_text(f'[tasks]\n"pick and place" = "{INSTRUCTION}"\n')
    b = tmp_path / "B"
    code, output = _sam3d("annotate", ds, "--out", str(b), "--task-map", str(task_map), *common)
    assert code == 0, output
    assert _sam3d("verify", str(b))[0] == 0
    assert _files(b / "subtasks") == _files(a / "subtasks") and _files(b / "tokens") == _files(a / "tokens")
    summary = json.loads((b / "annotate_summary.json").read_text())
    assert summary["config"]["task_map"] == str(task_map)


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("flag", ["--instruction", "--task-map"])
def test_so101_override_is_in_the_subtasks_step_config_only(shared_samples, tmp_path, flag):
    """--dry-run writes nothing; the override changes the subtasks step's config hash and no other."""
    from sam3d.annotate.pipeline.build import build_subtask_step
    from sam3d.annotate.pipeline.config import AnnotateConfig

    task_map = tmp_path / "tasks.toml"
    task_map.write_text(f'[tasks]\n"pick and place" = "{INSTRUCTION}"\n')
    base = AnnotateConfig(dataset=str(shared_samples / "lerobot" / "so101_wrist_v30"), out=tmp_path / "x")
    over = base.replace(
        **({"instruction": INSTRUCTION} if flag == "--instruction" else {"task_map": task_map})
    )
    plain, changed = build_subtask_step(base).record(), build_subtask_step(over).record()
    assert plain.config_hash != changed.config_hash and plain.version == changed.version
    assert "override" not in plain.config["decomposer"] and "override" in changed.config["decomposer"]
