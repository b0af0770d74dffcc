"""`sam3d train` / `sam3d export` as a user runs them, in a fresh process: exit codes, outputs, and what the
training process imported (never annotate/ nor any teacher, detector or LLM code)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = (
    "sam3d.annotate",  # stage one
    "transformers.models.grounding_dino",  # detector
    "transformers.models.sam",  # SAM / SAM2 segmenters
    "transformers.models.sam2",
    "transformers.models.sam2_video",
    "transformers.models.dinov2",  # the teacher's encoder (SAM 3D's DINOv2)
    "transformers.models.dinov2_with_registers",
    "timm",  # the teacher is built with timm
    "ultralytics",  # YOLO
    "openai",  # LLM clients
    "anthropic",
)

SCRIPT = """
import json, sys
from sam3d.cli import app
store, run, out, modules = sys.argv[1:5]
codes = [
    app(["train", "--cache", store, "--out", run, "--steps", "2", "--batch-size", "2"], standalone_mode=False),
    app(["train", "--cache", store, "--out", run, "--steps", "3", "--batch-size", "2", "--resume"],
        standalone_mode=False),
    app(["export", run, "--out", out], standalone_mode=False),
]
# Modules with code loaded from a file: transformers also registers file-less aliases of deprecated
# image-processor names (e.g. grounding_dino.image_processing_grounding_dino_fast) at import; they hold no code.
loaded = sorted(n for n, m in sys.modules.items() if getattr(m, "__file__", None))
json.dump({"codes": codes, "modules": loaded}, open(modules, "w"))
"""


@pytest.fixture(scope="module")
def cli_session(sample_store, tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    run, out, modules = base / "run", base / "exported", base / "modules.json"
    env = os.environ | {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(sample_store), str(run), str(out), str(modules)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run, out, json.loads(modules.read_text())


def test_train_resume_and_export_from_the_command_line(cli_session):
    run, out, result = cli_session
    assert result["codes"] == [None, None, None]  # each command returned normally (exit 0)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert (run / "checkpoints" / "last").resolve().name == "000003"
    assert json.loads((out / "config.json").read_text())["type"] == "pi0"


def test_training_process_imported_no_annotation_teacher_detector_or_llm_code(cli_session):
    _, _, result = cli_session
    modules = result["modules"]
    assert "sam3d.train.loop" in modules and "lerobot.policies.pi0.modeling_pi0" in modules  # it did train
    bad = [m for m in modules if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)]
    assert not bad, f"the training process imported {bad}"


def test_help_explains_every_option():
    from sam3d.cli import app

    runner = CliRunner()
    for cmd, options in (
        (
            "train",
            ["--cache", "--out", "--preset", "--steps", "--resume", "--init", "--alpha", "--layer", "--fsdp"],
        ),
        ("export", ["--out", "--ema", "--overwrite"]),
    ):
        res = runner.invoke(app, [cmd, "--help"], terminal_width=200)
        assert res.exit_code == 0, res.output
        for opt in options:
            line = next(line for line in res.output.splitlines() if opt in line)
            assert len(line.split(opt, 1)[1].strip()) > 10, f"{cmd} {opt} has no help text"


def test_bad_input_exits_2_with_a_clear_message(tmp_path, sample_store):
    from sam3d.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["train", "--cache", str(tmp_path / "nope"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "no such feature store" in res.output
    res = runner.invoke(
        app, ["train", "--cache", str(sample_store), "--out", str(tmp_path / "r"), "--preset", "big"]
    )
    assert res.exit_code == 2 and "unknown preset 'big'" in res.output
    res = runner.invoke(
        app, ["train", "--cache", str(sample_store), "--out", str(tmp_path / "r2"), "--resume"]
    )
    assert res.exit_code == 2 and "no checkpoint to resume" in res.output
    res = runner.invoke(app, ["export", str(tmp_path), "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "no pi0_align checkpoint here" in res.output
    assert "Traceback" not in res.output


@pytest.mark.slow
def test_ddp_under_torchrun_resumes_exactly(sample_store, tmp_path):
    """Two CPU processes (gloo): 2 steps + resume to 3 == 3 straight, each rank keeping its own noise. The
    batch is global, as openpi's: --batch-size 4 is 2 per process, and 3 cannot be shared (exit 2)."""

    def torchrun(out, steps, *extra, batch="4", check=True):
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc-per-node",
            "2",
            "-m",
            "sam3d.cli",
            "train",
            "--cache",
            str(sample_store),
            "--out",
            str(out),
            "--steps",
            str(steps),
            "--batch-size",
            batch,
            *extra,
        ]
        env = os.environ | {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        if not check:
            return proc
        assert proc.returncode == 0, proc.stderr[-3000:]
        return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]

    odd = torchrun(tmp_path / "odd", 1, batch="3", check=False)
    # Each process exits 2 with the reason; torchrun itself reports the failed ranks (and exits 1).
    assert proc_failed_with(odd, 2) and "--batch-size 3 is the global batch" in odd.stderr
    assert not (tmp_path / "odd").exists()

    straight = torchrun(tmp_path / "a", 3)
    torchrun(tmp_path / "b", 2)
    resumed = torchrun(tmp_path / "b", 3, "--resume")
    for a, b in zip(straight, resumed, strict=True):
        assert (a["flow_loss"], a["align_loss"], a["grad_norm"]) == (
            b["flow_loss"],
            b["align_loss"],
            b["grad_norm"],
        )
    assert (
        tmp_path / "b" / "checkpoints" / "last" / "training_state" / "rng_state_rank1.safetensors"
    ).is_file()
    resolved = json.loads((tmp_path / "b" / "train_config.json").read_text())
    assert resolved["world_size"] == 2 and resolved["effective_batch_size"] == 4
    assert resolved["batch_size"] == 4 and resolved["batch_size_per_process"] == 2
    data = json.loads(
        (tmp_path / "b" / "checkpoints" / "last" / "training_state" / "data_state.json").read_text()
    )
    assert data["batch_size_per_process"] == 2


def proc_failed_with(proc, code: int) -> bool:
    """torchrun's failure summary lists each failed rank's own exit code."""
    return proc.returncode != 0 and f"exitcode  : {code}" in proc.stderr
