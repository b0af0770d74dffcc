"""`run(config)`: one `sam3d annotate` invocation, from the dataset to a verified store and its summary.

1. Check the output folder (a new folder, a store to resume, or `--overwrite`), open the dataset
   (converting a bag / MCAP / CALVIN input once into `DIR/dataset`), select the episodes.
2. `--dry-run`: print the estimate and stop; nothing is written.
3. Build the steps (models loaded once), write or check the manifest, repair the journal after a kill.
4. Annotate what the journal does not list as done (this shard's part), each episode written atomically
   and journalled by this process alone.
5. Once every planned episode is done, rewrite the journal canonically (so a store finished after kills,
   by shards or by Ray workers is byte-identical to an uninterrupted run), verify, write the summary.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import time
from pathlib import Path
from typing import Any

from sam3d import console
from sam3d.annotate.pipeline import journal
from sam3d.annotate.pipeline.cache import DEFAULT_DIR as DEFAULT_CACHE_DIR
from sam3d.annotate.pipeline.config import AnnotateConfig, ConfigError
from sam3d.annotate.pipeline.dataset import ensure_lerobot, open_view, select_present
from sam3d.annotate.pipeline.output import STORE_FILES, check_out, clear_store, leave_as_found, open_writer
from sam3d.annotate.pipeline.summary import (
    SUMMARY,
    Progress,
    RunTotals,
    build_summary,
    format_summary,
    read_records,
    record_path,
)
from sam3d.errors import EXIT_BAD_INPUT, exit_code_of
from sam3d.schemas import layout
from sam3d.schemas.fileio import atomic_write, remove_temporaries
from sam3d.schemas.manifest import Manifest, StudentGrid, TokenPackSpec
from sam3d.schemas.store import StoreError, read_manifest


def _manifest(cfg: AnnotateConfig, view, selection, cameras, steps, grid) -> Manifest:
    from importlib.metadata import version

    from sam3d.annotate.pipeline.build import token_rule

    teacher = steps[-1]
    return Manifest(
        package_version=version("sam3d-vla"),
        source=view.source,
        fps=view.fps,
        episodes=selection,
        cameras=list(cameras),
        student_grid=grid,
        teacher=teacher.spec(),
        token_mask=token_rule(cfg),
        token_pack=TokenPackSpec(dtype=cfg.token_dtype, per_token_scale=cfg.token_dtype == "int8"),
        steps=[s.record() for s in steps],
    )


def run(cfg: AnnotateConfig, echo=print) -> dict[str, Any]:
    """Annotate `cfg.dataset` into `cfg.out`; returns the summary (or, with dry_run, the estimate).

    Bad input (exit 2) found before the store's manifest is written leaves `--out` as it was found: a
    folder this run created is removed, and in a folder that was there, what this run added (the lock,
    a conversion) is removed."""
    out = Path(cfg.out)
    found = {p.name for p in out.iterdir()} if out.is_dir() else None
    try:
        return _run(cfg, echo)
    except BaseException as e:
        if exit_code_of(e) == EXIT_BAD_INPUT:
            leave_as_found(out, found)
        raise


def _check_instructions(step, view, episodes: list[int]) -> None:
    """Decompose every selected episode's instruction with the rules before anything is written: one they
    cannot turn into subtasks with a target is bad input (exit 2) naming the episode, the instruction and
    the ways out. An LLM's or VLM's answers are asked for during the run instead (they cost calls)."""
    from sam3d.annotate.subtasks.rules import NoTargetError

    if step.decomposer.describe().get("backend") != "rules":
        return
    seen: dict[str, list[int]] = {}
    for e in episodes:
        seen.setdefault(view.episodes[e].task.strip(), []).append(e)
    for task, eps in seen.items():
        try:
            step.decomposer.decompose(task)
        except NoTargetError as err:
            # An episode with dataset spans (LeRobot 0.6 subtask rows, CALVIN windows) decomposes their
            # texts instead of its task: the run decides for those.
            bad = [ep.episode_index for ep in view.episodes_of(eps) if not _has_spans(ep)]
            if bad:
                more = f" (and {len(bad) - 1} more episode(s) with this task)" if len(bad) > 1 else ""
                raise NoTargetError(f"{view.root} episode {bad[0]}{more}: {err}") from None


def _has_spans(episode) -> bool:
    return sum(1 for s in (getattr(episode, "spans", None) or ()) if getattr(s, "text", "").strip()) >= 2


def _run(cfg: AnnotateConfig, echo) -> dict[str, Any]:
    started = time.time()
    out = Path(cfg.out)
    check_out(out, cfg.overwrite)
    root, repo_id, kind, ds_root = ensure_lerobot(
        cfg.dataset, out, cfg.mapping, convert=not cfg.dry_run, echo=echo
    )
    if root is None and repo_id is None:  # a dry run over a bag / MCAP not converted yet
        return _dry_run_unconverted(cfg, echo)
    view = open_view(
        root,
        repo_id,
        kind,
        ds_root,
        str(Path(cfg.dataset).resolve()) if repo_id is None else cfg.dataset,
        state_key=cfg.state_key,
        action_key=cfg.action_key,
    )
    selection = select_present(
        cfg.episodes, view, view.source.path or view.source.repo_id or cfg.dataset, echo
    )
    unknown = [c for c in cfg.cameras or () if c not in view.cameras]
    if unknown:
        raise ConfigError(
            f"--camera-keys {unknown[0]}: not a camera of {view.root} (cameras: {', '.join(view.cameras)})"
        )
    # The dataset's order whatever the option's: the order lerobot gives pi0's image inputs.
    cameras = tuple(c for c in view.cameras if c in cfg.cameras) if cfg.cameras else view.cameras
    mine = cfg.shard.select(selection)
    grid = StudentGrid()

    if cfg.dry_run:
        from sam3d.annotate.pipeline.dryrun import estimate, format_estimate

        coverage, meta_bytes = _measured_density(out)
        dim = 1024 if cfg.preset != "tiny" else 128
        est = estimate(
            view,
            mine,
            cameras,
            cfg,
            coverage,
            meta_bytes,
            {"float16": 2, "float32": 4, "int8": 1.03}[cfg.token_dtype],
            dim,
        )
        echo(format_estimate(est, cfg.preset))
        return est

    from sam3d.annotate.pipeline.build import build_steps, build_subtask_step, model_paths

    subtask_step = build_subtask_step(cfg)
    _check_instructions(subtask_step, view, mine)
    plan = None
    if cfg.edits is not None:
        from sam3d.annotate.review.apply import plan_for_run

        plan = plan_for_run(cfg, out, view, selection, subtask_step)
    if cfg.overwrite and out.is_dir() and {p.name for p in out.iterdir()} & STORE_FILES:
        echo(f"--overwrite: removing the store in {out} (the step cache is kept)")
        clear_store(out)
    paths = model_paths(cfg)
    ray_mode = cfg.executor == "ray"
    # The driver needs the steps' records (weight hashes, teacher spec) for the manifest; in Ray mode the
    # actors load their own copies on their devices, the driver's stays on the CPU.
    steps = build_steps(cfg.replace(device="cpu") if ray_mode else cfg, paths, grid, subtasks=subtask_step)
    manifest = _manifest(cfg, view, selection, cameras, steps, grid)
    out.mkdir(parents=True, exist_ok=True)
    with journal.journal_lock(out):
        if journal.repair(out):
            echo(f"{out / layout.JOURNAL}: dropped a line cut off by a killed run")
        writer = open_writer(out, manifest)
    planned = list(writer.manifest.episodes)
    done_before = set(writer.done)
    # An edits file re-runs the finished episodes whose subtasks, boundaries or targets it changed.
    todo = [e for e in mine if e not in done_before or (plan is not None and e in plan.rerun)]
    if len(todo) < len(mine):
        echo(f"resuming: {len(mine) - len(todo)} of {len(mine)} episodes already done, {len(todo)} to go")

    totals = RunTotals()

    def on_start(e: int) -> None:
        with journal.journal_lock(out):
            writer.begin_episode(e)

    def write(result) -> None:
        t0 = time.perf_counter()
        result.write_pending()
        atomic_write(
            record_path(out, result.episode_index),
            (json.dumps(result.record, sort_keys=True) + "\n").encode(),
        )
        with journal.journal_lock(out):
            writer.write_episode(result.subtasks, result.rows, result.tokens)
        totals.add(result, time.perf_counter() - t0)
        if plan is not None and result.episode_index in plan.rerun:
            plan.ran[result.episode_index] = dict(result.ran, camera_frames=len(result.rows))
        progress.update(totals)

    with Progress(len(todo), enabled=cfg.progress, echo=echo) as progress, BackgroundWriter(write) as bg:
        if ray_mode:
            from sam3d.annotate.pipeline.executors import run_ray

            del steps  # the actors hold the models
            blob = pickle.dumps((cfg, paths, view.root, view.source.fingerprint, cameras, grid))
            run_ray(blob, todo, on_start, bg.submit, workers=cfg.workers, gpus_per_worker=cfg.gpus_per_worker)
        else:
            from sam3d.annotate.pipeline.annotator import EpisodeAnnotator
            from sam3d.annotate.pipeline.cache import StepCache
            from sam3d.annotate.pipeline.executors import run_local

            annotator = EpisodeAnnotator(
                steps,
                StepCache(cfg.step_cache_dir),
                view.source.fingerprint,
                cameras,
                plan.reviser(subtask_step) if plan else None,
                plan.previous(out) if plan else None,
            )
            run_local(annotator, view.episodes_of, todo, on_start, bg.submit)

    return finish(cfg, out, selection, planned, totals, echo, started, plan)


class BackgroundWriter:
    """Writes finished episodes on one thread, in the order they were submitted, while the models work on
    the next episode: serialising and fsyncing an episode's files costs no model time. At most `depth`
    results wait (bounded memory); a write's error is raised in the submitting thread."""

    def __init__(self, write, depth: int = 2):
        import queue
        import threading

        self._write, self._q = write, queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="sam3d-write", daemon=True)

    def __enter__(self) -> BackgroundWriter:
        self._thread.start()
        return self

    def _loop(self) -> None:
        while (item := self._q.get()) is not None:
            if self._error is None:
                try:
                    self._write(item)
                except BaseException as err:  # raised again in the submitting thread
                    self._error = err

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def submit(self, result) -> None:
        self._raise()
        self._q.put(result)

    def __exit__(self, *exc) -> None:
        self._q.put(None)  # drain what was submitted, even when unwinding from an error
        self._thread.join()
        if exc[0] is None:
            self._raise()


