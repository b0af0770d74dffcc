"""`sam3d eval libero`: rollouts in LIBERO's simulator under openpi's protocol.

Protocol (openpi `examples/libero/main.py`): per suite its 10 tasks, 50 trials per task, trial i starting
from the benchmark's fixed initial state i; 10 no-op wait steps for the objects to settle; then the policy,
queried every 5 steps (the first 5 actions of each predicted chunk are executed); at most 220 / 280 / 300 /
520 policy steps (spatial / object / goal / long); success when the task's goal predicate holds. Cameras
render at 256 px; images are rotated 180 degrees into the datasets' orientation and pi0 resizes them to 224.
Environment seed 7 on every reset, so an episode's outcome does not depend on which episodes ran before.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sam3d.schemas.fileio import atomic_write
from sam3d.train.eval import libero_env as le
from sam3d.train.eval.results import EpisodeJournal, EpisodeResult, libero_table, summarise

FULL_TRIALS = 50
FULL_TASKS = 10


class Policy(Protocol):
    def reset(self) -> None: ...
    def act(self, obs: dict[str, Any], instruction: str) -> np.ndarray: ...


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


def run(cfg: LiberoEvalConfig, policy: Policy | None = None) -> dict[str, Any]:
    """Evaluate; writes `episodes.jsonl`, `results.json`, `table.md` and `videos/` under `cfg.out`; returns the
    results dict. `policy` defaults to the checkpoint `cfg.policy` loaded through lerobot."""
    le.prepare_libero()
    if policy is None:
        from sam3d.train.eval.policy import LerobotRunner, load_policy

        policy = LerobotRunner(*load_policy(cfg.policy, cfg.device, n_action_steps=cfg.replan_steps))
    cfg.out.mkdir(parents=True, exist_ok=True)
    # The policy's own input size (pi0 resizes the 256 px renders to it: 224 for pi0).
    settings = cfg.settings() | {"input_size": getattr(policy, "input_size", None)}
    journal = EpisodeJournal(cfg.out / "episodes.jsonl", settings)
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
    table_tasks = {s: [(t.task_id, t.name, t.instruction) for t in ts] for s, ts in plan.items()}
    total = sum(len(ts) for ts in plan.values()) * cfg.trials

    def write_outputs() -> dict[str, Any]:
        results = summarise(journal.done.values(), table_tasks, settings)
        atomic_write(cfg.out / "results.json", json.dumps(results, indent=1) + "\n")
        atomic_write(cfg.out / "table.md", libero_table(results, cfg.label))
        return results

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("success {task.fields[rate]}"),
        TimeRemainingColumn(),
        disable=not cfg.progress,
    )
    with progress:
        bar = progress.add_task("LIBERO", total=total, completed=len(journal.done), rate="-")
        for suite, tasks in plan.items():
            steps = cfg.max_steps or le.MAX_STEPS[suite]
            for rank, task in enumerate(tasks):
                todo = [i for i in range(cfg.trials) if (suite, task.task_id, i) not in journal.done]
                if not todo:
                    continue
                env = le.make_task_env(suite, task.task_id, cfg.resolution, episode_length=steps)
                try:
                    for i in todo:
                        progress.update(bar, description=f"{suite} task {task.task_id} trial {i}")
                        video = cfg.out / "videos" / f"{suite}_task{task.task_id:02d}_trial{i:02d}.mp4"
                        record = rank < cfg.videos and i == 0
                        res = rollout(env, policy, task, i, steps, cfg.seed, video if record else None)
                        journal.append(res)
                        done = [r for r in journal.done.values() if r.suite == suite]
                        progress.update(
                            bar, advance=1, rate=f"{100 * sum(r.success for r in done) / len(done):.1f}%"
                        )
                finally:
                    env.close()
                write_outputs()
    return write_outputs()


def rollout(
    env,
    policy: Policy,
    task: le.TaskSpec,
    init_state: int,
    max_steps: int,
    seed: int,
    video: Path | None = None,
) -> EpisodeResult:
    """One episode from fixed initial state `init_state`; the env's reset already ran the wait steps."""
    obs = le.reset_to(env, init_state, seed)
    policy.reset()
    frames = [_video_frame(obs)] if video else None
    success, t = False, 0
    while t < max_steps:
        action = np.asarray(policy.act(obs, task.instruction), dtype=np.float32)
        obs, _, terminated, _, info = env.step(action)
        t += 1
        if frames is not None:
            frames.append(_video_frame(obs))
        if terminated:  # the goal predicate holds (or robosuite's 1000-step horizon, never reached here)
            success = bool(info.get("is_success"))
            break
    rel = None
    if video and frames:
        from lerobot.utils.io_utils import write_video

        video.parent.mkdir(parents=True, exist_ok=True)
        tmp = video.with_name(f".{video.stem}.tmp.mp4")
        write_video(tmp, frames, fps=20)  # LIBERO's control rate
        tmp.replace(video)
        rel = f"videos/{video.name}"
    return EpisodeResult(task.suite, task.task_id, init_state, success, t, task.instruction, rel)


def _video_frame(obs: dict[str, Any]) -> np.ndarray:
    """Agent view and wrist view side by side, upright (the datasets' orientation)."""
    px = obs["pixels"]
    return np.concatenate([le.dataset_view(px[k]) for k in le.CAMERAS.values() if k in px], axis=1)


def config_dict(cfg: LiberoEvalConfig) -> dict[str, Any]:
    d = asdict(cfg)
    return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}
