"""The flight core: one 1 kHz tick over explicit state (sans-I/O), its modes
and watchdogs, and its construction from config files."""

from flight_server.core.build import (
    build_core,
    load_artifacts,
)
from flight_server.core.config import (
    CONTROLLERS,
    CoreConfig,
    core_config_from,
)
from flight_server.core.flight import (
    READ_HORIZON_MAX_S,
    FlightCore,
    TickOutput,
)
from flight_server.core.modes import (
    FLYING,
    FLYING_NAMES,
    OPERATOR_EVENTS,
    TABLE,
    Conditions,
    Event,
    Guard,
    Mode,
    ModeMachine,
    ModeState,
    Transition,
    transition,
)

__all__ = [
    "CONTROLLERS",
    "FLYING",
    "FLYING_NAMES",
    "OPERATOR_EVENTS",
    "READ_HORIZON_MAX_S",
    "TABLE",
    "Conditions",
    "CoreConfig",
    "Event",
    "FlightCore",
    "Guard",
    "Mode",
    "ModeMachine",
    "ModeState",
    "TickOutput",
    "Transition",
    "build_core",
    "core_config_from",
    "load_artifacts",
    "transition",
]
