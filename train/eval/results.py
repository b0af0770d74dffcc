"""Evaluation results on disk: per-episode records, per-task and per-suite success, and the paper's tables.

Pure code (no simulator, no torch), so the table can be rebuilt from a results JSON anywhere. The episode
journal (`episodes.jsonl`) is appended one line per finished episode, so a killed evaluation resumes where it
stopped; `results.json` and `table.md` are rewritten atomically after every task.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sam3d.schemas.fileio import atomic_write

SUITE_ORDER = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
SUITE_TITLES = {
    "libero_spatial": "Spatial",
    "libero_object": "Object",
    "libero_goal": "Goal",
    "libero_10": "Long",
}

# Table 1 of the paper (LIBERO success rate, %, 500 episodes per suite). The pi0 row is openpi's own report
# of pi0 fine-tuned 30k steps on LIBERO (openpi examples/libero/README.md at 7cf5f60), which the paper cites.
PAPER_LIBERO: dict[str, dict[str, float]] = {
    "pi0 (paper)": {"libero_spatial": 96.8, "libero_object": 98.8, "libero_goal": 95.8, "libero_10": 85.2},
    "SAM3D-VLA (paper)": {
        "libero_spatial": 99.2,
        "libero_object": 99.7,
        "libero_goal": 99.1,
        "libero_10": 98.4,
    },
}
PAPER_LIBERO_AVG = {"pi0 (paper)": 94.2, "SAM3D-VLA (paper)": 99.1}

# CALVIN ABC->D, the paper's numbers (success % with >= k subtasks done, k = 1..5; average length), 500 chains.
PAPER_CALVIN: dict[str, tuple[list[float], float]] = {
    "SAM3D-VLA (paper)": ([96.2, 89.1, 80.5, 73.6, 71.6], 4.11),
}


@dataclass(frozen=True)
class EpisodeResult:
    suite: str
    task_id: int
    init_state: int
    success: bool
    steps: int  # policy steps taken (after the wait steps)
    instruction: str = ""
    video: str | None = None

    def key(self) -> tuple[str, int, int]:
        return (self.suite, self.task_id, self.init_state)


@dataclass
class TaskSummary:
    task_id: int
    name: str
    instruction: str
    trials: int = 0
    successes: int = 0
    episodes: list[dict[str, Any]] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0


class EpisodeJournal:
    """`episodes.jsonl`: one line per finished episode, headed by the run's settings. A rerun with the same
    settings skips what is done; other settings are refused (they would mix two protocols in one table)."""

    def __init__(self, path: Path, settings: dict[str, Any]):
        self.path = path
        self.settings = settings
        self.done: dict[tuple[str, int, int], EpisodeResult] = {}
        if path.exists():
            lines = path.read_text().split("\n")
            head = json.loads(lines[0]) if lines and lines[0] else {}
            if head.get("settings") != settings:
                raise ValueError(
                    f"{path}: an evaluation with other settings is already here "
                    f"({_diff(head.get('settings', {}), settings)}); use another --out folder"
                )
            # The last piece is '' (a complete file) or a line cut off by a kill mid-write.
            for line in lines[1:-1]:
                r = EpisodeResult(**json.loads(line))
                self.done[r.key()] = r
            if lines[-1]:
                # Drop a cut-off last line so the next append starts on a fresh one.
                atomic_write(path, "\n".join(lines[:-1]) + "\n")
        else:
            atomic_write(path, json.dumps({"settings": settings}, sort_keys=True) + "\n")

    def append(self, r: EpisodeResult) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(asdict(r), sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.done[r.key()] = r


def _diff(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys) or "format"


def summarise(
    episodes: Iterable[EpisodeResult], tasks: dict[str, list[tuple[int, str, str]]], settings: dict[str, Any]
) -> dict[str, Any]:
    """Results JSON: per suite, per task (trials, successes, rate, episodes) and the suite rate; the average
    over the suites that were run. `tasks[suite]` = [(task_id, name, instruction)] of the tasks evaluated."""
    by_key: dict[tuple[str, int], TaskSummary] = {}
    for suite, items in tasks.items():
        for tid, name, instr in items:
            by_key[(suite, tid)] = TaskSummary(tid, name, instr)
    for e in sorted(episodes, key=lambda r: r.key()):
        t = by_key.get((e.suite, e.task_id))
        if t is None:
            continue
        t.trials += 1
        t.successes += int(e.success)
        t.episodes.append(
            {"init_state": e.init_state, "success": e.success, "steps": e.steps}
            | ({"video": e.video} if e.video else {})
        )
    suites: dict[str, Any] = {}
    for suite in tasks:
        ts = [by_key[(suite, tid)] for tid, _, _ in tasks[suite]]
        trials, succ = sum(t.trials for t in ts), sum(t.successes for t in ts)
        suites[suite] = {
            "trials": trials,
            "successes": succ,
            "success_rate": succ / trials if trials else 0.0,
            "tasks": [
                {
                    "task_id": t.task_id,
                    "name": t.name,
                    "instruction": t.instruction,
                    "trials": t.trials,
                    "successes": t.successes,
                    "success_rate": t.success_rate,
                    "episodes": t.episodes,
                }
                for t in ts
            ],
        }
    rates = [s["success_rate"] for s in suites.values() if s["trials"]]
    return {
        "benchmark": "libero",
        "settings": settings,
        "suites": suites,
        "average_success_rate": sum(rates) / len(rates) if rates else None,
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def libero_table(results: dict[str, Any], label: str = "ours (this run)") -> str:
    """Markdown in the layout of the paper's Table 1 (Spatial, Object, Goal, Long, Avg., success %), the
    paper's rows beside ours; then per-task success for each suite that was run."""
    s = results["suites"]
    settings = results.get("settings", {})
    head = "| Method | " + " | ".join(SUITE_TITLES[k] for k in SUITE_ORDER) + " | Avg. |"
    lines = [head, "|" + "---|" * (len(SUITE_ORDER) + 2)]
    for name, row in PAPER_LIBERO.items():
        lines.append(
            f"| {name} | "
            + " | ".join(f"{row[k]:.1f}" for k in SUITE_ORDER)
            + f" | {PAPER_LIBERO_AVG[name]:.1f} |"
        )
    ours = [(_pct(s[k]["success_rate"]) if k in s and s[k]["trials"] else "-") for k in SUITE_ORDER]
    all_run = all(k in s and s[k]["trials"] for k in SUITE_ORDER)
    avg = _pct(results["average_success_rate"]) if all_run else "-"
    lines.append(f"| **{label}** | " + " | ".join(ours) + f" | {avg} |")
    out = ["# LIBERO success rate (%)", "", *lines, ""]
    trials = {k: v["trials"] for k, v in s.items()}
    note = (
        f"Ours: {settings.get('policy', '?')}; episodes per suite {trials}; "
        f"{settings.get('trials_per_task', '?')} trials per task, replan every {settings.get('replan_steps', '?')} "
        f"steps, {settings.get('num_steps_wait', '?')} wait steps, max steps {settings.get('max_steps', '?')}, "
        f"seed {settings.get('seed', '?')}."
    )
    out.append(note)
    if not settings.get("full_protocol", False):
        out.append("")
        out.append(
            "**Not the paper's protocol** (fewer trials, tasks or steps than 50 x 10 per suite at openpi's "
            "step limits): not comparable with the rows above."
        )
    for k in SUITE_ORDER:
        if k not in s:
            continue
        out += [
            "",
            f"## {SUITE_TITLES[k]} ({k}): {_pct(s[k]['success_rate'])} % of {s[k]['trials']}",
            "",
            "| Task | Instruction | Success | Trials | % |",
            "|---|---|---|---|---|",
        ]
        for t in s[k]["tasks"]:
            out.append(
                f"| {t['task_id']} | {t['instruction']} | {t['successes']} | {t['trials']} | {_pct(t['success_rate'])} |"
            )
    return "\n".join(out) + "\n"


