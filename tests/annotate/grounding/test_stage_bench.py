"""`benchmarks/annotate.py`'s stage figures (issue 16, item 4): the stage path runs on CPU with the tiny
preset at a small size, writes the file `sam3d annotate --dry-run` reads, and the dry run uses a real-size
GPU run's figures (scaled to the asked GPU) while naming and ignoring a tiny or CPU run's."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[3] / "benchmarks" / "annotate.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_annotate", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def cpu_figures(bench, tiny_models):
    return bench.stage_figures(
        "cpu", real=False, batch=2, frames=4, size=(48, 64), repeats=1, tiny_dir=tiny_models.detector.parent
    )


def test_stage_figures_on_cpu(bench, cpu_figures, capsys):
    fig = cpu_figures
    assert fig["models"] == "tiny" and fig["device"] == "cpu" and fig["gpu"] is None
    assert fig["frame_size"] == [48, 64] and fig["batch"] == 2
    assert list(fig["stages"]) == list(bench.STAGES)
    for name, s in fig["stages"].items():
        assert s["camera_frames_per_s"] > 0 and 0.0 <= s["outside_forward"] < 1.0, name
        assert s["frames"] == (2 if name in ("detector", "segmenter_box") else 4)
    bench.print_stage_figures(fig)
    out = capsys.readouterr().out
    assert out.count("STAGE ") == 4 and "STAGE detector camera_frames_per_s=" in out


def _dry_run(root: Path, out: Path, gpu: str) -> dict:
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    lines: list[str] = []
    est = run(
        AnnotateConfig(dataset=str(root), out=out, preset="tiny", dry_run=True, gpu=gpu), echo=lines.append
    )
    return est | {"text": "\n".join(lines)}


def test_dry_run_reads_the_benchmark_file(bench, cpu_figures, lerobot_dataset_root, tmp_path, monkeypatch):
    from sam3d.annotate.pipeline.dryrun import A100_IMAGES_PER_S, GPU_FACTOR, figures_path

    monkeypatch.setenv("SAM3D_CACHE", str(tmp_path / "cache"))
    path = figures_path()
    assert path.is_relative_to(tmp_path)
    published = _dry_run(lerobot_dataset_root, tmp_path / "a", "h100")
    assert published["measured"] == [] and published["figures"] is None
    assert published["images_per_s"]["detector"] == A100_IMAGES_PER_S["detector"] * GPU_FACTOR["h100"]

    # A tiny CPU run's file: named, and ignored.
    bench.write_stage_figures(cpu_figures, path)
    ignored = _dry_run(lerobot_dataset_root, tmp_path / "b", "h100")
    assert ignored["images_per_s"] == published["images_per_s"] and ignored["measured"] == []
    assert "not a real-size GPU run" in ignored["text"] and str(path) in ignored["text"]

    # The file as a real-size run on an H100 writes it (the CPU run's stages, relabelled: no GPU here).
    real = cpu_figures | {"models": "real", "device": "cuda", "gpu": "NVIDIA H100 80GB HBM3"}
    real["stages"] = {k: dict(v) for k, v in cpu_figures["stages"].items()}
    real["stages"]["detector"]["camera_frames_per_s"] = 50.0
    real["stages"]["segmenter_video"]["camera_frames_per_s"] = 80.0
    real["stages"]["segmenter_box"]["camera_frames_per_s"] = 160.0
    bench.write_stage_figures(real, path)
    assert json.loads(path.read_text())["gpu"] == "NVIDIA H100 80GB HBM3"
    on_h100 = _dry_run(lerobot_dataset_root, tmp_path / "c", "h100")
    assert on_h100["measured"] == ["detector", "segmenter", "segmenter_box"]
    rates = on_h100["images_per_s"]
    assert (rates["detector"], rates["segmenter"], rates["segmenter_box"]) == (50.0, 80.0, 160.0)
    assert rates["teacher"] == published["images_per_s"]["teacher"]  # not measured: published
    calls, cf = on_h100["calls"], on_h100["camera_frames"]
    assert on_h100["gpu_hours"]["detector"] == round(calls["detector"] / 50.0 / 3600, 4)
    seeds = calls["segmenter"] - cf
    assert on_h100["gpu_hours"]["segmenter"] == round((cf / 80.0 + seeds / 160.0) / 3600, 4)
    assert "measured on NVIDIA H100 80GB HBM3" in on_h100["text"]
    # Another GPU: the measured figures scaled by the GPU factors.
    on_a100 = _dry_run(lerobot_dataset_root, tmp_path / "d", "a100")
    assert on_a100["images_per_s"]["detector"] == round(50.0 * GPU_FACTOR["a100"] / GPU_FACTOR["h100"], 1)
    assert "scaled x0.50 from H100" in on_a100["text"]


def test_a_broken_or_foreign_figures_file_is_named_not_used(tmp_path):
    from sam3d.annotate.pipeline.dryrun import gpu_key, measured_rates

    path = tmp_path / "annotate_stages.json"
    assert measured_rates("h100", path) == ({}, None)  # no file: published figures, no note
    path.write_text("{not json")
    rates, note = measured_rates("h100", path)
    assert rates == {} and "unreadable" in note and str(path) in note
    stage = {"camera_frames_per_s": 10.0, "outside_forward": 0.1, "frames": 16, "seconds": 1.6}
    path.write_text(
        json.dumps({"models": "real", "device": "cuda", "gpu": "NVIDIA GH200", "stages": {"detector": stage}})
    )
    rates, note = measured_rates("h100", path)
    assert rates == {} and "without a known factor" in note
    assert [gpu_key(n) for n in ("NVIDIA A100-SXM4-80GB", "NVIDIA L40S", "NVIDIA L4", "Tesla T4")] == [
        "a100",
        "l40s",
        "l4",
        "t4",
    ]
