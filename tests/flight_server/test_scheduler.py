"""Scheduler logic: ring statistics, grid deadlines, overrun rebasing (no timing asserted)."""

from __future__ import annotations

import asyncio
import gc
import math

import numpy as np
import pytest

from flight_server.shell import Scheduler, SchedulerConfig, TickStats, next_deadline
from protocol import ConfigError, Section
from realtime import RingStats


def test_ring_percentiles_over_window_and_alltime_max() -> None:
    ms = 1e-3
    r = RingStats(8)
    assert all(math.isnan(x) for x in r.percentiles((50.0,)))
    for x in [100.0] + [1.0] * 7:
        r.add(x * ms)
    assert r.max == 100.0 * ms and r.count == 8
    for x in range(2, 10):  # overwrite the whole window
        r.add(x * ms)
    assert r.count == 16 and r.max == 100.0 * ms
    assert sorted(r.values().tolist()) == [x * ms for x in range(2, 10)]
    # percentiles are all-time (16 samples: seven 1, then 2..9 and 100)
    p50, p90 = r.percentiles((50.0, 90.0))
    assert p50 == pytest.approx(2.0 * ms, rel=0.02) and p90 == pytest.approx(9.0 * ms, rel=0.02)
    assert r.percentiles((100.0,))[0] == pytest.approx(100.0 * ms, rel=0.02)
    assert r.mean() == pytest.approx((100 + 7 + sum(range(2, 10))) / 16 * ms)
    with pytest.raises(ValueError):
        RingStats(100)


def test_histogram_percentiles_match_numpy(rng: np.random.Generator) -> None:
    x = rng.lognormal(mean=np.log(5e-6), sigma=1.5, size=20000)
    r = RingStats(1024)
    for v in x:
        r.add(float(v))
    for q, got in zip((50.0, 99.0, 99.9), r.percentiles((50.0, 99.0, 99.9)), strict=True):
        assert got == pytest.approx(np.percentile(x, q), rel=0.025)
    r.add(0.0)
    r.add(-1.0)  # below the first bin: counted, reported as 0
    assert r.percentiles((0.0,))[0] == 0.0
    r.reset()
    assert r.count == 0 and math.isnan(r.percentiles((50.0,))[0])


def test_next_deadline_on_grid() -> None:
    p = 1e-3
    assert next_deadline(1.0, 1.0002, p) == (pytest.approx(1.001), 0)
    # the tick ended 3.5 periods late: skip 3 grid points, next one is after now
    d, skipped = next_deadline(1.0, 1.0035, p)
    assert skipped == 3 and d == pytest.approx(1.004) and d > 1.0035
    # exactly on the next deadline counts as overrun (it has already passed)
    d, skipped = next_deadline(1.0, 1.001, p)
    assert skipped >= 1 and d > 1.001
    # never drifts: after many rebases the deadline is still t0 + n p
    d = 5.0
    for now in [5.0004, 5.0031, 5.0042, 5.0099]:
        d, _ = next_deadline(d, now, p)
        n = (d - 5.0) / p
        assert abs(n - round(n)) < 1e-6


class FakeClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        self.t += 1e-7  # the spin must make progress
        return self.t


def test_fire_records_lateness_and_rebases_after_overrun() -> None:
    clock = FakeClock(10.0)
    work = [1e-4, 3.5e-3, 1e-4]
    seen: list[float] = []

    def on_tick(now: float) -> None:
        seen.append(now)
        clock.t += work[len(seen) - 1]

    s = Scheduler(SchedulerConfig(gc_every=1000), on_tick, clock=clock)
    loop = asyncio.new_event_loop()
    try:
        s._done = loop.create_future()
        s._arm = lambda: None  # type: ignore[method-assign]
        s._deadline = 10.0005
        for _ in range(3):
            clock.t = max(clock.t, s._deadline - 2e-4)
            s._fire()
    finally:
        loop.close()
    assert len(seen) == 3
    assert seen[0] >= 10.0005  # spun to the deadline
    st = s.stats
    assert st.lateness.count == 3
    assert st.overruns == 1 and st.skipped == 3
    # after the 3.5 ms tick the schedule stays on the 1 ms grid
    n = (s._deadline - 10.0005) / 1e-3
    assert abs(n - round(n)) < 1e-6
    summ = st.summary()
    assert set(summ) >= {"count", "late_p50_us", "late_p99_us", "late_p999_us",
                         "late_max_us", "overruns"}
    w = st.work_summary()
    assert w["max"] == pytest.approx(3.5e3, rel=0.01)


def test_exception_in_tick_stops_run() -> None:
    def on_tick(now: float) -> None:
        raise RuntimeError("tick failed")

    s = Scheduler(SchedulerConfig(), on_tick)
    with pytest.raises(RuntimeError, match="tick failed"):
        asyncio.run(asyncio.wait_for(s.run(), 5.0))
    assert gc.isenabled()


def test_short_run_counts_every_tick() -> None:
    import uvloop

    n = {"ticks": 0}
    s: Scheduler

    def on_tick(now: float) -> None:
        n["ticks"] += 1
        if n["ticks"] == 30:
            s.stop()

    s = Scheduler(SchedulerConfig(sched_fifo_priority=0), on_tick)
    uvloop.run(asyncio.wait_for(s.run(), 5.0))
    assert n["ticks"] == 30
    assert s.stats.lateness.count == 30
    assert s.rt_status["timer"] == "timerfd"


def test_config_from_section() -> None:
    c = SchedulerConfig.from_section(Section({"tick_hz": 500.0, "cpus": [1],
                                              "sched_fifo_priority": 50}, "server"))
    assert c.period == pytest.approx(2e-3) and c.cpus == (1,) and c.sched_fifo_priority == 50
    with pytest.raises(ConfigError, match="stats_window"):
        SchedulerConfig.from_section(Section({"stats_window": 1000}, "server"))
    with pytest.raises(ConfigError, match="sched_fifo_priority"):
        SchedulerConfig.from_section(Section({"sched_fifo_priority": 120}, "server"))


def test_tick_stats_summary_json_safe() -> None:
    st = TickStats.create(64)
    assert st.summary()["late_p99_us"] is None and st.summary()["count"] == 0
    for i in range(64):
        st.record(i * 1e-6, 1e-4)
    assert st.summary()["late_max_us"] == 63.0
