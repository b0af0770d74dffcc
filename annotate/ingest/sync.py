"""Time sync: resample every stream of an episode onto one clock, never inventing data.

The clock ticks at `fps` from the clock camera's first frame to its last. Each stream is matched to each
tick by `nearest` (closest message) or `hold` (latest message at or before the tick); a tick where any
stream's match is further than `tolerance` is dropped, and counted per stream. Values are taken from the
chosen message as they are (no interpolation), so a state or action survives exactly.

Which timestamp a message has: its header stamp when valid (non-zero), else its log (receive) time. With
`stamps="auto"`, a stream uses header stamps only when all of its messages in the episode carry one; and
when some streams use header stamps and others log time while the two clocks are more than `CLOCK_SKEW_NS`
apart (sim time in the headers, wall time in the log), every stream falls back to log time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sam3d.annotate.ingest.base import IngestError

CLOCK_SKEW_NS = 1_000_000_000


@dataclass(frozen=True)
class SyncResult:
    ticks_ns: np.ndarray  # (T,) int64 kept ticks
    indices: dict[str, np.ndarray]  # stream -> (T,) index of the message used at each kept tick
    n_ticks: int  # ticks before dropping
    dropped_by: dict[str, int]  # stream -> ticks it caused to drop (a tick may count for several streams)

    @property
    def dropped(self) -> int:
        return self.n_ticks - len(self.ticks_ns)


def choose_times(header_ns: np.ndarray | None, log_ns: np.ndarray, mode: str) -> tuple[np.ndarray, str]:
    """Per-message times of one stream and which clock they come from ("header" or "log")."""
    if mode == "log" or header_ns is None:
        if mode == "header" and header_ns is None:
            raise IngestError("stamps = 'header' but the messages have no header stamp")
        return log_ns, "log"
    if mode == "header":
        if (header_ns <= 0).any():
            i = int(np.argwhere(header_ns <= 0)[0][0])
            raise IngestError("stamps = 'header' but a header stamp is 0", index=i)
        return header_ns, "header"
    if len(header_ns) and (header_ns > 0).all():
        return header_ns, "header"
    return log_ns, "log"


def reconcile(
    streams: dict[str, tuple[np.ndarray | None, np.ndarray]], mode: str
) -> dict[str, tuple[np.ndarray, str]]:
    """Times for every stream of an episode: `streams` maps name -> (header stamps or None, log times)."""
    chosen = {}
    for name, (h, log) in streams.items():
        try:
            chosen[name] = choose_times(h, log, mode)
        except IngestError as err:
            raise err.located(topic=name) from None
    kinds = {k for _, k in chosen.values()}
    if mode == "auto" and kinds == {"header", "log"}:
        skews = [np.median(np.abs(chosen[n][0] - streams[n][1])) for n in chosen if chosen[n][1] == "header"]
        if max(skews) > CLOCK_SKEW_NS:
            chosen = {name: (log, "log") for name, (_, log) in streams.items()}
    return chosen


def check_monotonic(times: np.ndarray, stream: str) -> None:
    """Raise naming the first message whose time goes backwards."""
    back = np.flatnonzero(np.diff(times) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise IngestError(
            f"non-monotonic time: message {i} is at {int(times[i])} ns, before message {i - 1} at "
            f"{int(times[i - 1])} ns",
            topic=stream,
            index=i,
        )


def median_rate(times: np.ndarray) -> float:
    d = np.diff(times)
    d = d[d > 0]
    if not d.size:
        raise IngestError("cannot measure a frame rate from fewer than two distinct timestamps")
    return 1e9 / float(np.median(d))


def make_ticks(clock_ns: np.ndarray, fps: float) -> np.ndarray:
    period = 1e9 / fps
    n = int(np.floor((int(clock_ns[-1]) - int(clock_ns[0])) / period + 1e-6)) + 1
    return int(clock_ns[0]) + np.round(np.arange(n) * period).astype(np.int64)


def match(
    ticks: np.ndarray, times: np.ndarray, strategy: str, tolerance_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """(index of the message used at each tick, whether it is within tolerance)."""
    if not len(times):
        return np.zeros(len(ticks), np.int64), np.zeros(len(ticks), bool)
    if strategy == "hold":
        idx = np.searchsorted(times, ticks, side="right") - 1
        ok = idx >= 0
        idx = np.clip(idx, 0, len(times) - 1)
        return idx, ok & (ticks - times[idx] <= tolerance_ns)
    if strategy != "nearest":
        raise ValueError(f"unknown sync strategy {strategy!r}")
    right = np.clip(np.searchsorted(times, ticks), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    use_left = np.abs(ticks - times[left]) <= np.abs(times[right] - ticks)
    idx = np.where(use_left, left, right)
    return idx, np.abs(times[idx] - ticks) <= tolerance_ns


def synchronise(
    times: dict[str, np.ndarray],
    clock: str,
    fps: float,
    strategy: str = "nearest",
    tolerance_s: float | None = None,
) -> SyncResult:
    """Resample the streams `times` (name -> sorted int64 ns) onto ticks of the `clock` stream."""
    tol = round((tolerance_s if tolerance_s is not None else 1.0 / fps) * 1e9)
    ticks = make_ticks(times[clock], fps)
    keep = np.ones(len(ticks), bool)
    indices, dropped = {}, {}
    for name, t in times.items():
        idx, ok = match(ticks, t, strategy, tol)
        indices[name] = idx
        dropped[name] = int((~ok).sum())
        keep &= ok
    return SyncResult(ticks[keep], {n: i[keep] for n, i in indices.items()}, len(ticks), dropped)
