"""`sam3d annotate DATASET --out DIR`: stage one end to end (see `sam3d.annotate.pipeline`).

Exit codes: 0 done (the store verifies complete; with --shard, this shard's episodes are done and the
store is consistent); 2 bad input (options, dataset, mapping, models, an output folder that cannot take
the run), with nothing half-written; 1 an episode failed during annotation (the store stays resumable:
fix the cause and rerun the same command) or the store does not verify.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

EXIT_FAILED, EXIT_BAD_INPUT = 1, 2


class Executor(StrEnum):
    local = "local"
    ray = "ray"


class Llm(StrEnum):
    rules = "rules"
    openai = "openai"
    local = "local"


class TeacherMode(StrEnum):
    full = "full"
    crop = "crop"


class TokenDtype(StrEnum):
    float16 = "float16"
    float32 = "float32"
    int8 = "int8"


app = typer.Typer(add_completion=False)


@app.command("annotate")
def annotate_cmd(
    dataset: str = typer.Argument(
        ...,
        help="A LeRobot v3 dataset root or hub repo id, a ROS 1/2 bag, an MCAP file, a folder of them "
        "(with --mapping), or a CALVIN split folder.",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="The feature store folder to write (or resume)."),
    preset: str = typer.Option(
        "default",
        help="Models: 'tiny' (tiny random-weight real architectures: tests, demo) or 'default' "
        "(Grounding DINO base, SAM2.1 hiera-large, --teacher required).",
    ),
    episodes: str = typer.Option(None, help="Episodes to annotate, START:STOP (e.g. 0:100), START: or N."),
    overwrite: bool = typer.Option(
        False, help="Replace a store in --out made with other settings (the step cache is kept and reused)."
    ),
    shard: str = typer.Option(
        "0/1",
        help="RANK/WORLD: annotate every WORLD-th selected episode from RANK "
        "(job arrays; all shards share --out).",
    ),
    executor: Executor = typer.Option(
        Executor.local,
        help="local: this process; ray: a Ray Data actor pool "
        "(RAY_ADDRESS to join a cluster, else a local one).",
    ),
    workers: int = typer.Option(1, help="Ray actors, each with its own copy of the models (one per GPU)."),
    gpus_per_worker: float = typer.Option(0.0, help="GPUs each Ray actor reserves (1 on a GPU node)."),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Print episodes, frames, model calls and GPU-hours per stage and the store "
        "size; run nothing, write nothing.",
    ),
    gpu: str = typer.Option(
        "h100", help="--dry-run: the GPU to estimate for (a100, h100, h200, l40s, a10g, l4, t4)."
    ),
    mapping: Path = typer.Option(
        None,
        help="Topic mapping (TOML) for bag / MCAP inputs; "
        "`sam3d ingest inspect FILE --mapping-out M.toml` proposes one.",
    ),
    camera: list[str] = typer.Option(
        None,
        "--camera",
        help="Camera feature key to annotate (repeatable; default: every camera, in the dataset's order).",
    ),
    device: str = typer.Option("auto", help="Model device: auto (cuda if present), cpu, cuda, cuda:1 ..."),
    dtype: str = typer.Option(
        "auto", help="Model dtype: auto (bf16 on GPU, fp32 on CPU), float32, bfloat16."
    ),
    llm: Llm = typer.Option(
        Llm.rules,
        help="Subtask decomposition: rules (default), openai (any "
        "OpenAI-compatible endpoint) or local (a transformers causal LM).",
    ),
    llm_model: str = typer.Option(None, help="--llm openai: the model name the endpoint serves."),
    llm_url: str = typer.Option(
        "http://127.0.0.1:8000/v1",
        help="--llm openai: the endpoint's base URL (API key from $OPENAI_API_KEY).",
    ),
    llm_model_path: Path = typer.Option(None, help="--llm local: a transformers causal LM folder."),
    llm_fallback: bool = typer.Option(
        False, help="When an LLM answer stays invalid, use the rules (recorded)."
    ),
    detector: str = typer.Option(None, help="Grounding DINO hub id or local folder (default: the preset's)."),
    segmenter: str = typer.Option(None, help="SAM2.1 hub id or local folder (default: the preset's)."),
    box_threshold: float = typer.Option(0.35, help="Grounding DINO box score threshold."),
    text_threshold: float = typer.Option(0.25, help="Grounding DINO text threshold."),
    redetect_every: int = typer.Option(25, help="Re-run the detector every K frames of a subtask."),
    batch_size: int = typer.Option(16, help="Frames per model forward (detector, SAM2 image, teacher)."),
    tau: float = typer.Option(
        0.5, help="Token-mask rule: a token cell counts when the mask covers >= tau of it."
    ),
    dilation: int = typer.Option(
        0, help="Token-mask rule: cells of dilation (never into letterbox padding)."
    ),
    teacher: str = typer.Option(
        None,
        help="Teacher folder (`sam3d teacher convert`) or a timm DINOv2-reg "
        ".safetensors file (default: the preset's; required with --preset default).",
    ),
    teacher_mode: TeacherMode = typer.Option(
        TeacherMode.full,
        help="full: the whole frame (tokens align with the student grid); crop: SAM 3D's 1.2x mask-box crop.",
    ),
    teacher_projection: bool = typer.Option(False, help="Apply SAM 3D's learned projection to the tokens."),
    token_dtype: TokenDtype = typer.Option(TokenDtype.float16, help="Stored target dtype."),
    step_cache: Path = typer.Option(
        None, help="Step-output cache folder (default DIR/step_cache); may be shared between stores."
    ),
    models_dir: Path = typer.Option(
        None,
        help="--preset tiny: where the tiny models are built "
        "(default $SAM3D_CACHE/models or ~/.cache/sam3d/models).",
    ),
    progress: bool = typer.Option(True, help="Show the progress display (--no-progress for logs)."),
) -> None:
    """Annotate DATASET into the feature store DIR: subtasks -> detection -> SAM2 masks -> teacher tokens.

    Resumable: rerun the same command after a kill and it continues from the journal. Writes
    DIR/annotate_summary.json and runs `sam3d verify DIR` at the end."""
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.plan import EpisodeRange, Shard

    try:
        cfg = AnnotateConfig(
            dataset=dataset,
            out=out,
            mapping=mapping,
            preset=preset,
            episodes=EpisodeRange.parse(episodes) if episodes else EpisodeRange(),
            shard=Shard.parse(shard),
            executor=executor.value,
            workers=workers,
            gpus_per_worker=gpus_per_worker,
            overwrite=overwrite,
            dry_run=dry_run,
            gpu=gpu,
            step_cache=step_cache,
            models_dir=models_dir,
            device=device,
            dtype=dtype,
            cameras=tuple(camera) if camera else None,
            progress=progress,
            llm=llm.value,
            llm_model=llm_model,
            llm_url=llm_url,
            llm_model_path=llm_model_path,
            llm_fallback=llm_fallback,
            detector=detector,
            segmenter=segmenter,
            box_threshold=box_threshold,
            text_threshold=text_threshold,
            redetect_every=redetect_every,
            batch_size=batch_size,
            tau=tau,
            dilation=dilation,
            teacher=teacher,
            teacher_mode=teacher_mode.value,
            teacher_projection=teacher_projection,
            token_dtype=token_dtype.value,
        )
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    raise typer.Exit(main(cfg))


def main(cfg) -> int:
    """Run and map errors to exit codes, printing each as one clear line (no traceback for user errors)."""
    import sys

    from sam3d.annotate.pipeline.run import run

    try:
        result = run(cfg, echo=typer.echo)
    except KeyboardInterrupt:
        typer.echo(f"interrupted; rerun the same command to resume from {cfg.out}", err=True)
        return 130
    except Exception as e:  # noqa: BLE001 - classified below; unknown errors re-raise with their traceback
        code = classify(e)
        if code is None:
            raise
        typer.echo(f"error: {e}", err=True)
        _verify_after_error(cfg)
        sys.stderr.flush()
        return code
    if cfg.dry_run:
        return 0
    code = result["verify"]
    if code == 0 or (code == 3 and cfg.shard.world > 1):  # other shards still at work
        return 0
    return EXIT_FAILED


def _verify_after_error(cfg) -> None:
    """`sam3d verify` runs at the end of every annotate, a failed one too, when it left a store."""
    from pathlib import Path

    if cfg.dry_run or not (Path(cfg.out) / "manifest.json").is_file():
        return
    from sam3d.schemas.verify import verify_store

    report = verify_store(cfg.out)
    verdict = {0: "complete", 3: "incomplete (resumable)", 1: "CORRUPT"}[report.exit_code]
    typer.echo(
        f"sam3d verify {cfg.out}: {verdict} ({report.episodes_done}/{report.episodes_planned} episodes)",
        err=True,
    )
    if report.exit_code == 3:
        typer.echo("fix the cause and rerun the same command: it resumes from the journal", err=True)


def classify(e: BaseException) -> int | None:
    """The exit code of a known error, None for a bug (shown with its traceback)."""
    from sam3d.annotate.ingest.base import IngestError
    from sam3d.annotate.pipeline.annotator import AnnotateError
    from sam3d.annotate.pipeline.config import ConfigError
    from sam3d.annotate.pipeline.plan import PlanError
    from sam3d.annotate.pipeline.run import OutputError
    from sam3d.device import DeviceError
    from sam3d.schemas.store import StoreError
    from sam3d.schemas.version import IncompatibleStoreError

    bad_input = (
        ConfigError,
        PlanError,
        OutputError,
        IngestError,
        StoreError,
        IncompatibleStoreError,
        DeviceError,
    )
    try:
        from sam3d.annotate.grounding.models import ModelLoadError
        from sam3d.annotate.teacher.weights import TeacherError

        bad_input += (ModelLoadError, TeacherError)
    except ImportError:
        pass
    if isinstance(e, AnnotateError):
        cause = e.__cause__
        # A bad input discovered mid-run (a corrupt video frame, a NaN) is still bad input.
        return EXIT_BAD_INPUT if isinstance(cause, bad_input) else EXIT_FAILED
    if isinstance(e, bad_input):
        return EXIT_BAD_INPUT
    try:
        from sam3d.annotate.subtasks.decompose import DecompositionError

        if isinstance(e, DecompositionError):
            return EXIT_FAILED
    except ImportError:
        pass
    return None
