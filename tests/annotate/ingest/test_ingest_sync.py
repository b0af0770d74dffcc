"""Time sync onto one clock: nearest / hold within tolerance, drops counted, nothing invented."""

import numpy as np
import pytest

from sam3d.annotate.ingest.base import IngestError
from sam3d.annotate.ingest.sync import (
    CLOCK_SKEW_NS,
    check_monotonic,
    make_ticks,
    match,
    reconcile,
    synchronise,
)

MS = 1_000_000


def test_ticks_follow_the_clock_camera():
    cam = np.array([0, 100, 200, 300]) * MS + 5 * 10**9
    ticks = make_ticks(cam, 10)
    np.testing.assert_array_equal(ticks, cam)
    assert len(make_ticks(cam, 20)) == 7  # twice the rate: every 50 ms from the first to the last frame


def test_nearest_and_hold_pick_real_messages():
    ticks = np.array([0, 100, 200]) * MS
    times = np.array([-10, 60, 190]) * MS
    idx, ok = match(ticks, times, "nearest", 20 * MS)
    assert idx.tolist() == [0, 1, 2] and ok.tolist() == [True, False, True]  # 100 ms: nearest is 40 ms off
    idx, ok = match(ticks, np.array([-10, 60, 290]) * MS, "hold", 50 * MS)
    assert idx.tolist() == [0, 1, 1] and ok.tolist() == [True, True, False]  # 200 ms: last one 140 ms old
    idx, ok = match(np.array([0]), np.array([10 * MS]), "hold", 50 * MS)
    assert not ok[0]  # nothing at or before the tick: dropped, not back-filled


def test_synchronise_drops_ticks_and_counts_them_per_stream():
    cam = np.arange(10) * 100 * MS
    state = np.delete(cam + 3 * MS, [4, 7])  # two state messages lost
    action = cam + 1 * MS
    res = synchronise({"cam": cam, "state": state, "action": action}, "cam", fps=10, tolerance_s=0.02)
    assert res.n_ticks == 10 and res.dropped == 2 and len(res.ticks_ns) == 8
    assert res.dropped_by == {"cam": 0, "state": 2, "action": 0}
    assert 400 * MS not in res.ticks_ns and 700 * MS not in res.ticks_ns
    # Every kept value is a real message: state indices point at the message 3 ms after each tick.
    np.testing.assert_array_equal(state[res.indices["state"]] - res.ticks_ns, 3 * MS)


def test_default_tolerance_is_one_frame():
    cam = np.arange(5) * 100 * MS
    slow = np.array([0, 250]) * MS
    res = synchronise({"cam": cam, "slow": slow}, "cam", fps=10, strategy="hold")
    assert res.ticks_ns.tolist() == [0, 100 * MS, 300 * MS]  # 200: 200 ms since 0; 400: 150 ms since 250


def test_header_stamps_used_when_valid_else_log_time():
    log = np.array([10, 20, 30]) * MS
    out = reconcile({"a": (np.array([9, 19, 29]) * MS, log), "b": (None, log + MS)}, "auto")
    assert out["a"][1] == "header" and out["b"][1] == "log"
    zero = reconcile({"a": (np.array([0, 0, 0]), log)}, "auto")  # a camera driver leaving stamps at 0
    assert zero["a"][1] == "log"
    np.testing.assert_array_equal(zero["a"][0], log)
    assert reconcile({"a": (np.array([9, 19, 29]) * MS, log)}, "log")["a"][1] == "log"
    with pytest.raises(IngestError) as info:
        reconcile({"cam": (np.array([5, 0, 7]), log)}, "header")
    assert info.value.topic == "cam" and info.value.index == 1


def test_sim_time_headers_far_from_log_time_fall_back_to_log_time():
    log = 1_700_000_000 * 10**9 + np.array([10, 20, 30]) * MS
    sim = np.array([10, 20, 30]) * MS  # header stamps in simulation time, seconds since start
    out = reconcile({"cam": (sim, log), "action": (None, log + MS)}, "auto")
    assert {k for _, k in out.values()} == {"log"}
    near = reconcile({"cam": (log - 5 * MS, log), "action": (None, log)}, "auto")
    assert near["cam"][1] == "header" and CLOCK_SKEW_NS > 5 * MS


def test_non_monotonic_time_names_the_message():
    with pytest.raises(IngestError) as info:
        check_monotonic(np.array([1, 2, 3, 2, 5]), "/cam")
    assert info.value.index == 3 and info.value.topic == "/cam" and "non-monotonic" in str(info.value)
    check_monotonic(np.array([1, 2, 2, 3]), "/cam")  # repeats are allowed
