"""`sam3d eval libero`: rollouts in LIBERO's simulator under openpi's protocol.

Protocol (openpi `examples/libero/main.py`): per suite its 10 tasks, 50 trials per task, trial i starting
from the benchmark's fixed initial state i; 10 no-op wait steps for the objects to settle; then the policy,
queried every 5 steps (the first 5 actions of each predicted chunk are executed); at most 220 / 280 / 300 /
520 policy steps (spatial / object / goal / long); success when the task's goal predicate holds. Cameras
render at 256 px; images are rotated 180 degrees into the datasets' orientation and pi0 resizes them to 224.
Environment seed 7 on every reset, and the policy's flow noise drawn from a generator seeded by the trial, so
an episode's outcome does not depend on which episodes ran before or beside it: `workers` simulator
processes (`libero_workers.py`) give exactly the results of one.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sam3d.schemas.fileio import atomic_write
from sam3d.train.eval import libero_env as le
from sam3d.train.eval.libero_workers import Job, Policy, run_episodes
from sam3d.train.eval.results import EpisodeJournal, EpisodeResult, libero_table, summarise

FULL_TRIALS = 50
FULL_TASKS = 10


@dataclass(frozen=True)
class LiberoEvalConfig:
    policy: Path
    out: Path
    suites: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    trials: int = FULL_TRIALS
    tasks: tuple[int, ...] | None = None  # None: all tasks of each suite
    max_steps: int | None = None  # None: openpi's per-suite limit
    replan_steps: int = 5
    videos: int = 3  # per suite: the first trial of the first `videos` tasks
    device: str = "auto"
    seed: int = le.SEED
    resolution: int = le.ENV_RESOLUTION
    label: str = "ours (this run)"
    workers: int = 1  # simulator processes; the results do not depend on it (not in `settings`)
    progress: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def settings(self) -> dict[str, Any]:
        """What makes two runs comparable (the journal refuses to mix runs that differ in any of these)."""
        full = (
            self.trials >= FULL_TRIALS
            and self.tasks is None
            and self.max_steps is None
            and self.replan_steps == 5
        )
        return {
            "policy": str(Path(self.policy).resolve()),
            "policy_sha256": _weights_digest(self.policy),
            "trials_per_task": self.trials,
            "tasks": list(self.tasks) if self.tasks is not None else "all",
            "max_steps": {s: self.max_steps or le.MAX_STEPS[s] for s in self.suites},
            "replan_steps": self.replan_steps,
            "num_steps_wait": le.NUM_STEPS_WAIT,
            "seed": self.seed,
            "policy_noise": "per trial",  # seeded by (seed, suite, task, trial); before: torch's global RNG
            "resolution": self.resolution,
            "full_protocol": full,
        }


def _weights_digest(policy: Path) -> str | None:
    from sam3d.train.eval.policy import CheckpointError, checkpoint_dir

    try:
        f = checkpoint_dir(policy) / "model.safetensors"
    except CheckpointError:
        return None
    h = hashlib.sha256()
    with open(f, "rb") as fh:
        while block := fh.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def run(
    cfg: LiberoEvalConfig,
    policy: Policy | None = None,
    on_episode: Callable[[EpisodeResult, tuple[float, float, float]], None] | None = None,
) -> dict[str, Any]:
    """Evaluate; writes `episodes.jsonl`, `results.json`, `table.md` and `videos/` under `cfg.out`; returns the
    results dict. `policy` defaults to the checkpoint `cfg.policy` loaded through lerobot. `on_episode(result,
    (start, reset_done, end))` sees each episode of this run as it finishes (monotonic times)."""
    le.prepare_libero()
    if cfg.workers < 1:
        raise ValueError(f"--workers {cfg.workers}: at least 1")
    plan: dict[str, list[le.TaskSpec]] = {}
    for suite in cfg.suites:
        tasks = le.suite_tasks(suite)
        ids = cfg.tasks if cfg.tasks is not None else range(len(tasks))
        bad = [i for i in ids if not 0 <= i < len(tasks)]
        if bad:
            raise ValueError(f"{suite} has tasks 0..{len(tasks) - 1}; --tasks {bad} do not exist")
        plan[suite] = [tasks[i] for i in ids]
        short = [t for t in plan[suite] if t.n_init_states < cfg.trials]
        if short:
            raise ValueError(
                f"{suite} task {short[0].task_id} has {short[0].n_init_states} initial states; "
                f"--trials {cfg.trials} is more"
            )
    if policy is None:
        from sam3d.train.eval.policy import LerobotRunner, load_policy

        policy = LerobotRunner(*load_policy(cfg.policy, cfg.device, n_action_steps=cfg.replan_steps))
    # Everything above can refuse the run; only now is --out written (bad input leaves no folder). A journal
    # of other settings is refused before anything in the folder changes.
    # The policy's own input size (pi0 resizes the 256 px renders to it: 224 for pi0).
    settings = cfg.settings() | {"input_size": getattr(policy, "input_size", None)}
    cfg.out.mkdir(parents=True, exist_ok=True)
    journal = EpisodeJournal(cfg.out / "episodes.jsonl", settings)
    table_tasks = {s: [(t.task_id, t.name, t.instruction) for t in ts] for s, ts in plan.items()}
    total = sum(len(ts) for ts in plan.values()) * cfg.trials

    def write_outputs() -> dict[str, Any]:
        results = summarise(journal.done.values(), table_tasks, settings)
        atomic_write(cfg.out / "results.json", json.dumps(results, indent=1) + "\n")
        atomic_write(cfg.out / "table.md", libero_table(results, cfg.label))
        return results

    # The protocol's order: suite by suite, task by task, trial by trial (workers take the next one free).
    jobs = []
    for suite, tasks in plan.items():
        steps = cfg.max_steps or le.MAX_STEPS[suite]
        for rank, task in enumerate(tasks):
            for i in range(cfg.trials):
                if (suite, task.task_id, i) in journal.done:
                    continue
                video = cfg.out / "videos" / f"{suite}_task{task.task_id:02d}_trial{i:02d}.mp4"
                record = rank < cfg.videos and i == 0
                jobs.append(
                    Job(
                        suite,
                        task.task_id,
                        task.instruction,
                        i,
                        steps,
                        cfg.seed,
                        cfg.resolution,
                        video if record else None,
                    )
                )
    left = Counter((j.suite, j.task_id) for j in jobs)

    from sam3d import console

    began = time.monotonic()
    finished = 0
    fields = {"rate": "-", "speed": "-", "eta": "-", "now": ""}

    def show(advance: int = 0) -> None:
        bar.update(
            completed=bar.completed + advance,
            status=f"success {fields['rate']}, {fields['speed']} ep/min, ETA (all suites) {fields['eta']}"
            + (f", now {fields['now']}" if fields["now"] else ""),
        )

    def on_start(job: Job) -> None:
        fields["now"] = f"{job.suite} task {job.task_id} trial {job.init_state}"
        show()

    def on_done(res: EpisodeResult, span: tuple[float, float, float]) -> None:
        nonlocal finished
        journal.append(res)
        finished += 1
        per_min = 60 * finished / max(time.monotonic() - began, 1e-9)
        done = [r for r in journal.done.values() if r.suite == res.suite]
        fields["rate"] = f"{100 * sum(r.success for r in done) / len(done):.1f}%"
        fields["speed"] = f"{per_min:.2f}"
        fields["eta"] = _hms(60 * (total - len(journal.done)) / per_min)
        show(advance=1)  # the count and its figures in one update: a printed line never mixes the two
        left[(res.suite, res.task_id)] -= 1
        if not left[(res.suite, res.task_id)]:
            write_outputs()  # after every task, as its last trial lands
        if on_episode is not None:
            on_episode(res, span)

    with console.progress(
        "LIBERO", total=total, unit="episode", initial=len(journal.done), enabled=cfg.progress
    ) as bar:
        run_episodes(jobs, policy, cfg.workers, on_start=on_start, on_done=on_done)
    return write_outputs()


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def config_dict(cfg: LiberoEvalConfig) -> dict[str, Any]:
    d = asdict(cfg)
    return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}
