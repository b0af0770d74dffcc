"""The simulator side of `sam3d eval libero`: episodes played in one or N LIBERO envs, the policy batched.

One episode is the generator `play_episode`: it yields an observation whenever it needs actions, is sent the
next `replan_steps` actions, and returns the episode's result. `--workers N` plays the episodes in N spawned
processes (`ProcessWorker`, one for `--workers 1` too), each with its own env, talking to this process over a
pipe; this process runs the policy only. The simulator's processes are set up for it alike, whatever N:
glibc's allocator, the garbage collector, and the renderer's threads (the cores shared out). `run_episodes`
hands out the episodes and, each time some workers wait for actions, queries the policy once for all of them
(lerobot's vectorised eval batches its envs the same way; openpi runs a policy server for several clients).
An episode's outcome depends only on the episode: the env is reset to the trial's fixed initial state with the
same seed, and the policy's flow noise comes from a generator seeded by the trial (`episode_rng`), so N
workers give the results of one. The pool itself is simulator-neutral: a `Simulator` names the functions a
worker runs (make the env, play a job, seed its noise); CALVIN's chains (`calvin_chains.py`) use it too.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import multiprocessing
import os
import sys
import time
import traceback
import zlib
from collections.abc import Callable, Generator
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sam3d.train.eval import libero_env as le
from sam3d.train.eval.results import EpisodeResult


class Policy(Protocol):
    def act_chunks(
        self, observations: list[dict[str, Any]], instructions: list[str], rngs: list[np.random.Generator]
    ) -> list[np.ndarray]:
        """B observations -> B arrays (n, 7): the actions each env executes before it asks again."""
        ...


@dataclass(frozen=True)
class Job:
    """One episode: trial `init_state` of a task (trial i starts from the task's fixed initial state i)."""

    suite: str
    task_id: int
    instruction: str
    init_state: int
    max_steps: int
    seed: int
    resolution: int
    video: Path | None = None  # where to write its video; the journal names it `videos/<name>`

    def env_key(self) -> tuple[str, int, int, int]:
        return (self.suite, self.task_id, self.max_steps, self.resolution)

    def label(self) -> str:
        return f"{self.suite} task {self.task_id} trial {self.init_state}"


def episode_rng(job: Job) -> np.random.Generator:
    """The policy noise of one trial: the same stream whatever ran before it or beside it."""
    return np.random.default_rng([job.seed, zlib.crc32(job.suite.encode()), job.task_id, job.init_state])


def play_episode(env: Any, job: Job) -> Generator[dict[str, Any], np.ndarray, EpisodeResult]:
    """Reset to the trial's initial state (the env's reset runs the wait steps), then step the actions sent
    in until the goal predicate holds or `max_steps` policy steps have run."""
    obs = le.reset_to(env, job.init_state, job.seed)
    frames = [_video_frame(obs)] if job.video else None
    success, terminated, t = False, False, 0
    while t < job.max_steps and not terminated:
        actions = yield obs
        if len(actions) == 0:
            raise ValueError("the policy returned an empty action chunk")
        for i, action in enumerate(actions):
            # Only the observation after a chunk's last action goes to the policy; the others are rendered
            # for the video alone.
            observe = frames is not None or (i == len(actions) - 1 and t + 1 < job.max_steps)
            obs, _, terminated, _, info = le.step(env, np.asarray(action, dtype=np.float32), observe=observe)
            t += 1
            if frames is not None:
                frames.append(_video_frame(obs))
            if terminated:  # the goal predicate holds (or robosuite's 1000-step horizon, never reached here)
                success = bool(info.get("is_success"))
                break
            if t >= job.max_steps:
                break
    rel = None
    if job.video is not None and frames:
        from lerobot.utils.io_utils import write_video

        job.video.parent.mkdir(parents=True, exist_ok=True)
        tmp = job.video.with_name(f".{job.video.stem}.tmp.mp4")
        write_video(tmp, frames, fps=20)  # LIBERO's control rate
        tmp.replace(job.video)
        rel = f"videos/{job.video.name}"
    return EpisodeResult(job.suite, job.task_id, job.init_state, success, t, job.instruction, rel)


def _video_frame(obs: dict[str, Any]) -> np.ndarray:
    """Agent view and wrist view side by side, upright (the datasets' orientation)."""
    px = obs["pixels"]
    return np.concatenate([le.dataset_view(px[k]) for k in le.CAMERAS.values() if k in px], axis=1)


def _make_env(job: Job) -> Any:
    keep_freed_memory()
    le.import_simulator()  # its modules are frozen with the rest of what exists before the env
    collect_once_then_freeze()
    return le.make_task_env(job.suite, job.task_id, job.resolution, episode_length=job.max_steps)


@dataclass(frozen=True)
class Simulator:
    """What a worker process does with a job (module-level functions: they travel to spawned processes).
    A job has `env_key()` (a worker remakes its env when it changes) and `label()` (for error messages)."""

    name: str
    make_env: Callable[[Any], Any]  # job -> env
    play: Callable[[Any, Any], Generator[dict[str, Any], np.ndarray, Any]]  # (env, job) -> as play_episode
    rng: Callable[[Any], np.random.Generator]  # job -> the policy noise of that job
    instruction: Callable[[Any, dict[str, Any]], str]  # (job, observation) -> the instruction for the policy


def _job_instruction(job: Job, obs: dict[str, Any]) -> str:
    return job.instruction


LIBERO = Simulator("LIBERO", _make_env, play_episode, episode_rng, _job_instruction)


def collect_once_then_freeze() -> None:
    """Collect, then move every object that exists now out of the garbage collector's sight (`gc.freeze`).

    robosuite's hard reset ends in a full `gc.collect()` (`MjSim.free`), which scans every object of the
    process: about 490 k in a worker that imported lerobot, LIBERO and torch, 0.21 s of each reset here. What
    exists before an env is made (modules, mostly) lives as long as the worker; frozen, each reset's collection
    scans the env's own objects only (9 ms). The collection first frees the previous env's garbage, so that is
    not frozen."""
    gc.collect()
    gc.freeze()


# glibc's mallopt parameters (malloc.h) and the values the simulator's process runs with.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
MALLOC_SETTINGS = {_M_MMAP_THRESHOLD: 256 << 20, _M_TRIM_THRESHOLD: 512 << 20, _M_TOP_PAD: 64 << 20}
# Read by glibc when the worker starts: the blocks it maps (LIBERO's compiled model, 284 MB for libero_spatial)
# get transparent huge pages where the system allows them on request (`madvise`, Debian's default).
MALLOC_TUNABLES = "glibc.malloc.hugetlb=1"


def keep_freed_memory() -> None:
    """Let glibc keep freed memory for reuse in the process that owns a LIBERO env (glibc only; elsewhere a
    no-op). LIBERO's hard reset rebuilds and recompiles the MuJoCo model every episode; with glibc's default
    thresholds its buffers are mmapped and unmapped each time, so every reset faults in, and the kernel zeroes,
    the same hundreds of MB again. Measured on 4 episodes of libero_spatial task 0 in one process: 1.74 M minor
    page faults and 6.7 s of system time with the defaults, 1.09 M and 4.1 s with these settings, an episode
    9.2 s -> 7.8 s. The compiled model itself (284 MB) stays above the threshold, so it is mapped afresh at
    each reset, on huge pages (`MALLOC_TUNABLES`): 71 k minor faults and 0.2 s of system time per reset with
    4 kB pages, 0.7 k and 0.04 s with them. Keeping it on the heap instead (no mmap at all) leaves no faults
    either, but the heap fragments: it grew by one model per reset for the first 4 resets (+1.1 GB)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    for param, value in MALLOC_SETTINGS.items():
        mallopt(ctypes.c_int(param), ctypes.c_int(value))


WORKER_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def worker_environment(workers: int) -> dict[str, str]:
    """What a worker process's environment adds to this one's (a variable already set is kept).

    The simulator is single-threaded but for Mesa's llvmpipe rasteriser, which starts a thread per core: N
    workers on few cores must not each start one per core, so each gets its share of the cores (at least
    one). No BLAS or OpenMP pools either. A spawned child reads these while it imports numpy, MuJoCo and Mesa,
    before any of its own code runs, so they are set around the spawn."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    env = dict.fromkeys(WORKER_THREAD_VARS, "1")
    env["LP_NUM_THREADS"] = str(max(1, cores // workers))
    if sys.platform.startswith("linux"):
        env["GLIBC_TUNABLES"] = MALLOC_TUNABLES
    return {k: v for k, v in env.items() if k not in os.environ}


class ProcessWorker:
    """One spawned process that owns one env (remade when the task changes)."""

    def __init__(self, ctx, index: int, workers: int, simulator: Simulator = LIBERO) -> None:
        self.index, self.simulator = index, simulator
        self.conn, child = ctx.Pipe()
        # spawn, not fork: the main process holds torch's thread pools and possibly a CUDA context.
        name = f"{simulator.name.lower()}-worker-{index}"
        self.proc = ctx.Process(target=_serve, args=(child, simulator), name=name, daemon=True)
        added = worker_environment(workers)
        os.environ.update(added)
        try:
            self.proc.start()
        finally:
            for var in added:
                os.environ.pop(var, None)
        child.close()
        self.key: tuple | None = None
        self.job: Any = None

    def start(self, job: Any) -> None:
        self.job, self.key = job, job.env_key()
        self.conn.send(("episode", job))

    def act(self, actions: np.ndarray) -> None:
        self.conn.send(("actions", actions))

    def receive(self) -> tuple:
        try:
            message = self.conn.recv()
        except EOFError:
            self.proc.join(5)
            raise RuntimeError(
                f"{self.simulator.name} worker {self.index} died (exit code {self.proc.exitcode}) during "
                f"{_job_name(self.job)}"
            ) from None
        if message[0] == "error":
            raise RuntimeError(
                f"{self.simulator.name} worker {self.index} failed on {_job_name(self.job)}:\n{message[1]}"
            )
        return message

    def close(self) -> None:
        if self.proc.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):
                self.conn.send(("close", None))
            self.proc.join(30)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)
        self.conn.close()


def _job_name(job: Any) -> str:
    return "start-up" if job is None else job.label()


def _serve(conn, simulator: Simulator = LIBERO) -> None:
    """A worker process: play the episodes it is sent, asking for actions over `conn`."""
    env, key = None, None
    try:
        while True:
            kind, job = conn.recv()
            if kind == "close":
                return
            if job.env_key() != key:
                if env is not None:
                    env.close()
                env, key = simulator.make_env(job), job.env_key()
            t0 = time.monotonic()
            episode, actions, t1 = simulator.play(env, job), None, None
            while True:
                try:
                    obs = next(episode) if actions is None else episode.send(actions)
                except StopIteration as stop:
                    conn.send(("done", stop.value, (t0, t1, time.monotonic())))
                    break
                t1 = t1 or time.monotonic()
                conn.send(("obs", obs))
                kind, actions = conn.recv()
                if kind == "close":
                    return
    except (EOFError, KeyboardInterrupt):  # the main process is gone, or Ctrl-C reached the process group
        pass
    except BaseException:
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("error", traceback.format_exc()))
    finally:
        if env is not None:
            env.close()


