"""The two foreign clocks: mocap ingest with its frame clock, and the DAC
phase lock."""

from flight_server.sync.frameclock import (
    FrameClock,
    FrameClockConfig,
)
from flight_server.sync.mocap import (
    INFO,
    OUTCOMES,
    MocapIngest,
    MocapSample,
    frame_delta,
)
from flight_server.sync.phaselock import (
    MAD_TO_SIGMA,
    PhaseLock,
    PhaseLockConfig,
    robust_line,
    robust_offset,
)

__all__ = [
    "INFO",
    "MAD_TO_SIGMA",
    "OUTCOMES",
    "FrameClock",
    "FrameClockConfig",
    "MocapIngest",
    "MocapSample",
    "PhaseLock",
    "PhaseLockConfig",
    "frame_delta",
    "robust_line",
    "robust_offset",
]
