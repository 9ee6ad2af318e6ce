"""1 kHz tick scheduler on absolute CLOCK_MONOTONIC deadlines, inside an asyncio (uvloop) loop.

Method (see docs/notes on timing): a Linux `timerfd` armed `arm_early` seconds before each
absolute deadline is watched with `loop.add_reader`; when it fires, the callback spins on
`time.monotonic()` to the deadline and runs the tick. uvloop's own timers round to 1 ms, so
they are not used for ticks. The schedule never drifts: deadline n is `t0 + n * period`.
A tick that ends past the next deadline is an overrun: it is counted and the schedule is
rebased to the next grid point still in the future (missed ticks are skipped, never burst).

Garbage collection is kept out of the tick: after start-up the heap is frozen
(`gc.freeze()`), automatic collection is disabled and generation 0 (and now and then 1) is
collected in the slack after a tick. CPU affinity, SCHED_FIFO and mlockall are applied when
configured and permitted; otherwise they are skipped quietly (reported in `rt_status`).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol import ConfigError, Section
from realtime import RingStats, TimerFd, apply_realtime, freeze_gc
from realtime.stats import _finite

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- statistics


@dataclass
class TickStats:
    """Lateness (tick start - deadline) and work (callback duration) of the ticks, in seconds."""

    lateness: RingStats
    work: RingStats
    overruns: int = 0
    skipped: int = 0
    gc_collections: int = 0

    @classmethod
    def create(cls, window: int = 16384) -> TickStats:
        return cls(RingStats(window), RingStats(window))

    def record(self, late: float, work: float) -> None:
        self.lateness.add(late)
        self.work.add(work)

    def summary(self) -> dict[str, Any]:
        """`tick` block of the status reply (microseconds)."""
        p50, p99, p999 = self.lateness.percentiles((50.0, 99.0, 99.9))
        return {
            "count": self.lateness.count,
            "late_p50_us": _finite(p50 * 1e6),
            "late_p99_us": _finite(p99 * 1e6),
            "late_p999_us": _finite(p999 * 1e6),
            "late_max_us": _finite(self.lateness.max * 1e6),
            "overruns": self.overruns,
            "skipped": self.skipped,
            "gc_collections": self.gc_collections,
        }

    def work_summary(self) -> dict[str, Any]:
        """Duration of the whole tick callback (core + sends + slack work), microseconds."""
        p50, p99 = self.work.percentiles((50.0, 99.0))
        return {"p50": _finite(p50 * 1e6), "p99": _finite(p99 * 1e6),
                "max": _finite(self.work.max * 1e6)}


def next_deadline(deadline: float, now: float, period: float) -> tuple[float, int]:
    """The deadline after `deadline` on the grid, rebased past `now` when overrun.

    Returns (next deadline, ticks skipped). With no overrun that is (deadline + period, 0);
    when `now` is already past deadline + period, the next grid point strictly after `now`
    and the number of grid points jumped over.
    """
    nxt = deadline + period
    if now < nxt:
        return nxt, 0
    skipped = math.floor((now - deadline) / period)
    nxt = deadline + (skipped + 1) * period
    while nxt <= now:  # guard against rounding at the boundary
        nxt += period
        skipped += 1
    return nxt, skipped


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class SchedulerConfig:
    """Tick timing and real-time settings ([server] in the config).

    period: tick period (s). arm_early: how long before a deadline the timerfd fires and the
    spin starts (s). cpus: CPU affinity (empty: leave as is). sched_fifo_priority: 1-99 to
    request SCHED_FIFO, 0 for the default policy. lock_memory: mlockall. stats_window:
    ring size for lateness percentiles (power of two). gc_slack: minimum time left before
    the next timer arm to run a gen-0 collection (s).
    """

    period: float = 1e-3
    arm_early: float = 250e-6
    cpus: tuple[int, ...] = ()
    sched_fifo_priority: int = 0
    lock_memory: bool = False
    stats_window: int = 16384
    gc_slack: float = 300e-6
    gc_every: int = 10

    @classmethod
    def from_section(cls, s: Section) -> SchedulerConfig:
        rate = s.float("tick_hz", 1000.0, lo=10.0, hi=10000.0)
        cpus = tuple(int(c) for c in s.floats("cpus", default=[], lo=0))
        window = s.int("stats_window", 16384, lo=64, hi=1 << 22)
        if window & (window - 1):
            raise ConfigError(f"{s.where}.stats_window: must be a power of two, got {window}")
        return cls(
            period=1.0 / rate,
            arm_early=s.float("timer_arm_early_us", 250.0, lo=0.0, hi=5000.0) * 1e-6,
            cpus=cpus,
            sched_fifo_priority=s.int("sched_fifo_priority", 0, lo=0, hi=99),
            lock_memory=s.bool("lock_memory", False),
            stats_window=window,
            gc_slack=s.float("gc_slack_us", 300.0, lo=0.0) * 1e-6,
            gc_every=s.int("gc_every_ticks", 10, lo=1),
        )


# --------------------------------------------------------------------------- OS helpers


# --------------------------------------------------------------------------- scheduler


@dataclass
class Scheduler:
    """Calls `on_tick(now)` at every deadline t0 + n * period (now: monotonic s at tick start).

    `slack(deadline_of_next_arm)` is called after each tick with the monotonic time by
    which it must return (the next timer arm); use it for bounded background work.
    `pre_tick(deadline)` is called when the timer fires, before the spin to the deadline
    (when there is time left): for input reads that should return before `deadline`.
    """

    cfg: SchedulerConfig
    on_tick: Callable[[float], None]
    slack: Callable[[float], None] | None = None
    clock: Callable[[], float] = time.monotonic
    pre_tick: Callable[[float], None] | None = None
    stats: TickStats = field(init=False)
    rt_status: dict[str, Any] = field(default_factory=dict)
    _timer: TimerFd | None = field(default=None, init=False)
    _deadline: float = field(default=0.0, init=False)
    _done: asyncio.Future[None] | None = field(default=None, init=False)
    _loop: asyncio.AbstractEventLoop | None = field(default=None, init=False)
    _handle: asyncio.TimerHandle | None = field(default=None, init=False)
    _ticks_since_gc: int = field(default=0, init=False)
    wake_late: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        self.stats = TickStats.create(self.cfg.stats_window)

    async def run(self) -> None:
        """Tick until `stop()`; raises whatever `on_tick` raises."""
        self._loop = asyncio.get_running_loop()
        self._done = self._loop.create_future()
        self.rt_status = apply_realtime(self.cfg)
        freeze_gc()
        try:
            self._timer = TimerFd()
        except (OSError, AttributeError) as exc:
            log.warning("timerfd unavailable (%s); falling back to loop timers", exc)
            self._timer = None
        self.rt_status["timer"] = "timerfd" if self._timer else "loop"
        self._deadline = math.ceil(self.clock() / self.cfg.period + 2) * self.cfg.period
        if self._timer is not None:
            self._loop.add_reader(self._timer.fd, self._fire)
        self._arm()
        try:
            await self._done
        finally:
            if self._timer is not None:
                self._loop.remove_reader(self._timer.fd)
                self._timer.close()
                self._timer = None
            if self._handle is not None:
                self._handle.cancel()
            gc.enable()

    @property
    def deadline(self) -> float:
        """The deadline of the tick being run (inside on_tick) or of the next one."""
        return self._deadline

    @property
    def running(self) -> bool:
        return self._done is not None and not self._done.done()

    def stop(self, exc: BaseException | None = None) -> None:
        if self._done is not None and not self._done.done():
            if exc is None:
                self._done.set_result(None)
            else:
                self._done.set_exception(exc)

    def _arm(self) -> None:
        t = self._deadline - self.cfg.arm_early
        if self._timer is not None:
            self._timer.arm(t)
        else:
            assert self._loop is not None
            # Loop timers round to ~1 ms: wake up a millisecond early and spin the rest.
            delay = max(0.0, t - 1e-3 - self.clock())
            self._handle = self._loop.call_later(delay, self._fire)

    def _fire(self) -> None:
        if self._timer is not None:
            self._timer.clear()
        if self._done is None or self._done.done():
            return
        clock = self.clock
        deadline = self._deadline
        now = clock()
        self.wake_late = now - (deadline - self.cfg.arm_early)  # OS wake-up + loop delay
        if self.pre_tick is not None:
            try:
                self.pre_tick(deadline)
            except BaseException as exc:
                self.stop(exc)
                return
            now = clock()
        while now < deadline:
            now = clock()
        try:
            self.on_tick(now)
        except BaseException as exc:  # propagate to run(); the tick loop stops
            self.stop(exc)
            return
        end = clock()
        self.stats.record(now - deadline, end - now)
        nxt, skipped = next_deadline(deadline, end, self.cfg.period)
        if skipped:
            self.stats.overruns += 1
            self.stats.skipped += skipped
        self._deadline = nxt
        self._arm()
        arm_at = nxt - self.cfg.arm_early
        if self.slack is not None:
            try:
                self.slack(arm_at)
            except Exception as exc:
                self.stop(exc)
                return
        self._maybe_gc(arm_at)

    def _maybe_gc(self, arm_at: float) -> None:
        self._ticks_since_gc += 1
        if self._ticks_since_gc < self.cfg.gc_every:
            return
        if arm_at - self.clock() < self.cfg.gc_slack:
            return
        self._ticks_since_gc = 0
        counts = gc.get_count()
        gen = 1 if counts[1] >= 10 else 0
        gc.collect(gen)
        self.stats.gc_collections += 1
