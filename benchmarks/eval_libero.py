"""`sam3d eval libero --workers N`: episodes per second with 2 simulator workers over 1, in one run.

    BENCH libero_eval_parallel_speedup=<x> target=>=1.6 PASS|FAIL

Both runs go through `sam3d.train.eval.libero.run` (journal, outputs, the real LIBERO simulator, lerobot's
`LiberoEnv`) on the same episodes: one suite, one task, 16 short trials. Each run's envs live in worker
processes set up alike (one worker, or two sharing the cores). The policy is tiny (a seeded random MLP over a
16 px thumbnail of both cameras and the state, batched like `LerobotRunner`), so the simulator dominates, as
it does for pi0 on a GPU. A trial is 11 policy steps: the policy reads the images after steps 5 and 10, the
protocol's cadence (openpi's 5-step chunks), so the per-step time carries the protocol's share of camera
renders. Throughput is the episodes over the span from the first reset to the last step (monotonic clock,
shared by the worker processes): the one-off cost of spawning the workers and making their envs (once per
task and worker, against 50 trials per task in the protocol) is left out, and printed. 16 trials, because an
episode is now about 1.6 s: 4 of them were too short a span to time on a 2-core machine. Details and the full
protocol's estimate go to stderr; stdout holds the BENCH line.

    python benchmarks/eval_libero.py [--trials 16] [--max-steps 11] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

SUITE, TASK = "libero_spatial", 0


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class TinyPolicy:
    """A seeded random 2-layer MLP: (16 x 16 thumbnails of both cameras, 8-D state) -> 5 actions of 7."""

    input_size = None

    def __init__(self, n_actions: int = 5, seed: int = 0):
        import torch

        g = torch.Generator().manual_seed(seed)
        self.n = n_actions
        self.net = torch.nn.Sequential(
            torch.nn.Linear(2 * 16 * 16 * 3 + 8, 64), torch.nn.Tanh(), torch.nn.Linear(64, n_actions * 7)
        )
        for p in self.net.parameters():
            p.data = torch.randn(p.shape, generator=g) * 0.05

    def act_chunks(self, observations, instructions, rngs):
        import torch

        from sam3d.train.eval import libero_env as le

        rows = []
        for obs in observations:
            thumbs = [obs["pixels"][k][::16, ::16].reshape(-1) / 255.0 for k in ("image", "image2")]
            rows.append(np.concatenate([*thumbs, le.robot_state(obs)]).astype(np.float32))
        with torch.inference_mode():
            out = self.net(torch.from_numpy(np.stack(rows))).numpy().reshape(-1, self.n, 7)
        noise = np.stack([r.standard_normal((self.n, 7)).astype(np.float32) * 0.05 for r in rngs])
        return [np.clip(a, -1, 1) for a in out + noise]


def measure(workers: int, trials: int, max_steps: int, root: Path) -> dict:
    from sam3d.train.eval.libero import LiberoEvalConfig, run

    cfg = LiberoEvalConfig(
        policy=root / "tiny-policy",
        out=root / f"workers{workers}",
        suites=(SUITE,),
        trials=trials,
        tasks=(TASK,),
        max_steps=max_steps,
        videos=0,
        device="cpu",
        workers=workers,
        progress=False,
    )
    spans, results = [], []
    began = time.monotonic()
    run(cfg, policy=TinyPolicy(), on_episode=lambda r, s: (spans.append(s), results.append(r)))
    wall = time.monotonic() - began
    first, last = min(s[0] for s in spans), max(s[2] for s in spans)
    resets = [s[1] - s[0] for s in spans]
    steps = [(s[2] - s[1]) / r.steps for s, r in zip(spans, results, strict=True)]
    m = {
        "episodes": len(spans),
        "rate": len(spans) / (last - first),
        "startup_s": first - began,
        "wall_s": wall,
        "reset_s": statistics.median(resets),
        "step_s": statistics.median(steps),
        "episode_s": statistics.median(s[2] - s[0] for s in spans),
        "results": sorted((r.init_state, r.success, r.steps) for r in results),
    }
    log(
        f"workers={workers}: {m['episodes']} episodes of {max_steps} steps, {m['rate'] * 60:.2f} episodes/min "
        f"(start-up {m['startup_s']:.1f} s, wall {wall:.1f} s); per episode {m['episode_s']:.1f} s: "
        f"reset {m['reset_s']:.1f} s + {m['step_s']:.3f} s per step"
    )
    return m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=16, help="trials of libero_spatial task 0 per run")
    p.add_argument("--max-steps", type=int, default=11, help="policy steps per episode")
    p.add_argument("--workers", type=int, default=2, help="workers of the parallel run")
    a = p.parse_args()
    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.libero_setup import prepare_libero

    prepare_libero()
    log(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="bench_eval_libero_") as tmp:
        one = measure(1, a.trials, a.max_steps, Path(tmp))
        many = measure(a.workers, a.trials, a.max_steps, Path(tmp))
    if one["results"] != many["results"]:
        log(f"per-trial results differ: {one['results']} vs {many['results']}")
        raise SystemExit(1)
    x = many["rate"] / one["rate"]
    # The full protocol, every episode at its step limit (a policy that never succeeds: the upper bound).
    limits = [le.MAX_STEPS[s] for s in le.SUITES.values()]
    episode_s = [one["reset_s"] + n * one["step_s"] for n in limits]
    total_1 = 500 * sum(episode_s)
    log(
        f"full protocol (2000 episodes at 220/280/300/520 steps): {total_1 / 3600:.1f} h with 1 worker, "
        f"{total_1 / x / 3600:.1f} h with {a.workers} (mean episode {statistics.mean(episode_s):.0f} s)"
    )
    log(f"load average after: {os.getloadavg()[0]:.1f}")
    print(f"BENCH libero_eval_parallel_speedup={x:.3f} target=>=1.6 {'PASS' if x >= 1.6 else 'FAIL'}")


if __name__ == "__main__":
    main()