def _next_job(pending: list[Any], key: tuple | None) -> Any:
    """The first pending episode of the task whose env the worker already has, else the first one."""
    for i, job in enumerate(pending):
        if job.env_key() == key:
            return pending.pop(i)
    return pending.pop(0)


def run_episodes(
    jobs: list[Any],
    policy: Policy,
    workers: int,
    on_start: Callable[[Any], None] = lambda job: None,
    on_done: Callable[[Any, tuple[float, float, float]], None] = lambda result, span: None,
    simulator: Simulator = LIBERO,
) -> None:
    """Play `jobs` (LIBERO's `Job`s unless `simulator` says otherwise) on `workers` envs. `on_done(result, (start, reset_done, end))` runs in this process for
    each finished episode, in the order they finish (monotonic-clock times, shared by the processes: the
    reset's start and end, the last step's end)."""
    pending = list(jobs)
    if not pending:
        return
    ctx = multiprocessing.get_context("spawn")
    pool: list[ProcessWorker] = []
    rngs: dict[int, np.random.Generator] = {}
    busy: list[ProcessWorker] = []
    try:
        n = min(workers, len(pending))
        pool = [ProcessWorker(ctx, i, n, simulator) for i in range(n)]
        while pending or busy:
            for w in pool:
                if w not in busy and pending:
                    job = _next_job(pending, w.key)
                    rngs[id(w)] = simulator.rng(job)
                    on_start(job)
                    w.start(job)
                    busy.append(w)
            by_conn = {w.conn: w for w in busy}
            ready = [by_conn[c] for c in wait(list(by_conn))]
            waiting = []
            for w in ready:
                message = w.receive()
                if message[0] == "done":
                    busy.remove(w)
                    on_done(message[1], message[2])
                else:
                    waiting.append((w, message[1]))
            if waiting:
                # One policy query for every env that waits now (the others are mid-chunk or resetting).
                chunks = policy.act_chunks(
                    [obs for _, obs in waiting],
                    [simulator.instruction(w.job, obs) for w, obs in waiting],
                    [rngs[id(w)] for w, _ in waiting],
                )
                for (w, _), chunk in zip(waiting, chunks, strict=True):
                    w.act(np.asarray(chunk, dtype=np.float32))
    finally:
        for w in pool:
            w.close()
