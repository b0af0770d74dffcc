"""`sam3d annotate DATASET --out DIR`: stage one end to end (see `sam3d.annotate.pipeline`).

Exit codes: 0 done (the store verifies complete; with --shard, this shard's episodes are done and the
store is consistent); 2 bad input (options, dataset, mapping, models, an output folder that cannot take
the run, an instruction the rules cannot turn into subtasks), with nothing half-written: no --out folder
left behind (or the one found, as it was found), or a store that verifies incomplete; 1 an episode
failed during annotation (the store stays resumable: fix the cause and rerun the same command) or the
store does not verify.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from sam3d import console
from sam3d.annotate.pipeline.config import AnnotateConfig
from sam3d.annotate.pipeline.plan import EpisodeRange, Shard
from sam3d.annotate.subtasks.cli import LLM_HELP
from sam3d.errors import EXIT_FAILED, EXIT_INTERRUPTED, exit_code_of
from sam3d.shell import DEVICE_HELP, cache_help, command_from, config_from, fail, user_errors

app = typer.Typer(add_completion=False)

# Every option of `sam3d annotate`, in --help order, with its help; its type and default are the
# AnnotateConfig field's (the LLM ones shared with `sam3d subtasks`).
OPTIONS = {
    "dataset": typer.Argument(
        help="A LeRobot v3 dataset root or hub repo id, a ROS 1/2 bag, an MCAP file, a folder of them "
        "(with --mapping), or a CALVIN split folder."
    ),
    "out": typer.Option("--out", "-o", help="The feature store folder to write (or resume)."),
    "preset": "Models: 'tiny' (tiny random-weight real architectures: tests, demo) or 'default' "
    "(Grounding DINO base, SAM2.1 hiera-large, --teacher required).",
    "episodes": "Episodes to annotate, START:STOP (e.g. 0:100), START: or N.",
    "overwrite": "Replace a store in --out made with other settings (the step cache is kept and reused).",
    "shard": "RANK/WORLD: annotate every WORLD-th selected episode from RANK (job arrays; all shards share --out).",
    "executor": "local: this process; ray: a Ray Data actor pool (RAY_ADDRESS to join a cluster, else a local one).",
    "workers": "Ray actors, each with its own copy of the models (one per GPU).",
    "gpus_per_worker": "GPUs each Ray actor reserves (1 on a GPU node).",
    "dry_run": typer.Option(
        "--dry-run",
        help="Print episodes, frames, model calls and GPU-hours per stage and the store size; run nothing, "
        "write nothing.",
    ),
    "gpu": "--dry-run: the GPU to estimate for (a100, h100, h200, l40s, a10g, l4, t4).",
    "mapping": "Topic mapping (TOML) for bag / MCAP inputs; "
    "`sam3d ingest inspect FILE --mapping-out M.toml` proposes one.",
    "cameras": typer.Option(
        "--camera-keys",
        "--camera",
        help="Camera feature keys to annotate, any key (repeatable or comma-separated; default: every video "
        "or image feature, in the dataset's order, the order pi0 takes them).",
    ),
    "state_key": "Dataset feature that is the state (default: observation.state, then state, then the only "
    "float vector that looks like a state).",
    "action_key": "Dataset feature that is the action (default: action, then actions, then the only float "
    "vector named like an action).",
    "device": DEVICE_HELP,
    "dtype": "Model dtype: auto (bf16 on GPU, fp32 on CPU), float32, bfloat16.",
    "instruction": LLM_HELP["instruction"],
    "task_map": LLM_HELP["task_map"],
    "edits": "Edits file (TOML, `sam3d review` writes one) of per-episode corrections: rejections, subtasks, "
    "boundaries, targets; re-annotates only the episodes whose edits changed (docs/review.md).",
    "llm": LLM_HELP["backend"],
    "llm_vision": LLM_HELP["vision"],
    "llm_model": LLM_HELP["model"],
    "llm_url": LLM_HELP["url"],
    "llm_model_path": LLM_HELP["model_path"],
    "llm_fallback": LLM_HELP["fallback"],
    "max_subtasks": "More subtasks than this for one instruction is an error (rules) or an invalid answer (LLM).",
    "grounding": "models: the detector and SAM2; oracle: the simulator's true masks written beside the "
    "episodes (DATASET/sim_truth/, `sam3d eval annotate`), to check the scoring.",
    "detector": "Grounding DINO hub id or local folder (default: the preset's).",
    "segmenter": "SAM2.1 hub id or local folder (default: the preset's).",
    "box_threshold": "Grounding DINO box score threshold.",
    "text_threshold": "Grounding DINO text threshold.",
    "redetect_every": "Re-run the detector every K frames of a subtask.",
    "batch_size": "Frames per model forward (detector, SAM2 image, teacher).",
    "tau": "Token-mask rule: a token cell counts when the mask covers >= tau of it.",
    "dilation": "Token-mask rule: cells of dilation (never into letterbox padding).",
    "teacher": "Teacher folder (`sam3d teacher convert`) or a timm DINOv2-reg .safetensors file "
    "(default: the preset's; required with --preset default).",
    "token_fallback": "Token-mask rule: a non-empty mask that covers no cell by tau gets its best-covered "
    "cell(s) as tokens (best-covered), or none (none: format 1.0's rule).",
    "teacher_mode": "crop (default): SAM 3D's 1.2x mask-box crop, padded square at 518 px, resampled back to "
    "the student's cells; full: the whole frame.",
    "teacher_inputs": "image: SAM 3D's RGB branch; image+mask: also its mask branch, each token "
    "L2-normalised and concatenated (D_T doubles).",
    "teacher_projection": "Apply SAM 3D's trained projection_nets + idx_emb per branch "
    "(--no-teacher-projection: the DINOv2 tokens alone).",
    "teacher_preset": "Named target settings that override mode, inputs and projection: sam3d (the "
    "defaults) or dinov2-full (full-frame DINOv2, no projection: the baseline for ablations).",
    "token_dtype": "Stored target dtype.",
    "step_cache": "Step-output cache folder (default DIR/step_cache); may be shared between stores.",
    "models_dir": f"--preset tiny: where the tiny models are built (default {cache_help('models')}).",
    "progress": "Show the progress display (--no-progress for logs).",
}


@app.command("annotate")
@command_from(
    AnnotateConfig,
    OPTIONS,
    # Given as text and parsed below, so that a malformed value is a clear exit 2.
    types={"episodes": str | None, "shard": str, "cameras": list[str] | None},
    defaults={"episodes": None, "shard": str(Shard())},
)
def annotate_cmd(**options) -> None:
    """Annotate DATASET into the feature store DIR: subtasks -> detection -> SAM2 masks -> teacher tokens.

    Resumable: rerun the same command after a kill and it continues from the journal. Writes
    DIR/annotate_summary.json and runs `sam3d verify DIR` at the end."""
    episodes, cameras = options["episodes"], options["cameras"]
    # A ValueError here is an option's bad value (a malformed --episodes or --shard): exit 2.
    with user_errors(ValueError):
        cfg = config_from(
            AnnotateConfig,
            options,
            episodes=EpisodeRange.parse(episodes) if episodes else EpisodeRange(),
            shard=Shard.parse(options["shard"]),
            cameras=tuple(k.strip() for c in cameras for k in c.split(",") if k.strip()) if cameras else None,
        )
    raise typer.Exit(main(cfg))


def log_path(cfg: AnnotateConfig) -> Path:
    """Where the libraries' output of a run goes: DIR/annotate/annotate.log, in the run's records folder
    (working state a resume accepts, left out of the store's size)."""
    from sam3d.annotate.pipeline.summary import RECORDS_DIR

    return Path(cfg.out) / RECORDS_DIR / "annotate.log"


def main(cfg: AnnotateConfig) -> int:
    """Run and map errors to exit codes, printing each as one clear line (no traceback for user errors)."""
    from sam3d.annotate.pipeline.run import run
    from sam3d.annotate.pipeline.summary import SUMMARY

    try:
        # A dry run's estimate is its result; a run's lines are progress, its last line says where it went.
        with console.library_log(log_path(cfg)):
            result = run(cfg, echo=console.result if cfg.dry_run else console.say)
    except KeyboardInterrupt:
        console.warn(f"interrupted; rerun the same command to resume from {cfg.out}")
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - a user error gets its exit code; anything else re-raises
        code = exit_code_of(e)
        if code is None:
            raise
        fail(e, code)
        _verify_after_error(cfg)
        sys.stderr.flush()
        return code
    if cfg.dry_run:
        return 0
    code = result["verify"]
    verdict = {0: "complete", 3: "incomplete (resumable)", 1: "CORRUPT"}[code]
    console.result(
        f"store: {cfg.out} ({verdict}, {result['episodes']}/{result['episodes_planned']} episodes); "
        f"summary {Path(cfg.out) / SUMMARY}; library output {log_path(cfg)}"
    )
    if code == 0 or (code == 3 and cfg.shard.world > 1):  # other shards still at work
        return 0
    return EXIT_FAILED


def _verify_after_error(cfg: AnnotateConfig) -> None:
    """`sam3d verify` runs at the end of every annotate, a failed one too, when it left a store."""
    if cfg.dry_run or not (Path(cfg.out) / "manifest.json").is_file():
        return
    from sam3d.schemas.verify import verify_store

    report = verify_store(cfg.out)
    verdict = {0: "complete", 3: "incomplete (resumable)", 1: "CORRUPT"}[report.exit_code]
    console.warn(
        f"sam3d verify {cfg.out}: {verdict} ({report.episodes_done}/{report.episodes_planned} episodes)"
    )
    if report.exit_code == 3:
        console.warn("fix the cause and rerun the same command: it resumes from the journal")
