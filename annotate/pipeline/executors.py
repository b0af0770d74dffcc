"""Executors: how the episodes of a run get to the steps. Thin by design; the steps never see them.

- `run_local`: one process, reading episodes from the source the run already opened. A decode thread reads and decodes the next episode's frames while the models
  work on the current one (decoding overlapped with the forwards), with at most `prefetch` episodes
  decoded ahead, so memory stays one or two episodes' working set whatever the dataset's length.
- `run_ray`: Ray Data. The episode indices become a dataset; `map_batches` sends them through an actor
  pool (`compute=ActorPoolStrategy(size=workers)`, `num_gpus` per actor), each actor loading the models
  once in its constructor and decoding its own episodes. Results stream back in order to the driver,
  which alone writes the store. Locally (tests, a laptop) `ray.init(num_cpus=2)` with one actor of one
  CPU leaves a CPU for Ray's read tasks (an actor pool holding every CPU deadlocks, ray#44687).

Both call `on_start(e)` before an episode's work and `on_result(result)` after it, in episode order.
"""

from __future__ import annotations

import os
import pickle
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sam3d.annotate.pipeline.annotator import EpisodeAnnotator, EpisodeResult, decode_frames

OnStart = Callable[[int], None]
OnResult = Callable[[EpisodeResult], None]


@dataclass
class _Decoded:
    episode: Any
    frames: dict
    seconds: float


_DONE = object()


def run_local(
    annotator: EpisodeAnnotator,
    episodes: Callable[[list[int]], Iterator[Any]],
    todo: list[int],
    on_start: OnStart,
    on_result: OnResult,
    prefetch: int = 1,
) -> None:
    if not todo:
        return
    q: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    def decode() -> None:
        try:
            for ep in episodes(todo):
                t0 = time.perf_counter()
                frames = decode_frames(ep, annotator.cameras)
                if not put(_Decoded(ep, frames, time.perf_counter() - t0)):
                    return
            put(_DONE)
        except BaseException as err:  # handed to the main thread, which raises it with its context
            put(err)

    worker = threading.Thread(target=decode, name="sam3d-decode", daemon=True)
    worker.start()
    try:
        while True:
            t0 = time.perf_counter()
            item = q.get()
            waited = time.perf_counter() - t0
            if item is _DONE:
                break
            if isinstance(item, BaseException):
                raise item
            ep = item.episode
            on_start(ep.episode_index)
            result = annotator.annotate(ep, item.frames, int(ep.info["dataset_from_index"]))
            result.seconds["decode"] = item.seconds
            result.seconds["wait"] = waited
            on_result(result)
    finally:
        stop.set()
        worker.join(timeout=10)


class RayEpisodeActor:
    """A Ray Data actor: models loaded once (constructor), then one episode per call."""

    def __init__(self, config_blob: bytes):
        from sam3d.annotate.pipeline.build import build_steps
        from sam3d.annotate.pipeline.cache import StepCache

        cfg, paths, root, fingerprint, cameras, grid = pickle.loads(config_blob)
        self.root = Path(root)
        self.keys = {"state_key": cfg.state_key, "action_key": cfg.action_key}
        steps = build_steps(cfg, paths, grid)
        self.annotator = EpisodeAnnotator(steps, StepCache(cfg.step_cache_dir), fingerprint, tuple(cameras))
        self._iter: Iterator[Any] | None = None
        self._last = -1
        self._todo: list[int] = []

    def _episode(self, e: int):
        # Episodes arrive in increasing order within an actor; walk the source forward, restart if not.
        from sam3d.annotate.ingest.lerobot import LeRobotSource

        if self._iter is None or e <= self._last:
            self._iter = LeRobotSource(self.root, **self.keys).episodes()
        for ep in self._iter:
            self._last = ep.episode_index
            if ep.episode_index == e:
                return ep
        raise KeyError(f"episode {e} not found in {self.root}")

    def __call__(self, batch: dict) -> dict:
        import numpy as np

        out, errors = [], []
        for e in batch["episode_index"]:
            try:
                ep = self._episode(int(e))
                t0 = time.perf_counter()
                frames = decode_frames(ep, self.annotator.cameras)
                decode_s = time.perf_counter() - t0
                result = self.annotator.annotate(ep, frames, int(ep.info["dataset_from_index"]))
                result.seconds["decode"] = decode_s
                out.append(pickle.dumps(result))
                errors.append(b"")
            except Exception as err:  # noqa: BLE001 - handed to the driver, which raises it as itself
                out.append(b"")
                errors.append(_pickle_error(err))
        return {
            "episode_index": np.asarray(batch["episode_index"]),
            "result": np.asarray(out, dtype=object),
            "error": np.asarray(errors, dtype=object),
        }


def _pickle_error(err: Exception) -> bytes:
    """The exception itself when it survives a round trip, else its message in an AnnotateError."""
    from sam3d.annotate.pipeline.annotator import AnnotateError

    try:
        blob = pickle.dumps(err)
        pickle.loads(blob)
        return blob
    except Exception:  # noqa: BLE001 - an exception class that does not pickle: keep its message
        return pickle.dumps(AnnotateError(f"{type(err).__name__}: {err}"))


def run_ray(
    config_blob: bytes,
    todo: list[int],
    on_start: OnStart,
    on_result: OnResult,
    workers: int = 1,
    gpus_per_worker: float = 0.0,
) -> None:
    if not todo:
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if not ray.is_initialized():
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
        else:
            # One CPU per actor plus one for Ray's own read/scheduling tasks (see the module docstring).
            ray.init(num_cpus=max(2, workers + 1), include_dashboard=False, log_to_driver=False)
    ctx = ray.data.DataContext.get_current()
    ctx.execution_options.preserve_order = True  # results in episode order: a deterministic journal
    ctx.enable_progress_bars = False
    ds = ray.data.from_items([{"episode_index": e} for e in todo], override_num_blocks=len(todo))
    ds = ds.map_batches(
        RayEpisodeActor,
        fn_constructor_kwargs={"config_blob": config_blob},
        batch_size=1,
        compute=ray.data.ActorPoolStrategy(size=workers),
        num_cpus=1,
        num_gpus=gpus_per_worker or None,
    )
    for row in ds.iter_rows():
        if row["error"]:
            # An actor's exception (a corrupt frame, a failing step), raised here as itself so the CLI
            # reports it like the local executor's: one message naming the episode, the right exit code.
            raise pickle.loads(row["error"])
        result: EpisodeResult = pickle.loads(row["result"])
        on_start(result.episode_index)
        on_result(result)