def calvin_summary(chain_lengths: list[int], n_compare: int = 500) -> dict[str, Any]:
    """CALVIN metrics from completed-subtask counts per chain (0..5): success rate of >= k for k = 1..5 and
    the average length, over all chains and over the first `n_compare` (the paper's 500)."""

    def stats(xs: list[int]) -> dict[str, Any]:
        n = len(xs)
        rates = [sum(x >= k for x in xs) / n if n else 0.0 for k in range(1, 6)]
        return {"chains": n, "success_rate_at": rates, "average_length": sum(rates)}

    return {
        "benchmark": "calvin",
        "all": stats(chain_lengths),
        f"first_{n_compare}": stats(chain_lengths[:n_compare]),
    }


def calvin_table(summary: dict[str, Any], label: str = "ours (this run)", n_compare: int = 500) -> str:
    lines = [
        "# CALVIN ABC->D",
        "",
        "| Method | chains | 1 | 2 | 3 | 4 | 5 | Avg. Len |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, (rates, avg) in PAPER_CALVIN.items():
        lines.append(f"| {name} | 500 | " + " | ".join(f"{r:.1f}" for r in rates) + f" | {avg:.2f} |")
    for key, tag in ((f"first_{n_compare}", f"first {n_compare}"), ("all", "all")):
        st = summary[key]
        lines.append(
            f"| **{label}**, {tag} | {st['chains']} | "
            + " | ".join(_pct(r) for r in st["success_rate_at"])
            + f" | {st['average_length']:.2f} |"
        )
    return "\n".join(lines) + "\n"
