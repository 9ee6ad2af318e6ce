"""Real-time OS primitives shared by the flight server and the plant emulator shells."""

from realtime.rxstamp import (
    ANCILLARY_SIZE,
    SCM_TIMESTAMPNS,
    SO_TIMESTAMPNS,
    TIMESPEC,
    RxStamper,
    enable,
    kernel_time,
    realtime_offset,
)
from realtime.settings import (
    MCL_CURRENT,
    MCL_FUTURE,
    RealtimeSettings,
    apply_realtime,
    freeze_gc,
    log,
)
from realtime.stats import (
    RingStats,
    percentile_summary,
    to_ms,
    to_us,
)
from realtime.timerfd import (
    CLOCK_MONOTONIC,
    TFD_CLOEXEC,
    TFD_NONBLOCK,
    TFD_TIMER_ABSTIME,
    TimerFd,
)

__all__ = [
    "ANCILLARY_SIZE",
    "CLOCK_MONOTONIC",
    "MCL_CURRENT",
    "MCL_FUTURE",
    "SCM_TIMESTAMPNS",
    "SO_TIMESTAMPNS",
    "TFD_CLOEXEC",
    "TFD_NONBLOCK",
    "TFD_TIMER_ABSTIME",
    "TIMESPEC",
    "RealtimeSettings",
    "RingStats",
    "RxStamper",
    "TimerFd",
    "apply_realtime",
    "enable",
    "freeze_gc",
    "kernel_time",
    "log",
    "percentile_summary",
    "realtime_offset",
    "to_ms",
    "to_us",
]