def finish(
    cfg: AnnotateConfig,
    out: Path,
    selection: list[int],
    planned: list[int],
    totals: RunTotals,
    echo,
    started: float | None = None,
    plan=None,
) -> dict:
    """Canonical journal (when complete), verify, summary. `started`: when this run began (`time.time()`);
    `plan`: the edits applied (`annotate.review.apply.EditPlan`), whose marks go in the journal and the
    manifest once the store is complete."""
    from sam3d.schemas.store import done_episodes, read_journal
    from sam3d.schemas.verify import verify_store

    with journal.journal_lock(out):
        complete = journal.canonicalise(out, planned, plan.edits.rejected if plan is not None else None)
        if complete and plan is not None:
            m = read_manifest(out)
            atomic_write(out / layout.MANIFEST, m.model_copy(update={"edits": plan.record()}).to_json())
        if complete:  # every writer is done: what is left of killed writes goes
            remove_temporaries(out, skip=(DEFAULT_CACHE_DIR,))
            if started is not None:
                _clear_cache_leftovers(Path(cfg.step_cache_dir), started)
    report = verify_store(out)
    for p in report.problems:  # problems are shown even with --quiet
        console.warn(str(p))
    done = set(done_episodes(read_journal(out)[0]))
    summary = build_summary(
        out,
        selection,
        done,
        totals,
        {
            "verify": report.exit_code,
            "complete": complete,
            "config": cfg.to_json_dict(),
            # A partial local copy's episodes that were not there (files missing): not annotated.
            "absent_episodes": report.absent_episodes,
        },
    )
    if plan is not None:
        lengths = {e: r["frames"] for e, r in read_records(out, plan.rerun).items()}
        summary["edits"] = {
            "file": str(plan.path),
            "sha256": plan.sha256,
            "recomputed": {str(e): why for e, why in plan.rerun.items()},
            "marked": {str(e): m for e, m in plan.marked.items()},
            "rejected": plan.edits.rejected,
            "ran": {str(e): r for e, r in plan.ran.items()},  # model calls each re-run episode took
        }
    with journal.journal_lock(out):  # shards finishing together: one summary write at a time
        atomic_write(out / SUMMARY, (json.dumps(summary, indent=1) + "\n").encode())
    echo(format_summary(summary))
    if plan is not None:
        echo("\n".join(plan.lines(lengths)))
    verdict = {0: "complete", 3: "incomplete (resumable)", 1: "CORRUPT"}[report.exit_code]
    echo(f"sam3d verify {out}: {verdict} ({report.episodes_done}/{report.episodes_planned} episodes)")
    return summary


