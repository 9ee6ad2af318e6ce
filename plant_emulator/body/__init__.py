"""The rigid body of the emulated robot: its scalar dynamics and the floor."""

from plant_emulator.body.dynamics import (
    ScalarDynamics,
)
from plant_emulator.body.ground import (
    GroundScenario,
)

__all__ = [
    "GroundScenario",
    "ScalarDynamics",
]
