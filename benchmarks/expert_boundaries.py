"""Stage one's subtask boundaries on the expert's LIBERO episodes: real physics, not synthetic traces.

    python benchmarks/expert_boundaries.py [--suite 10] [--tasks 0,1,4,7] [--states 2]
        [--variants plain,regrasp,press] [--save traces.npz]

The scripted expert (`sam3d.train.eval.libero_expert`) runs each multi-stage pick-and-place task of the
suite from the first `--states` fixed initial states, blind (no camera is rendered: the assignment reads
only the state and the action), in each variant: plain, regrasp (the first object let go over its start
mid-carry and grasped again), press (the hand closed on nothing presses a fixture, or the table, between
the two pick-and-places). The windows come from the simulator's contacts (`sim_truth`: from the last
release of one stage's object, or a press's last touch, to the first grasp or touch of the next). Stage
one's subtask step (the rule decomposer, the frame assignment) assigns the frames; a boundary is right
when the next subtask starts inside its window. Prints a line per episode and the accuracy per variant;
`--save` writes the traces and windows (the default-tier tests replay them).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def run(suite: str, tasks: list[int], states: int, variants: list[str]) -> list[dict]:
    from sam3d.annotate.subtasks.step import EpisodeInput, SubtaskStep
    from sam3d.schemas.sim_truth import SimTruth
    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.annotate_score import boundary_hits
    from sam3d.train.eval.libero_expert_episodes import (
        MAX_EXPERT_STEPS,
        plan_episode,
        run_expert,
        stage_truth,
    )
    from sam3d.train.eval.libero_rollouts import ACTION_NAMES, STATE_NAMES

    step = SubtaskStep()
    specs = le.suite_tasks(le.SUITES[suite])
    rows = []
    for tid in tasks:
        env = le.make_task_env(le.SUITES[suite], tid, episode_length=MAX_EXPERT_STEPS + 10)
        try:
            for s in range(states):
                for variant in variants:
                    obs = le.reset_to(env, s)
                    planned = plan_episode(env._env.env, variant, specs[tid].instruction)
                    if planned is None or len(planned.stages) < 2:
                        continue
                    log, ok = run_expert(env, obs, planned, tid * 10 + s)
                    state, action = np.stack(log.states), np.stack(log.actions)
                    truth = SimTruth(
                        episode_index=len(rows),
                        source="libero",
                        suite=le.SUITES[suite],
                        task_id=tid,
                        init_state=s,
                        instruction=planned.instruction,
                        length=len(state),
                        cameras=[],
                        objects=list(planned.phrases),
                        phrases=planned.phrases,
                        stages=stage_truth(log, planned.stages),
                        success=ok,
                        variant=variant,
                    )
                    subs = step.subtasks(
                        EpisodeInput(
                            len(rows),
                            planned.instruction,
                            state,
                            action,
                            len(state),
                            state_names=tuple(STATE_NAMES),
                            action_names=tuple(ACTION_NAMES),
                        )
                    )
                    starts = [x.start_frame for x in subs.subtasks[1:]]
                    hit, counted = boundary_hits(truth, starts)
                    row = {
                        "task": tid,
                        "state": s,
                        "variant": variant,
                        "success": ok,
                        "hit": hit,
                        "counted": counted,
                        "starts": starts,
                        "windows": truth.boundary_windows(),
                        "method": subs.assignment,
                        "truth": truth.model_dump(),
                        "state_trace": state,
                        "action_trace": action,
                    }
                    rows.append(row)
                    print(
                        f"# task {tid} state {s} {variant:8s} success {ok} boundaries {hit}/{counted} "
                        f"starts {starts} windows {row['windows']} ({subs.assignment})",
                        flush=True,
                    )
        finally:
            env.close()
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| variant | episodes | expert success | boundaries inside window |", "|---|---|---|---|"]
    for v in sorted({r["variant"] for r in rows}) + ["all"]:
        sel = [r for r in rows if v == "all" or r["variant"] == v]
        hit, n = sum(r["hit"] for r in sel), sum(r["counted"] for r in sel)
        ok = sum(r["success"] for r in sel)
        acc = f"{hit / n:.3f}" if n else "n/a"
        lines.append(f"| {v} | {len(sel)} | {ok} of {len(sel)} | {hit} of {n} ({acc}) |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="10", help="LIBERO suite: spatial, object, goal, 10")
    ap.add_argument(
        "--tasks", default="0,1,4,7", help="comma-separated task ids (multi-stage pick-and-place)"
    )
    ap.add_argument("--states", type=int, default=2, help="fixed initial states per task")
    ap.add_argument("--variants", default="plain,regrasp,press", help="comma-separated")
    ap.add_argument("--save", type=Path, default=None, help="write the traces and windows here (.npz)")
    a = ap.parse_args()
    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()
    t0 = time.perf_counter()
    rows = run(a.suite, [int(x) for x in a.tasks.split(",")], a.states, a.variants.split(","))
    print(table(rows))
    print(f"# {time.perf_counter() - t0:.0f} s, suite {a.suite}, tasks {a.tasks}, {a.states} states")
    if a.save:
        arrays = {}
        for i, r in enumerate(rows):
            arrays[f"state_{i}"] = r["state_trace"]
            arrays[f"action_{i}"] = r["action_trace"]
        meta = [{k: v for k, v in r.items() if not k.endswith("_trace")} for r in rows]
        np.savez_compressed(a.save, meta=np.array(json.dumps(meta)), **arrays)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