def _clear_cache_leftovers(cache: Path, started: float) -> None:
    """Remove the temporary files a killed run left in the step cache. Their names are unique (several
    stores sharing a cache may write one entry at once), so a resume never writes over them. Only files
    last written before this run began go: a write in flight elsewhere is milliseconds old."""
    for tmp in cache.rglob("*" + layout.TMP_SUFFIX):
        with contextlib.suppress(OSError):  # gone already: its writer renamed it, or another run removed it
            if tmp.stat().st_mtime < started:
                tmp.unlink()


def _measured_density(out: Path) -> tuple[float, float]:
    """(object-token coverage of the grid, metadata bytes per camera-frame) from an existing store's
    finished episodes, else the defaults (10 %: about what LIBERO's cameras give; 120 bytes)."""
    try:
        from sam3d.schemas.store import done_episodes, read_journal

        done = done_episodes(read_journal(out)[0])
        manifest = read_manifest(out)
    except (StoreError, ValueError, OSError):
        return 0.10, 120.0
    rows = sum(e.rows for e in done.values())
    if not rows:
        return 0.10, 120.0
    tokens = sum(e.tokens for e in done.values())
    frames_bytes = sum((out / layout.episode_path("frames", e)).stat().st_size for e in done)
    return tokens / (rows * manifest.student_grid.tokens_per_camera), frames_bytes / rows


