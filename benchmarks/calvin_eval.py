"""`sam3d eval calvin --workers N`: CALVIN env D's step and render time, seconds per chain, and the chains per
second with 2 simulator workers over 1, in one run.

    BENCH calvin_eval_parallel_speedup=<x> target=>=1.5 PASS|FAIL

First, in this process, env D from calvin_env's configs: the build, then `env.step` (physics at 240 Hz, 8
substeps per 30 Hz action, then both cameras rendered, EGL on Mesa's llvmpipe) and `env.get_obs` (the renders
alone) over 30 steps. Then both pool runs go through `sam3d.train.eval.calvin.run` (the official chains, the
journal, the real env D in worker processes) on the first `--chains` chains, `--ep-len` steps per subtask.
The policy is tiny (a seeded random MLP over a 16 px thumbnail of the static camera and robot_obs, 5-action
chunks), so the simulator dominates, as it does for pi0 on a GPU; it never solves a subtask, so each chain is
one subtask at the step limit. Throughput is the chains over the span from the first chain's start to the
last one's end (monotonic clock, shared by the processes); the spawn of the workers is left out and printed.
A chain includes making its env (a fresh one per chain, `calvin_chains.ChainJob.env_key`). The full
protocol's estimate (1000 chains at 360 steps per subtask) goes to stderr with the details; stdout holds the
BENCH line.

    python benchmarks/calvin_eval.py [--chains 4] [--ep-len 60] [--workers 2]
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


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class TinyPolicy:
    """A seeded random 2-layer MLP: (16 x 16 thumbnail of rgb_static, robot_obs) -> 5 actions of 7."""

    def __init__(self, n_actions: int = 5, seed: int = 0):
        import torch

        g = torch.Generator().manual_seed(seed)
        self.n = n_actions
        self.net = torch.nn.Sequential(
            torch.nn.Linear(13 * 13 * 3 + 15, 64), torch.nn.Tanh(), torch.nn.Linear(64, n_actions * 7)
        )
        for p in self.net.parameters():
            p.data = torch.randn(p.shape, generator=g) * 0.05

    def act_chunks(self, observations, instructions, rngs):
        import torch

        rows = [
            np.concatenate([o["rgb_obs"]["rgb_static"][::16, ::16].reshape(-1) / 255.0, o["robot_obs"]])
            for o in observations
        ]
        # One row at a time, as CalvinRunner queries: a batch's floats depend on its other rows.
        with torch.inference_mode():
            out = np.stack(
                [
                    self.net(torch.from_numpy(r.astype(np.float32))[None]).numpy().reshape(self.n, 7)
                    for r in rows
                ]
            )
        noise = np.stack([r.standard_normal((self.n, 7)).astype(np.float32) * 0.05 for r in rngs])
        a = np.clip(out + noise, -1, 1)
        a[..., 6] = np.where(a[..., 6] > 0, 1.0, -1.0)
        return list(a)


def env_timings(steps: int = 30) -> dict:
    from sam3d.library_output import library_log
    from sam3d.train.eval import calvin_setup as cs

    with tempfile.TemporaryDirectory() as tmp, library_log(Path(tmp) / "env.log"):
        t0 = time.monotonic()
        env = cs.make_env()
        build = time.monotonic() - t0
        env.reset()
        rng = np.random.default_rng(0)
        t0 = time.monotonic()
        for _ in range(steps):
            env.step(np.concatenate([rng.uniform(-1, 1, 6), [1.0]]))
        step = (time.monotonic() - t0) / steps
        t0 = time.monotonic()
        for _ in range(steps):
            env.get_obs()
        render = (time.monotonic() - t0) / steps
        env.close()
    log(f"env D: build {build:.2f} s; step {step:.3f} s (of which both cameras' render {render:.3f} s)")
    return {"build_s": build, "step_s": step, "render_s": render}


def measure(workers: int, chains: int, ep_len: int, root: Path) -> dict:
    from sam3d.library_output import library_log
    from sam3d.train.eval import calvin

    cfg = calvin.CalvinEvalConfig(
        policy=root / "tiny-policy",
        out=root / f"workers{workers}",
        chains=chains,
        ep_len=ep_len,
        workers=workers,
        progress=False,
    )
    began = time.monotonic()
    with library_log(root / f"workers{workers}.log"):
        spans: list[tuple[float, float, float]] = []
        results = calvin.run(cfg, policy=TinyPolicy(), on_chain=lambda r, span: spans.append(span))
    wall = time.monotonic() - began
    first, last = min(s[0] for s in spans), max(s[2] for s in spans)
    m = {
        "chains": len(spans),
        "rate": len(spans) / (last - first),
        "startup_s": first - began,
        "wall_s": wall,
        "chain_s": statistics.median(s[2] - s[0] for s in spans),
        "journal": (cfg.out / "chains.jsonl").read_text(),
        "average_length": results["all"]["average_length"],
    }
    log(
        f"workers={workers}: {m['chains']} chains of 1 subtask x {ep_len} steps, {m['rate'] * 60:.2f} chains/min "
        f"(start-up {m['startup_s']:.1f} s, wall {wall:.1f} s); per chain {m['chain_s']:.1f} s with its env"
    )
    return m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--chains", type=int, default=4, help="official chains per run")
    p.add_argument("--ep-len", type=int, default=60, help="env steps per subtask (the protocol: 360)")
    p.add_argument("--workers", type=int, default=2, help="workers of the parallel run")
    a = p.parse_args()
    from sam3d.train.eval.calvin_setup import require_calvin

    require_calvin()
    log(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    env = env_timings()
    with tempfile.TemporaryDirectory(prefix="bench_calvin_eval_") as tmp:
        one = measure(1, a.chains, a.ep_len, Path(tmp))
        many = measure(a.workers, a.chains, a.ep_len, Path(tmp))
    if one["journal"] != many["journal"]:
        log(f"per-chain results differ:\n{one['journal']}\nvs\n{many['journal']}")
        raise SystemExit(1)
    x = many["rate"] / one["rate"]
    per_step = (one["chain_s"] - env["build_s"]) / a.ep_len
    chain_360 = env["build_s"] + 360 * per_step
    log(
        f"a chain at 360 steps per subtask, tiny policy (fails its first subtask): {chain_360:.0f} s "
        f"({env['build_s']:.1f} s env + 360 x {per_step:.3f} s); all 5 subtasks at the limit: "
        f"{env['build_s'] + 1800 * per_step:.0f} s"
    )
    total_1 = 1000 * chain_360
    log(
        f"full protocol (1000 chains, each failing its first subtask at 360 steps): {total_1 / 3600:.1f} h with 1 "
        f"worker, {total_1 / x / 3600:.1f} h with {a.workers}; a policy completing all 5 subtasks at the step "
        f"limit: up to {5 * total_1 / 3600:.0f} h with 1 worker"
    )
    log(f"load average after: {os.getloadavg()[0]:.1f}")
    print(f"BENCH calvin_eval_parallel_speedup={x:.3f} target=>=1.5 {'PASS' if x >= 1.5 else 'FAIL'}")


if __name__ == "__main__":
    main()
