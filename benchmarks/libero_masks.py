"""The token rule and the teacher's crop on LIBERO's own scenes, with ground-truth masks.

    python benchmarks/libero_masks.py [--suites spatial,object,goal,10] [--tasks 10] [--states 2] [--json out.json]

For every task of the four suites (or the first `--tasks` of each), the first `--states` fixed initial states (the benchmark's, as `sam3d
eval libero` starts its trials) are set in the installed simulator (hf-libero, robosuite, MuJoCo, headless
EGL or OSMesa as `train/eval/libero_setup.py` sets it up) and both cameras (agent view, wrist) are rendered
at 256 px with MuJoCo's segmentation, mapped to robosuite's instances (`model.geom_ids_to_instances`) and
turned into the LIBERO datasets' orientation (the simulator's image rotated 180 degrees). The targets of a
task are the objects its BDDL goal moves or acts on: each goal predicate's first argument (a region such as
`wooden_cabinet_1_top_region` stands for its object). Per suite it prints:

- how many visible targets (camera-frames where the target shows) get 0 tokens under tau = 0.5 without the
  small-object fallback, of how many, and how many the fallback rescues (all of them, by construction);
- the median object tokens per camera-frame (with the fallback, the default rule) and without it;
- the median crop side in pixels (SAM 3D's 1.2x mask-box square, `crop_window`), the teacher's input
  before it is resized to 518.

The segmentation is ground truth, so this measures the token rule and the teacher's geometry alone.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

SUITE_NAMES = {
    "spatial": "libero_spatial",
    "object": "libero_object",
    "goal": "libero_goal",
    "10": "libero_10",
}
CAMERAS = {"agentview": "agent", "robot0_eye_in_hand": "wrist"}
RES = 256


def measure(suites: list[str], states: int, tasks: int = 10) -> dict:
    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    from sam3d.annotate.teacher.geometry import crop_window
    from sam3d.schemas.grid import token_cells
    from sam3d.schemas.manifest import StudentGrid, TokenMaskRule
    from sam3d.train.eval.libero_truth import InstanceCamera, goal_targets

    grid, rule, legacy = StudentGrid(), TokenMaskRule(), TokenMaskRule(fallback="none")
    results = {}
    for key in suites:
        suite = SUITE_NAMES[key]
        bench = benchmark.get_benchmark_dict()[suite]()
        rows = []
        for task_id in range(min(tasks, bench.n_tasks)):
            task = bench.get_task(task_id)
            bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
            env = OffScreenRenderEnv(
                bddl_file_name=bddl, camera_heights=RES, camera_widths=RES, camera_names=list(CAMERAS)
            )
            renderer = None
            try:
                env.reset()  # (re)builds the simulation: the renderer binds to this one
                renderer = InstanceCamera(env.env, RES)
                names = renderer.names
                targets = goal_targets(env.env.parsed_problem, names)
                inits = bench.get_task_init_states(task_id)
                for s in range(min(states, len(inits))):
                    env.set_init_state(inits[s])
                    for cam, short in CAMERAS.items():
                        inst = renderer.instances(cam)
                        for target in targets:
                            mask = inst == names.index(target)
                            row = {"task": task_id, "state": s, "camera": short, "target": target}
                            row["pixels"] = int(mask.sum())
                            if mask.any():
                                row["tokens"] = int(token_cells(mask, grid, rule).sum())
                                row["tokens_no_fallback"] = int(token_cells(mask, grid, legacy).sum())
                                row["crop_px"] = crop_window(mask).side
                            rows.append(row)
            finally:
                if renderer is not None:
                    renderer.close()
                env.close()
            print(f"# {suite} task {task_id}: {task.language!r} targets {targets}", flush=True)
        results[suite] = rows
        print(table({suite: rows}).splitlines()[-1], flush=True)  # the suite's line as soon as it is done
    return results


def _median(rows: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in rows])) if rows else float("nan")


def table(results: dict) -> str:
    lines = [
        "| suite | camera | visible targets | 0 tokens at tau 0.5, no fallback | median tokens (fallback) | "
        "median tokens (no fallback) | median crop px | not visible |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for suite, rows in results.items():
        for cam in ("agent", "wrist", "both"):
            sel = [r for r in rows if cam == "both" or r["camera"] == cam]
            vis = [r for r in sel if r["pixels"]]
            zero = sum(r["tokens_no_fallback"] == 0 for r in vis)
            lines.append(
                f"| {suite} | {cam} | {len(vis)} | {zero} of {len(vis)} | {_median(vis, 'tokens'):g} | "
                f"{_median(vis, 'tokens_no_fallback'):g} | {_median(vis, 'crop_px'):g} | "
                f"{len(sel) - len(vis)} |"
            )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--suites", default="spatial,object,goal,10", help="comma-separated: spatial,object,goal,10"
    )
    ap.add_argument("--states", type=int, default=2, help="fixed initial states per task")
    ap.add_argument("--tasks", type=int, default=10, help="tasks per suite (the first N; 10 = all)")
    ap.add_argument("--json", type=Path, default=None, help="also write the per-camera-frame rows here")
    args = ap.parse_args()
    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    bad = [s for s in suites if s not in SUITE_NAMES]
    if bad or args.states < 1 or args.tasks < 1:
        ap.error(f"unknown suites {bad}" if bad else "--states and --tasks must be >= 1")
    t0 = time.perf_counter()
    results = measure(suites, args.states, args.tasks)
    print(table(results))
    print(
        f"# {time.perf_counter() - t0:.0f} s, {args.tasks} tasks per suite, {args.states} initial states per "
        f"task, {RES} px, tau 0.5"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
