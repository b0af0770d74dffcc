"""SIGKILL at 10 random moments: every resume completes, the store verifies, and it is byte-identical to an
uninterrupted run (manifest creation time and the run summary's timings aside).

Each run is a real separate process killed with SIGKILL. The processes are forked from a forkserver
that has already imported torch, transformers and lerobot, so a run costs its own work and model
loading, not the 5 s of imports a fresh interpreter would add to each of the 21 runs.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import random
import signal
import sys
import time
from functools import partial
from pathlib import Path

from pipeline_helpers import diff_stores, verify_code

PRELOAD = [
    "torch",
    "transformers",
    "lerobot.datasets.lerobot_dataset",
    "sam3d.annotate.pipeline.run",
    "sam3d.annotate.pipeline.build",
    "sam3d.annotate.grounding.step",
    "sam3d.annotate.teacher.teacher",
    "pipeline_helpers",
]
N_STARTUP_KILLS = 3  # of the 10: the others land after the store's manifest exists


def annotate_child(dataset: str, out: str) -> None:
    """The child: `run()` exactly as `sam3d annotate DATASET --out OUT --preset tiny` calls it. What it
    prints (a traceback included) is appended to OUT.log, beside the store."""
    log = os.open(f"{out}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    summary = run(
        AnnotateConfig(dataset=dataset, out=Path(out), preset="tiny", progress=False),
        echo=partial(print, flush=True),
    )
    sys.exit(0 if summary["verify"] == 0 else 1)


def _log_tail(out: Path, lines: int = 25) -> str:
    log = Path(f"{out}.log")
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:]) if log.exists() else "(no log)"


def _phase(out: Path) -> str:
    if not (out / "manifest.json").exists():
        return "before-manifest"
    journal = (out / "journal.jsonl").read_text() if (out / "journal.jsonl").exists() else ""
    done = journal.count('"event":"done"')
    return "complete" if (out / "annotate_summary.json").exists() else f"mid-run ({done} done)"


def test_sigkill_at_random_moments_then_resume(tmp_path, small_dataset, reference_store):
    os.environ["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)

    def start(out: Path):
        p = ctx.Process(target=annotate_child, args=(str(small_dataset), str(out)))
        p.start()
        return p

    # Start the server (its preload is paid once, here), then the uninterrupted run in a child like the
    # others: its duration spans the kill moments.
    warm = ctx.Process(target=os.getpid)
    warm.start()
    warm.join()
    t0 = time.perf_counter()
    p = start(tmp_path / "uninterrupted")
    startup = None
    while p.is_alive():
        if startup is None and (tmp_path / "uninterrupted" / "manifest.json").exists():
            startup = time.perf_counter() - t0  # models loaded, dataset opened, store created
        time.sleep(0.01)
    p.join()
    duration = time.perf_counter() - t0
    assert p.exitcode == 0, _log_tail(tmp_path / "uninterrupted")
    assert diff_stores(tmp_path / "uninterrupted", reference_store) == []

    rng = random.Random(20240609)
    phases = []
    work = duration - (startup or 0.0)  # the episodes and the final verify, after the store exists
    for i in range(10):
        out = tmp_path / f"kill{i}"
        p = start(out)
        if i < N_STARTUP_KILLS:
            # Start-up (model loading, the dataset opened, the store created): from half-way through it to
            # its end, one random moment in each part of that span.
            lo = 0.5 * (startup or 0.0)
            moment = lo + (i + rng.random()) / N_STARTUP_KILLS * ((startup or 0.0) - lo)
            time.sleep(moment)
        else:
            # The work itself: once this run has written its manifest (start-up times vary from run to run
            # on a loaded machine, so a clock measured on another run would land most kills before it), one
            # random moment in each part of the uninterrupted run's remaining time.
            while p.is_alive() and not (out / "manifest.json").exists():
                time.sleep(0.005)
            j = i - N_STARTUP_KILLS
            moment = (j + rng.random()) / (10 - N_STARTUP_KILLS) * work
            time.sleep(moment)
        # ProcessLookupError: it finished first (forkserver children are reaped by the server).
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGKILL)
        p.join()
        phases.append(_phase(out))
        # Resume: the same command, run to the end.
        p = start(out)
        p.join()
        assert p.exitcode == 0, (
            f"resume after a kill at {moment:.2f} s ({phases[-1]}) failed:\n{_log_tail(out)}"
        )
        assert verify_code(out) == 0
        assert diff_stores(out, reference_store) == [], f"kill at {moment:.2f} s ({phases[-1]})"
    # The kills must have hit the work itself, not only start-up.
    assert sum(ph.startswith("mid-run") for ph in phases) >= 3, phases