def _dry_run_unconverted(cfg: AnnotateConfig, echo) -> dict:
    """--dry-run over a bag / MCAP / CALVIN input: count episodes and frames through ingest's reader
    (time sync, no image decode) instead of converting."""
    from sam3d.annotate.ingest import open_source
    from sam3d.annotate.pipeline.dataset import DatasetView, EpisodeInfo
    from sam3d.annotate.pipeline.dryrun import estimate, format_estimate

    src = open_source(cfg.dataset, cfg.mapping)
    episodes, cams, fps, start = {}, (), 0.0, 0
    for i, ep in enumerate(src.episodes()):
        episodes[i] = EpisodeInfo(i, ep.length, start, ep.instruction)
        start += ep.length
        cams, fps = ep.camera_keys, ep.fps
    view = DatasetView(Path(cfg.dataset), None, None, fps, tuple(cams), episodes, {})  # type: ignore[arg-type]
    selection = cfg.episodes.select(sorted(episodes), cfg.dataset)
    cameras = tuple(cfg.cameras) if cfg.cameras else view.cameras
    est = estimate(
        view,
        cfg.shard.select(selection),
        cameras,
        cfg,
        0.10,
        120.0,
        {"float16": 2, "float32": 4, "int8": 1.03}[cfg.token_dtype],
        1024 if cfg.preset != "tiny" else 128,
    )
    echo(format_estimate(est, cfg.preset))
    return est
