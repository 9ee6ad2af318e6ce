"""What acts on the robot from outside: unmodelled aerodynamics,
random-walk disturbances and wind, the power tether."""

from plant_emulator.environment.aero import (
    AeroModel,
    AeroScenario,
    ground_gain,
)
from plant_emulator.environment.disturbance import (
    DisturbanceProcess,
    DisturbanceScenario,
    WindScenario,
)
from plant_emulator.environment.tether import (
    TetherModel,
    TetherScenario,
    catenary_end_force,
)

__all__ = [
    "AeroModel",
    "AeroScenario",
    "DisturbanceProcess",
    "DisturbanceScenario",
    "TetherModel",
    "TetherScenario",
    "WindScenario",
    "catenary_end_force",
    "ground_gain",
]
