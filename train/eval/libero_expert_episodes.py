"""Expert LIBERO episodes with the simulator's truth beside them, and the expert's success rate.

`write_expert_dataset` rolls the scripted expert (`libero_expert`) out on a suite's pick-and-place tasks
from the benchmark's fixed initial states and writes a LeRobot v3 dataset in the LIBERO datasets' layout
(`libero_rollouts.features`, lerobot's own writer), and per episode `sim_truth/` (`sam3d.schemas.sim_truth`):
both cameras' instance labels of every object the instruction names, each stage's grasp and release frames
from the finger pads' contacts, a press's touches, and LIBERO's own success check at the end.

Variants (each a separate episode): `plain` (the task as LIBERO states it), `regrasp` (the first object
is let go over its start mid-carry and grasped again), `press` (between the first two pick-and-places, the
hand closes on nothing and presses a fixture, the table when the scene has no other). `success_rates`
runs the plain expert without rendering.

    python -m sam3d.train.eval.libero_expert_episodes OUT --suite object --tasks 0 1 2 [--episodes 1]
    python -m sam3d.train.eval.libero_expert_episodes rates.json --suite object --tasks 0 1 2 --success 3
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sam3d import console
from sam3d.schemas.sim_truth import SimTruth, write_truth
from sam3d.schemas.sim_truth import Stage as TruthStage
from sam3d.train.eval import libero_env as le
from sam3d.train.eval.libero_expert import Expert, Scene, Stage, goal_stages, owner_of
from sam3d.train.eval.libero_rollouts import dataset_frame, new_dataset
from sam3d.train.eval.libero_setup import LiberoUnavailable
from sam3d.train.eval.libero_truth import CAMERA_NAMES, ContactLog, InstanceCamera

VARIANTS = ("plain", "regrasp", "press")
MAX_EXPERT_STEPS = 900


@dataclass(frozen=True)
class Planned:
    stages: list[Stage]
    instruction: str
    phrases: dict[str, str]


def phrase(name: str) -> str:
    """`akita_black_bowl_1` -> "akita black bowl"; `basket_1_contain_region` -> "basket"."""
    words = [w for w in name.split("_") if not w.isdigit()]
    for cut in ("contain", "top", "cook", "heating", "back", "region", "side"):
        if cut in words:
            words = words[: words.index(cut)]
    return " ".join(words)


def _pressable(inner: Any, first: Stage) -> str:
    """What the press variant presses: a fixture of the scene other than its table (a stove, a cabinet),
    else the first stage's goal (a basket's rim, a plate)."""
    names = list(inner.obj_body_id)
    fixture = next((f for f in inner.fixtures_dict if "table" not in f and "floor" not in f), None)
    return fixture or owner_of(str(first.goal), names) or first.obj


def plan_episode(inner: Any, variant: str, instruction: str) -> Planned | None:
    """The stages of an episode of `variant`, its instruction and the phrase of each named object; None
    when the task is not pick-and-place (or the variant does not apply: press needs two picks)."""
    names = list(inner.obj_body_id)
    stages = goal_stages(inner.parsed_problem, names)
    if stages is None:
        return None
    objects = [s.obj for s in stages]
    if variant == "regrasp":
        stages = [replace(stages[0], regrasp=True)] + stages[1:]
    elif variant == "press":
        if len(stages) < 2:
            return None
        stages = [stages[0], Stage("press", _pressable(inner, stages[0]))] + stages[1:]
        clauses = [
            f"press the {phrase(s.obj)}"
            if s.kind == "press"
            else f"put the {phrase(s.obj)} {'in' if 'contain' in str(s.goal) else 'on'} the {phrase(s.goal)}"
            for s in stages
        ]
        instruction = " and ".join(clauses)
    for s in stages:  # every object the instruction names: what is moved or pressed, and where it goes
        for name in (s.obj, s.goal and owner_of(s.goal, names)):
            if name and name not in objects:
                objects.append(name)
    return Planned(stages, instruction, {o: phrase(o) for o in objects})


def stage_truth(log: ContactLog, stages: list[Stage]) -> list[TruthStage]:
    """Each stage's window from the contacts: a pick from its object's first grasp to its last release
    (taken after the previous stage's window), a press from the first touch to the last."""
    out: list[TruthStage] = []
    after = 0
    for s in stages:
        runs = [r for r in log.runs("held" if s.kind == "pick" else "touch", s.obj) if r[0] >= after]
        if runs:
            start, end = runs[0][0], runs[-1][1]
            after = end
        else:
            start, end = after, -1
        kind = "grasp" if s.kind == "pick" else "contact"
        grasps = [(int(a), int(b)) for a, b in runs] if s.kind == "pick" else []
        out.append(TruthStage(kind=kind, object=s.obj, goal=s.goal, start=start, end=end, grasps=grasps))
    return out


def _success(inner: Any, stages: list[Stage]) -> bool:
    """LIBERO's own predicates for every pick stage (the task's `_check_success` for its own goal)."""
    picks = [s for s in stages if s.kind == "pick"]
    goal = {(p[1], p[2]): p[0] for p in inner.parsed_problem["goal_state"] if len(p) == 3}
    return all(bool(inner._eval_predicate([goal.get((s.obj, s.goal), "on"), s.obj, s.goal])) for s in picks)


def run_expert(
    env: Any, obs: dict, planned: Planned, seed: int, on_frame=None, max_steps: int = MAX_EXPERT_STEPS
) -> tuple[ContactLog, bool]:
    """Run the expert from the env's current state (`obs`, as the reset returned it). `on_frame(obs,
    action)` is called before each step with the observation the action is taken from; without it the
    cameras are not rendered. The contact log has one entry per frame, of the state the frame shows.
    -> (contact log, LIBERO's success check at the end)."""
    inner = env._env.env
    pressable = [s.obj for s in planned.stages if s.kind == "press"]
    log = ContactLog(inner, [s.obj for s in planned.stages if s.kind == "pick"], pressable)
    for steps, action in enumerate(Expert(Scene(inner), planned.stages, seed).actions()):
        if steps >= max_steps:
            break
        log.record()
        log.states.append(le.robot_state(obs))
        log.actions.append(action)
        if on_frame is not None:
            on_frame(obs, action)
        obs, _, _, _, _ = le.step(env, action, observe=on_frame is not None)
    return log, _success(inner, planned.stages)


@dataclass(frozen=True)
class EpisodeReport:
    suite: str
    task_id: int
    init_state: int
    variant: str
    success: bool
    frames: int


def _record(ds: Any, env: Any, obs: dict, planned: Planned, seed: int, max_steps: int) -> tuple:
    """One rendered expert episode into the dataset `ds` (not saved yet). -> (contact log, success,
    {camera feature key: `T H W` labels})."""
    objects = list(planned.phrases)
    labels: dict[str, list[np.ndarray]] = {key: [] for key in CAMERA_NAMES.values()}
    seg = InstanceCamera(env._env.env, le.ENV_RESOLUTION)

    def frame(obs: dict, action: np.ndarray) -> None:
        ds.add_frame(dataset_frame(obs, action, planned.instruction))
        for cam, key in CAMERA_NAMES.items():
            labels[key].append(seg.labels(cam, objects))

    try:
        log, ok = run_expert(env, obs, planned, seed, frame, max_steps)
    finally:
        seg.close()
    return log, ok, {k: np.stack(v) for k, v in labels.items()}


def write_expert_dataset(
    root: str | Path,
    suite: str,
    task_ids: tuple[int, ...],
    episodes_per_task: int = 1,
    variants: tuple[str, ...] = ("plain",),
    seed: int = 0,
    repo_id: str = "sam3d/libero-expert",
    progress: bool = True,
    max_steps: int = MAX_EXPERT_STEPS,
) -> list[EpisodeReport]:
    """Expert episodes (trial i from fixed initial state i, each variant that applies) of `suite`'s
    pick-and-place tasks as a LeRobot v3 dataset at `root` (must not exist), with `sim_truth/` beside
    them. Tasks that are not pick-and-place are skipped; an episode stops after `max_steps` frames (a
    short one for tests). -> one report per episode written."""
    root = Path(root)
    ds, tasks = new_dataset(root, suite, task_ids, repo_id)
    reports: list[EpisodeReport] = []
    total = len(task_ids) * episodes_per_task * len(variants)
    with console.progress(f"expert episodes {suite}", total=total, unit="episode", enabled=progress) as bar:
        for tid in task_ids:
            env = le.make_task_env(suite, tid, episode_length=MAX_EXPERT_STEPS + 10)
            try:
                for ep in range(episodes_per_task):
                    for variant in variants:
                        obs = le.reset_to(env, ep % tasks[tid].n_init_states)
                        inner = env._env.env
                        planned = plan_episode(inner, variant, tasks[tid].instruction)
                        if planned is None:
                            bar.advance()
                            continue
                        seed_ = seed * 1000 + tid * 10 + ep
                        log, ok, labels = _record(ds, env, obs, planned, seed_, max_steps)
                        episode_index = ds.meta.total_episodes
                        ds.save_episode()
                        length = len(log.held)
                        truth = SimTruth(
                            episode_index=episode_index,
                            source="libero",
                            suite=suite,
                            task_id=tid,
                            init_state=ep % tasks[tid].n_init_states,
                            instruction=planned.instruction,
                            length=length,
                            cameras=list(labels),
                            objects=list(planned.phrases),
                            phrases=planned.phrases,
                            stages=stage_truth(log, planned.stages),
                            success=ok,
                            variant=variant,
                        )
                        write_truth(root, truth, labels)
                        reports.append(EpisodeReport(suite, tid, truth.init_state, variant, ok, length))
                        bar.advance()
            finally:
                env.close()
    ds.finalize()
    return reports


def success_rates(suite: str, task_ids: tuple[int, ...], states: int, progress: bool = True) -> dict:
    """The plain expert on each pick-and-place task from its first `states` fixed initial states, without
    rendering: {"tasks": {task_id: [success per state]}, "skipped": [task ids not pick-and-place],
    "success_rate": over all trials}."""
    tasks = le.suite_tasks(suite)
    out: dict[str, Any] = {"tasks": {}, "skipped": []}
    with console.progress(
        f"expert {suite}", total=len(task_ids) * states, unit="trial", enabled=progress
    ) as bar:
        for tid in task_ids:
            env = le.make_task_env(suite, tid, episode_length=MAX_EXPERT_STEPS + 10)
            try:
                for s in range(min(states, tasks[tid].n_init_states)):
                    obs = le.reset_to(env, s)
                    planned = plan_episode(env._env.env, "plain", tasks[tid].instruction)
                    if planned is None:
                        out["skipped"].append(tid)
                        break
                    _, ok = run_expert(env, obs, planned, tid * 10 + s)
                    out["tasks"].setdefault(tid, []).append(bool(ok))
                    bar.advance()
            finally:
                env.close()
    trials = [x for v in out["tasks"].values() for x in v]
    out["success_rate"] = float(np.mean(trials)) if trials else float("nan")
    out["trials"] = len(trials)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Expert LIBERO episodes with the simulator's truth beside them.")
    p.add_argument("out", type=Path, help="dataset folder to create (must not exist)")
    p.add_argument("--suite", default="object", choices=sorted(le.SUITES), help="LIBERO suite")
    p.add_argument("--tasks", type=int, nargs="+", default=[0], help="task ids of the suite")
    p.add_argument("--episodes", type=int, default=1, help="episodes per task (trial i: initial state i)")
    p.add_argument("--variants", default="plain", help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--seed", type=int, default=0, help="seed of the expert")
    p.add_argument(
        "--success",
        type=int,
        default=0,
        metavar="STATES",
        help="instead: the expert's success rate from the first STATES initial states of each task, blind "
        "(no camera rendered), written as JSON to OUT",
    )
    a = p.parse_args(argv)
    if a.success:
        with console.library_log(a.out.with_suffix(".log")):
            rates = success_rates(le.SUITES[a.suite], tuple(a.tasks), a.success)
        a.out.write_text(json.dumps(rates, indent=1))
        per_task = {t: f"{sum(v)}/{len(v)}" for t, v in rates["tasks"].items()}
        console.result(
            f"{a.suite}: expert success {100 * rates['success_rate']:.1f}% of {rates['trials']} trials "
            f"{per_task}; not pick-and-place: {rates['skipped']}; wrote {a.out}"
        )
        return
    variants = tuple(v.strip() for v in a.variants.split(",") if v.strip())
    if not variants or any(v not in VARIANTS for v in variants):
        p.error(f"--variants: choose from {', '.join(VARIANTS)}")
    log = a.out.parent / f"{a.out.name}.expert.log"
    try:
        with console.library_log(log):
            reports = write_expert_dataset(
                a.out, le.SUITES[a.suite], tuple(a.tasks), a.episodes, variants, a.seed
            )
    except (LiberoUnavailable, FileExistsError, ValueError) as e:
        raise SystemExit(f"error: {e}") from e
    ok = sum(r.success for r in reports)
    console.result(
        f"wrote {len(reports)} expert episodes ({ok} successful) to {a.out} (library output {log})"
    )


if __name__ == "__main__":
    main()
