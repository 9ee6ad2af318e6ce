"""The motion-capture feed as the server receives it."""

from plant_emulator.sensors.vicon import (
    ViconCounters,
    ViconModel,
    ViconScenario,
)

__all__ = [
    "ViconCounters",
    "ViconModel",
    "ViconScenario",
]
