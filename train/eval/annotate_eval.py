"""`sam3d eval annotate`: stage one on expert simulator episodes, scored against the simulator's truth.

1. Expert episodes (`libero_expert_episodes`) of the suite's pick-and-place tasks are written to
   OUT/episodes/ (LeRobot v3, with sim_truth/ beside them), or a folder of them is read (`--dataset`).
2. `sam3d annotate` runs on them as a subprocess (`python -m sam3d.cli annotate`; stage one is never
   imported here), with the given preset, models and grounding, into OUT/store/.
3. The store is read through `sam3d.schemas` and scored (`annotate_score`): OUT/results.json, OUT/table.md.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sam3d import console
from sam3d.errors import FailedError, UserError
from sam3d.schemas.fileio import atomic_write, atomic_write_json
from sam3d.schemas.sim_truth import has_truth
from sam3d.train.eval.annotate_score import score_store

TINY_NOTE = (
    "--preset tiny: the detector, SAM2 and teacher have random weights; these scores are what random "
    "weights give and say nothing about the real models."
)
CALVIN_NOTE = (
    "--suite calvin: one window per episode, one stage (the instruction's task), so boundary accuracy is n/a; "
    "expert success is the task oracle's verdict on env D's scripted (not expert) rollouts."
)
ORACLE_NOTE = "--grounding oracle: the simulator's true masks through the token rule and teacher."
COLUMNS = [
    ("target_hit_rate", "hit rate"),
    ("mean_iou", "mean IoU"),
    ("wrong_object_rate", "wrong object"),
    ("missed_rate", "missed"),
    ("token_precision", "token P"),
    ("token_recall", "token R"),
    ("boundary_accuracy", "boundary acc."),
    ("crop_coverage", "crop coverage"),
    ("expert_success_rate", "expert success"),
]


class EvalAnnotateError(UserError, ValueError):
    """A bad option or input folder of `sam3d eval annotate`."""


@dataclass(frozen=True)
class AnnotateEvalConfig:
    suite: str  # object | spatial | goal | 10 | calvin
    out: Path = Path("eval_annotate")
    tasks: tuple[int, ...] | None = None  # None: every task of the suite
    episodes: int = 1  # per task; trial i from fixed initial state i
    variants: tuple[str, ...] = ("plain",)
    dataset: Path | None = None  # expert episodes already written (with sim_truth/)
    preset: str | None = None  # None: tiny with the oracle (the masks are the truth's), else default
    grounding: str = "models"
    annotate_args: tuple[str, ...] = field(default_factory=tuple)  # more `sam3d annotate` options
    progress: bool = True
    steps: int = 48  # --suite calvin: frames per window

    @property
    def resolved_preset(self) -> str:
        return self.preset or ("tiny" if self.grounding == "oracle" else "default")


def annotate_command(cfg: AnnotateEvalConfig, dataset: Path, store: Path) -> list[str]:
    cmd = [sys.executable, "-m", "sam3d.cli", "annotate", str(dataset), "--out", str(store)]
    cmd += ["--preset", cfg.resolved_preset, "--grounding", cfg.grounding, *cfg.annotate_args]
    if not cfg.progress:
        cmd.append("--no-progress")
    return cmd


def expert_episodes(cfg: AnnotateEvalConfig) -> Path:
    """The episodes to annotate: `--dataset`, else OUT/episodes (written now, or kept from a run before)."""
    if cfg.dataset is not None:
        if not has_truth(cfg.dataset):
            raise EvalAnnotateError(f"--dataset {cfg.dataset}: no sim_truth/ beside its episodes")
        return cfg.dataset
    root = cfg.out / "episodes"
    marker = cfg.out / "episodes.json"
    wanted = {"suite": cfg.suite, "tasks": cfg.tasks, "episodes": cfg.episodes, "variants": cfg.variants}
    if cfg.suite == "calvin":
        wanted = {"suite": "calvin", "windows": cfg.episodes, "steps": cfg.steps}
    split = root / "training" if cfg.suite == "calvin" else root  # the CALVIN reader's split folder
    if marker.is_file() and json.loads(marker.read_text()).get("request") == json.loads(json.dumps(wanted)):
        return split
    if root.exists():
        raise EvalAnnotateError(
            f"{root} holds other episodes (or an unfinished run); remove it or choose another --out"
        )
    if cfg.suite == "calvin":  # env D's rollouts of the first official chains' first subtasks, with truth
        from sam3d.train.eval.calvin_rollouts import write_rollouts

        with console.library_log(cfg.out / "expert.log"):
            write_rollouts(root, cfg.episodes, cfg.steps, progress=cfg.progress, truth=True)
        atomic_write_json(marker, {"request": wanted})
        return split
    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.libero_expert_episodes import write_expert_dataset

    suite = le.SUITES[cfg.suite]
    tasks = cfg.tasks if cfg.tasks is not None else tuple(range(len(le.suite_tasks(suite))))
    with console.library_log(cfg.out / "expert.log"):
        reports = write_expert_dataset(root, suite, tasks, cfg.episodes, cfg.variants, progress=cfg.progress)
    atomic_write_json(marker, {"request": wanted, "episodes": [asdict(r) for r in reports]})
    return root


def run(cfg: AnnotateEvalConfig) -> dict:
    cfg.out.mkdir(parents=True, exist_ok=True)
    dataset = expert_episodes(cfg)
    store = cfg.out / "store"
    cmd = annotate_command(cfg, dataset, store)
    console.say("running " + " ".join(cmd[1:]))
    rc = subprocess.run(cmd, check=False).returncode
    if rc != 0:
        err = FailedError(f"`sam3d annotate` exited {rc} (its log: {store}/annotate/annotate.log)")
        err.exit_code = rc if rc in (2, 4) else err.exit_code
        raise err
    scores = score_store(store, dataset)
    notes = [TINY_NOTE] if cfg.resolved_preset == "tiny" and cfg.grounding != "oracle" else []
    if cfg.grounding == "oracle":
        notes.append(ORACLE_NOTE)
    if cfg.suite == "calvin":
        notes.append(CALVIN_NOTE)
    results = {
        "suites": {
            s: {**g["all"], "by_kind": {k: v for k, v in g.items() if k != "all"}} for s, g in scores.items()
        },
        "preset": cfg.resolved_preset,
        "grounding": cfg.grounding,
        "notes": notes,
        "command": cmd[1:],
    }
    atomic_write_json(cfg.out / "results.json", results)
    atomic_write(cfg.out / "table.md", table(results))
    return results


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def table(results: dict) -> str:
    head = "| suite | subtasks | episodes | camera-frames | " + " | ".join(c for _, c in COLUMNS) + " |"
    lines = [
        f"Stage one against the simulator's truth (preset {results['preset']}, grounding "
        f"{results['grounding']}).",
        "",
        head,
        "|" + "---|" * (4 + len(COLUMNS)),
    ]
    for suite, s in results["suites"].items():
        for kind, f in [("all", s), *s["by_kind"].items()]:
            cells = [_fmt(f[k]) if k in f else "n/a" for k, _ in COLUMNS]
            if kind != "all":  # boundaries and success are the episode's, given once
                cells[-3], cells[-1] = "", ""
            row = f"| {suite} | {kind} | {f['episodes']} | {f['camera_frames']} | " + " | ".join(cells)
            lines.append(row + " |")
    lines += [""] + [f"Note: {n}" for n in results["notes"]]
    return "\n".join(lines) + "\n"
