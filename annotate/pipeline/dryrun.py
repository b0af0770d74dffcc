"""`sam3d annotate --dry-run`: what a run would do and cost, before any model is loaded or frame decoded.

Model calls per stage follow the steps' own rules: the LLM is asked once per distinct instruction (none
with the rules); the detector runs on every `redetect_every`-th frame of each subtask and camera, plus at
most one re-detection per subtask and camera when the tracker loses the object; SAM2 takes one box
prompt per subtask and camera and one video step per camera-frame; the teacher runs on every
camera-frame (an upper bound: frames without a target are skipped). Subtask counts come from the rules
decomposer (cheap, and what the default backend uses).

GPU-hours divide the calls by a per-model throughput on the named GPU. The figures are anchored on
published numbers (`research/teacher_stack.md` section 5 and `DESIGN.md` section 5) and scaled between GPUs
by dense bf16 throughput relative to an A100; they are estimates, to be replaced by measured figures:

| model | images/s on an A100 | anchor |
|---|---|---|
| SAM2.1 hiera-large, video step or box prompt | 39.5 | sam2 README: 39.5 FPS, A100, compiled |
| Grounding DINO base (Swin-B) | 20 | ~5 FPS on a T4 (GroundingDINO #132), a T4 ~1/4 of an A100 |
| SAM 3D DINOv2 ViT-L/14 @518 teacher, bf16 | 125 | ~1 TFLOP/image; DESIGN 5: 150-400 img/s on an H100 |

Measured figures replace the published ones when `python benchmarks/annotate.py --device cuda --real` has
written its file (`figures_path()`, under the cache root): its camera-frames/s of the detector, of SAM2's
video propagation (one per camera-frame) and of SAM2's box prompt (one per seed), pre- and
post-processing included, on the card it names, scaled to the asked GPU by the factors below. A file from
tiny models or a CPU is named and ignored; the teacher keeps its published figure.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

# images/s per model on an A100 (see the table above)
A100_IMAGES_PER_S = {"detector": 20.0, "segmenter": 39.5, "teacher": 125.0}
# dense bf16 throughput relative to an A100 (312 TFLOP/s): H100 SXM 989, H200 989 (faster memory), L40S
# 362, A10G 125 (spec sheets); transformer inference gains less than the peak ratio, hence the discount.
GPU_FACTOR = {"a100": 1.0, "h100": 2.0, "h200": 2.2, "l40s": 0.9, "a10g": 0.35, "l4": 0.3, "t4": 0.25}
LLM_SECONDS_PER_CALL = 2.0  # a hosted or vLLM chat completion of ~200 tokens
# the benchmark's stage -> the estimate's rate it measures
MEASURED_STAGES = {"detector": "detector", "segmenter_video": "segmenter", "segmenter_box": "segmenter_box"}


def figures_path() -> Path:
    """Where `benchmarks/annotate.py --real` writes its stage figures and the dry run reads them."""
    from sam3d.schemas.fileio import cache_root

    return cache_root() / "bench" / "annotate_stages.json"


def gpu_key(name: str | None) -> str | None:
    """A CUDA device name ("NVIDIA H100 80GB HBM3", "NVIDIA A100-SXM4-80GB") -> its `GPU_FACTOR` key, or
    None when no word of it is one."""
    words = set(re.split(r"[^a-z0-9]+", (name or "").lower()))
    return next((k for k in GPU_FACTOR if k in words), None)


def measured_rates(gpu: str, path: Path | None = None) -> tuple[dict[str, float], str | None]:
    """(images/s per estimate rate from the benchmark's file, scaled to `gpu`; a note saying what was used
    or why the file was ignored). No file: ({}, None)."""
    path = path or figures_path()
    if not path.is_file():
        return {}, None
    try:
        fig = json.loads(path.read_text())
        measured = {
            rate: float(fig["stages"][stage]["camera_frames_per_s"])
            for stage, rate in MEASURED_STAGES.items()
            if stage in fig["stages"]
        }
    except (OSError, ValueError, KeyError, TypeError) as e:
        return {}, f"{path}: unreadable ({type(e).__name__}: {e}); published figures used"
    if fig.get("models") != "real" or not str(fig.get("device", "")).startswith("cuda"):
        return {}, (
            f"{path}: figures of {fig.get('models')} models on {fig.get('device')}, not a real-size GPU run; "
            "published figures used"
        )
    key = gpu_key(fig.get("gpu"))
    if key is None:
        return (
            {},
            f"{path}: measured on {fig.get('gpu')!r}, a GPU without a known factor; published figures used",
        )
    scale = GPU_FACTOR[gpu] / GPU_FACTOR[key]
    rates = {rate: v * scale for rate, v in measured.items() if v > 0}
    via = "" if key == gpu else f", scaled x{scale:.2f} from {key.upper()}"
    return rates, f"measured on {fig.get('gpu')} ({fig.get('written', '?')}{via}): {path}"


def estimate(
    view,
    selection: list[int],
    cameras: tuple[str, ...],
    cfg,
    coverage: float,
    meta_bytes: float,
    token_bytes: float,
    dim: int,
) -> dict[str, Any]:
    from sam3d.annotate.subtasks.rules import RuleParseError, decompose_rules

    gpu = cfg.gpu.lower()
    if gpu not in GPU_FACTOR:
        from sam3d.annotate.pipeline.config import ConfigError

        raise ConfigError(f"--gpu {cfg.gpu!r}: unknown GPU (one of {', '.join(sorted(GPU_FACTOR))})")
    n_cam = len(cameras)
    frames = sum(view.episodes[e].length for e in selection)
    cf = frames * n_cam
    n_sub: dict[str, int] = {}
    for e in selection:
        task = view.episodes[e].task
        if task not in n_sub:
            try:
                n_sub[task] = len(decompose_rules(task))
            except RuleParseError:
                n_sub[task] = 1
    detector = segmenter_seeds = 0
    for e in selection:
        ep = view.episodes[e]
        k = max(1, min(n_sub[ep.task], ep.length))
        sub_len = ep.length / k
        detector += n_cam * k * (math.ceil(sub_len / cfg.redetect_every) + 1)
        segmenter_seeds += n_cam * k
    calls = {
        "llm": 0 if cfg.llm == "rules" else len(n_sub),
        "detector": detector,
        "segmenter": cf + segmenter_seeds,
        "teacher": cf,
    }
    rate = {k: v * GPU_FACTOR[gpu] for k, v in A100_IMAGES_PER_S.items()}
    rate["segmenter_box"] = rate["segmenter"]
    measured, figures_note = measured_rates(gpu)
    rate |= measured
    gpu_hours = {k: calls[k] / rate[k] / 3600 for k in ("detector", "teacher")}
    # SAM2: a video step per camera-frame, a box prompt per seed.
    gpu_hours["segmenter"] = (cf / rate["segmenter"] + segmenter_seeds / rate["segmenter_box"]) / 3600
    tokens = coverage * 256 * cf
    size = cf * meta_bytes + tokens * dim * token_bytes
    return {
        "episodes": len(selection),
        "frames": frames,
        "camera_frames": cf,
        "cameras": list(cameras),
        "calls": calls,
        "gpu": gpu,
        "gpu_hours": {k: round(v, 4) for k, v in gpu_hours.items()}
        | {"total": round(sum(gpu_hours.values()), 4)},
        "llm_seconds": calls["llm"] * LLM_SECONDS_PER_CALL,
        "images_per_s": {k: round(v, 1) for k, v in rate.items()},
        "measured": sorted(measured),
        "figures": figures_note,
        "assumed_object_token_coverage": round(coverage, 4),
        "store_bytes_estimate": int(size),
    }


def format_estimate(est: dict[str, Any], preset: str) -> str:
    c, h = est["calls"], est["gpu_hours"]
    lines = [
        f"dry run: {est['episodes']} episodes, {est['frames']} frames, {est['camera_frames']} camera-frames "
        f"({len(est['cameras'])} cameras: {', '.join(est['cameras'])})",
        "model calls:  " + "  ".join(f"{k} {v}" for k, v in c.items()),
        f"GPU-hours on one {est['gpu'].upper()}:  detector {h['detector']:.3f}  segmenter {h['segmenter']:.3f}  "
        f"teacher {h['teacher']:.3f}  total {h['total']:.3f}"
        + (f"  (+ LLM {est['llm_seconds'] / 3600:.3f} h of endpoint time)" if c["llm"] else ""),
        "  at images/s: "
        + "  ".join(f"{k} {v}" for k, v in est["images_per_s"].items())
        + (
            f" ({', '.join(est['measured'])} {est['figures']}; the rest published, scaled by GPU)"
            if est["measured"]
            else " (published figures scaled by GPU; see annotate/pipeline/dryrun.py)"
        ),
        f"store on disk: about {est['store_bytes_estimate'] / 1e9:.3f} GB "
        f"(object-token coverage {100 * est['assumed_object_token_coverage']:.1f} % of the grid)",
    ]
    if est["figures"] and not est["measured"]:
        lines.append(f"note: {est['figures']}")
    if preset == "tiny":
        lines.append(
            "note: --preset tiny runs tiny random-weight models; the GPU figures are for the real ones"
        )
    return "\n".join(lines)
